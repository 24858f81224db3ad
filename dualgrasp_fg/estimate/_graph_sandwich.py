"""The final pose's covariance under time-correlated errors: the sandwich ``H^-1 (J^T W Σ W J) H^-1``.

The solve weighs every sighting as an independent measurement (white noise of ``sigma``). Real mocap errors are
not independent: each diode's error has a slowly varying part (a first-order Gauss-Markov process of standard
deviation ``slow`` and correlation time ``tau``) on top of a white part, and a holding hand wobbles about its grasp
(an Ornstein-Uhlenbeck rotation about the grasp's pivot axis, ``wobble`` rad, ``wobble_tau`` s), which moves all of
its diodes together. The information ``H`` then overstates what the data know: at 120 Hz and ``tau = 1 s`` a diode's
slow error is counted 240 times over. The estimate itself stays unbiased; its covariance is

    Cov = G^T (J^T W Σ W J + H_prior) G,      G = H^-1 E_final,

with ``Σ`` the errors' true covariance (block Toeplitz in time per diode track and per grasp; an object marker
is a track of its own with the diodes' white and slow parts — the same capture system — and no wobble) and ``W`` the solve's
own (IRLS) weights. With ``Σ = sigma^2 I`` it is the model's marginal ``(H^-1)_final``. Everything is linear in the
data's size: ``G`` comes from one solve with six right-hand sides on the factorisation the solve already has, the
Toeplitz sums from first-order recursions along each track (``sum_ij phi^|i-j| X_i X_j^T`` from the forward filter
``F_i = phi F_{i-1} + X_i``).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from ..geometry import hat
from . import _graph_core as core
from . import factors as fx
from ._graph_params import ErrorModel
from ._graph_solve import _backward, _forward, _offpiece_product

__all__ = ["final_influence", "sandwich_final_covariance"]

#: sightings whose responses are formed at a time (their ``[n, 3, 6]`` blocks and temporaries are the sandwich's
#: largest arrays; all at once they would be several hundred MiB at 120 s and 480 Hz)
SIGHTING_CHUNK = 100_000


def final_influence(prob, lin, fact) -> tuple[np.ndarray, np.ndarray]:
    """``G = H^-1 E_final``: ``(Gx [N, 6, 6], Gy [M, 6])``, the response of every frame's pose and every global
    unknown to a unit gradient on each of the final pose's six dofs (the final frame is a separator, so the
    reduced system gives it directly and the pieces' interiors follow by one forward and backward pass)."""
    N = prob.N
    plan = fact.plan
    dofs = fact.red_index[N - 1] + np.arange(6)
    E = np.zeros((fact.n_red, 6))
    E[dofs, np.arange(6)] = 1.0
    d_red = fact.lu.solve(E)
    nS = plan.nS
    Gx = np.zeros((N, 6, 6))
    Gx[plan.sep_frames] = d_red[:nS].reshape(-1, 6, 6)
    Gy = d_red[nS:]
    v = np.stack([_offpiece_product(prob, lin, Gx[:, :, k], Gy[:, k]) for k in range(6)], axis=-1)  # [N, 6, 6]
    for bt, fac in zip(plan.batches, fact.factors):
        rhs = np.where(bt.valid[..., None, None], v[bt.fr], 0.0)
        x = _backward(fac, _forward(fac, rhs))
        Gx[bt.fr[bt.valid]] = -x[bt.valid]
    return Gx, Gy


def _responses(prob, st, Gx: np.ndarray, Gy: np.ndarray, rejected, sl: slice | np.ndarray | None = None):
    """Per sighting: ``u = J G`` ``[S, 3, 6]`` (the whitened residual's response, sigma = 1 blocks), the solve's
    weights ``w`` ``[S]`` (``1 / sigma^2`` times the robust weight) and the blocks; of the sightings ``sl`` (a
    slice or indices) only where given (the sandwich takes them in chunks, which bounds its memory)."""
    if sl is None:
        sl = slice(0, prob.s_fg.shape[0])
        e, blk = core.sighting_residuals(prob, st, jacobians=True)
    else:
        e, blk = _sighting_blocks(prob, st, sl)
    s_fg = prob.s_fg[sl]
    w = core._irls(prob, e, None if rejected is None else rejected[sl], sl)[0]
    fr = prob.fg_i[s_fg]
    g = Gx[fr]                                                    # [S, 6, 6]
    u = -hat(blk.lever) @ g[:, :3, :] + g[:, 3:, :]
    Gp = Gy[:3 * prob.n_shape].reshape(prob.n_shape, 3, 6)
    u += blk.point_jacobian() @ Gp[prob.s_var[sl]]
    if prob.drift and prob.n_knot and blk.jt is not None:
        kv = prob.knot_slots()[s_fg]
        al = prob.fg_alpha[s_fg]
        off = 3 * prob.n_shape
        Gk = np.vstack([Gy[off:], np.zeros((1, 6))])              # row -1: the fixed knot 0
        dk = (1 - al)[:, None] * Gk[kv[:, 0]] + al[:, None] * Gk[kv[:, 1]]
        u += blk.jt[:, :, None] * dk[:, None, :]
    return u, w, blk


