"""Many small robust least-squares fits at once: Levenberg-Marquardt on iteratively reweighted residuals,
vectorised over the fits.

The surface fit (:mod:`dualgrasp_fg.contact_surface`) seeds its greedy segmentation with thousands of fits of
a plane, a ball or a barrel to the nails of one or two grasps, 5-15 points and 3-5 parameters each. Fitted one
at a time (``scipy.optimize.least_squares``) each costs some twenty iterations of Python overhead, and a ten-minute
recording's seeds took most of a minute. Here every fit of one shape takes the same iteration at once, each with
its own damping, its own acceptance and its own stopping test, so a step costs a few array operations for all.

The loss is scipy's ``soft_l1`` (``rho(z) = 2 (sqrt(1 + z) - 1)`` of ``z = (r / f_scale)^2``), minimised as
``scipy.optimize.least_squares`` minimises it: the gradient ``g`` weights each residual by ``rho'(z) = (1 + z)^-1/2``
and the Gauss-Newton curvature ``H`` by ``rho' + 2 z rho'' = (1 + z)^-3/2`` (Triggs et al.'s correction; plain
reweighting, ``rho'`` in both, converges slowly where residuals lie well beyond ``f_scale``), the damped normal
equations ``(H + lambda diag H) d = -g`` are solved per fit, and a step is kept only where it lowers the robust
cost.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

#: iterations at most (the one-at-a-time fits allowed 60 evaluations)
MAX_ITERATIONS = 60


def _cost(r: np.ndarray, mask: np.ndarray, f_scale: float) -> np.ndarray:
    """Each fit's soft-L1 cost ``[B]`` (scipy's ``0.5 * sum f^2 rho(z)``) over its own points."""
    z = (r / f_scale) ** 2
    return 0.5 * f_scale**2 * np.sum(np.where(mask, 2 * (np.sqrt(1 + z) - 1), 0.0), axis=1)


def robust_fits(fun_jac: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]], q0: np.ndarray,
                mask: np.ndarray, f_scale: float, xtol: float = 1e-8, ftol: float = 1e-8,
                max_iterations: int = MAX_ITERATIONS) -> tuple[np.ndarray, np.ndarray]:
    """Minimise every fit's soft-L1 cost from its start.

    Parameters
    ----------
    fun_jac : callable
        ``fun_jac(q, rows)`` with ``q`` ``[b, nq]`` the parameters of the fits ``rows`` (indices into the batch):
        their residuals ``[b, n]`` and the residuals' Jacobians ``[b, n, nq]`` (padding points included; ``mask``
        leaves them out).
    q0 : (B, nq) array
        The starts.
    mask : (B, n) bool array
        Each fit's own points (a batch pads fits with fewer).
    f_scale : float
        The loss's residual scale.
    xtol, ftol : float
        A fit stops when a kept step is below ``xtol (|q| + xtol)`` or lowers the cost by less than ``ftol`` of it
        (scipy's defaults).

    Returns
    -------
    q : (B, nq) array
        The fitted parameters (NaN where a fit's residuals or steps were not finite).
    cost : (B,) array
        Their robust costs (``inf`` where NaN).
    """
    q = np.array(q0, float)
    B, nq = q.shape
    r, J = fun_jac(q, np.arange(B))
    cost = _cost(r, mask, f_scale)
    lam = np.full(B, 1e-3)
    bad = ~np.isfinite(cost)
    active = np.flatnonzero(~bad)
    eye = np.eye(nq)
    for _ in range(max_iterations):
        if active.size == 0:
            break
        ra, Ja, ma = r[active], J[active], mask[active]
        z1 = 1 + (ra / f_scale) ** 2
        w = np.where(ma, 1.0 / np.sqrt(z1), 0.0)                  # rho'(z): the gradient's weights
        Jw = Ja * (w / z1)[..., None]                             # rho' + 2 z rho'' = (1 + z)^-3/2: the curvature's
        H = np.matmul(Jw.transpose(0, 2, 1), Ja)
        g = np.matmul((w * ra)[:, None, :], Ja)[:, 0]
        d = np.einsum("bii->bi", H)
        A = H + (lam[active, None] * d + 1e-12 * (1 + d.max(axis=1, keepdims=True)))[:, :, None] * eye
        with np.errstate(all="ignore"):
            try:
                step = -np.linalg.solve(A, g[..., None])[..., 0]
            except np.linalg.LinAlgError:                         # a singular system: its fit's step is NaN
                step = -np.matmul(np.linalg.pinv(A), g[..., None])[..., 0]
        qn = q[active] + step
        rn, Jn = fun_jac(qn, active)
        cn = _cost(rn, ma, f_scale)
        ok = np.isfinite(cn) & np.all(np.isfinite(step), axis=1)
        keep = ok & (cn < cost[active])
        kept = active[keep]
        tiny = np.linalg.norm(step, axis=1) <= xtol * (np.linalg.norm(qn, axis=1) + xtol)
        small = tiny | (cost[active] - cn <= ftol * cost[active])
        q[kept], r[kept], J[kept] = qn[keep], rn[keep], Jn[keep]
        cost[kept] = cn[keep]
        lam[active] = np.where(keep, np.maximum(lam[active] / 3, 1e-12), lam[active] * 4)
        bad[active[~np.all(np.isfinite(step), axis=1)]] = True
        # stopped: a kept step within the tolerances, a rejected one too small to matter (at the minimum to
        # rounding), a step that is not finite, or a damping that no longer moves the fit
        done = (keep & small) | (~keep & ok & tiny) | ~np.all(np.isfinite(step), axis=1) | (lam[active] > 1e12)
        active = active[~done]
    q[bad] = np.nan
    cost[bad] = np.inf
    return q, cost