def _sighting_blocks(prob, st, sl: slice | np.ndarray):
    """:func:`._graph_core.sighting_residuals` (with Jacobians) of the sightings ``sl`` only."""
    s_fg = prob.s_fg[sl]
    drift = None
    if prob.drift and prob.n_knot:
        pairs = np.unique(s_fg)
        Ra = fx.drift_rotation(core.drift_at(prob, st.K)[pairs], prob.axis[prob.fg_g[pairs]])
        g = prob.fg_g[s_fg]
        drift = fx.HandDrift(rotation=Ra[np.searchsorted(pairs, s_fg)], centre=prob.centroid[g], axis=prob.axis[g])
    blk = fx.sighting(st.T[prob.fg_i[s_fg]], st.P[prob.s_var[sl]], prob.s_z[sl], 1.0, drift=drift, jacobians=True)
    return blk.e, blk


def _toeplitz_sum(X: np.ndarray, phi: float) -> np.ndarray:
    """``sum_ij phi^|i-j| X_i X_j^T`` over axis 0 of ``X`` ``[n, ..., 6, a]`` (summed over the rest and ``a``)."""
    F = lfilter([1.0], [1.0, -phi], X, axis=0)
    Xm, Fm = _rows(X), _rows(F)
    A = Xm @ Fm.T
    return A + A.T - Xm @ Xm.T


def _groups(labels: np.ndarray, n: int):
    """``(label, indices)`` of each label ``0 .. n-1`` that occurs, indices ascending (one sort, not one scan
    of all sightings per label)."""
    order = np.argsort(labels, kind="stable")
    cuts = np.searchsorted(labels[order], np.arange(n + 1))
    return [(k, order[cuts[k]:cuts[k + 1]]) for k in range(n) if cuts[k + 1] > cuts[k]]


def _rows(X: np.ndarray) -> np.ndarray:
    """``[6, rest]``: the 6-row axis of ``X`` ``[..., 6, a]`` first, everything else flattened (sums by BLAS)."""
    return np.moveaxis(X, -2, 0).reshape(X.shape[-2], -1)


def sandwich_final_covariance(prob, st, lin, fact, rejected, model: ErrorModel) -> np.ndarray:
    """The final pose's ``6 x 6`` covariance (Pose3 tangent, body frame) under ``model`` (module docstring).

    The sightings are taken one track (a diode of a hand, or an object marker) at a time, in chunks of
    :data:`SIGHTING_CHUNK`: the slow part has no cross-track terms, the wobble's sums are kept per grasp, so no
    per-sighting array of the whole recording is formed."""
    N = prob.N
    Gx, Gy = final_influence(prob, lin, fact)
    cov = Gx[N - 1].copy()
    fr = prob.fg_i[prob.s_fg]
    g_all = prob.fg_g[prob.s_fg]
    dt = float(np.median(np.diff(prob.t))) if N > 1 else 1.0
    phi_b = float(np.exp(-dt / model.tau)) if model.slow > 0 else 0.0
    wob = model.wobble > 0 and not prob.drift
    V = {gi: np.zeros((int(b) - int(a), 6)) for gi, (a, b) in enumerate(prob.grasp_range[:prob.n_hand_grasps])}
    white, slow = np.zeros((6, 6)), np.zeros((6, 6))
    # a track per diode of each hand and per object marker (grasp_hand 2 + set): the same capture system's errors
    track = prob.grasp_hand[g_all] * core.N_SLOTS + prob.s_slot
    for _k, idx in _groups(track, (2 + prob.n_marker_sets) * core.N_SLOTS):
        Xt = np.zeros((N, 6, 3)) if model.slow > 0 else None
        for lo in range(0, idx.size, SIGHTING_CHUNK):
            sel = idx[lo:lo + SIGHTING_CHUNK]
            u, w, blk = _responses(prob, st, Gx, Gy, rejected, sel)
            # the model's own sightings term G^T H_sight G, replaced by the errors' true one
            Um = _rows(np.sqrt(w)[:, None, None] * np.swapaxes(u, 1, 2))
            cov -= Um @ Um.T
            X = w[:, None, None] * np.einsum("sai,sba->sib", u, st.T[fr[sel], :3, :3])  # world error -> final pose
            Xm = _rows(X)
            white += Xm @ Xm.T
            if Xt is not None:
                Xt[fr[sel]] = X
            if wob:
                g = g_all[sel]
                j = np.cross(prob.axis[g], blk.lever - prob.centroid[g])
                v = w[:, None] * np.einsum("sai,sa->si", u, j)
                for gi, m in _groups(g, prob.n_hand_grasps):   # the object markers' sets have no hand to wobble
                    np.add.at(V[gi], fr[sel[m]] - int(prob.grasp_range[gi, 0]), v[m])
            del u, w, blk, X
        if Xt is not None:
            slow += _toeplitz_sum(Xt, phi_b)
    cov += model.white**2 * white + model.slow**2 * slow
    if wob:
        phi = float(np.exp(-dt / model.wobble_tau))
        for Vg in V.values():
            if not Vg.any():
                continue
            start = np.sum(phi ** np.arange(Vg.shape[0])[:, None] * Vg, axis=0)  # the OU starts at 0
            cov += model.wobble**2 * (_toeplitz_sum(Vg[:, :, None], phi) - np.outer(start, start))
    return 0.5 * (cov + cov.T)
