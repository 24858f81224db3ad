"""The pad direction from the object's own surface, as all grasps of one demonstration sample it.

A nail diode sits an offset ``d`` (the calibrated nail-to-pad distance) outside the object along the surface's
outward normal ``n`` at the contact, so the contact is ``f' = f - d n`` and every nail of every grasp lies on
the surface dilated by its own finger's ``d``. The paper takes the direction from one grasp's geometry
(:func:`dualgrasp_fg.calibration.offset_directions`), which is right only where the squeeze passes through the
part's axis. Here the direction is the normal of a small surface fitted, in the object frame, to the nails of
*every* grasp near the contact: each nail ``x_i`` must lie at the distance ``d_i`` of its own finger from the
surface, so the fit needs no guess of the contact points and no iteration between them and the surface.

Three shapes are fitted, the second-order patches of household objects (the paper's bottle, orange, book,
hammer, drill, phone: flat faces, balls, barrels):

- a plane ``n . x_i - b = d_i`` (3 dof), to nails facing one way (a thin part's two faces are two planes);
- a sphere ``|x_i - p| = r + d_i`` (4 dof);
- a cylinder ``dist(x_i, axis) = r + d_i`` (5 dof).

The object is cut into such shapes greedily, as RANSAC shape detection does (:func:`_segment`): candidate fits
(robust least squares, soft-L1 loss at :attr:`SurfaceParams.scale`, all of one shape at once:
:mod:`dualgrasp_fg._batch_lsq`) to every grasp's nails, to each grasp with each of its nearest neighbours
(:data:`_NEIGHBOURS`) that comes within :attr:`SurfaceParams.radius` of it, and to the nails near each nail
facing its way; the candidate that explains the most free nails (within three scales, its normal within
:attr:`SurfaceParams.max_deviation` of the rule's direction) is refitted to them and takes them, and again,
while a shape explains five nails or more. A barrel that a slab's two faces also fit gives way to planes where
the Bayesian information criterion prefers them. One grasp holds one part, and its thumb across the part is what
fixes a barrel that its finger row alone does not. Each taken nail's pad direction is the opposite of its
shape's normal there; its uncertainty is the fit's own (the parameters' covariance from the residuals, through
the normal) plus :data:`SURFACE_DIRECTION_FLOOR`. A nail no shape takes (a part held once, a normal the
neighbours do not fix to :attr:`SurfaceParams.max_std`) keeps the paper's rule and its error model
(:func:`pad_directions`: measured against the fitted contacts, :func:`rule_error_from_comparisons`).

Measured (``benchmarks/bench_contacts.py``, docs/results.md): noise-free, the six objects' contact RMSE falls
from the rule's 2-5 mm to below 0.1 mm on most recordings; with white diode noise the directions err by
0.2-0.4° median, so the contact error is the nails' own.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy.optimize import least_squares

from .errors import EstimationError
from .layout import FINGERS as FINGER_NAMES

__all__ = ["SurfaceParams", "SurfaceDirections", "surface_directions", "SURFACE_DIRECTION_FLOOR", "DIRECTIONS",
           "RuleError", "rule_error_from_comparisons", "PadDirections", "pad_directions", "RULE_PRIOR_WEIGHT",
           "surface_meshes"]

#: The pad-direction rules: the paper's (one grasp's geometry) and the object's surface (this module).
DIRECTIONS = ("paper", "surface")

#: Angular uncertainty [rad] added to every surface-fitted direction: what the fit's own covariance leaves out
#: (a patch that is not exactly a plane, a ball or a barrel; a neighbour on the next part).
SURFACE_DIRECTION_FLOOR = 0.005

_SHAPES = ("plane", "sphere", "cylinder")
_MIN_POINTS = {"plane": 3, "sphere": 5, "cylinder": 6}
_N_PARAMS = {"plane": 3, "sphere": 4, "cylinder": 5}
#: fewest nails a shape must explain to be taken (fewer stay with the rule)
_MIN_SUPPORT = 5
#: grasps each grasp is paired with for the candidate fits, the nearest first (:func:`_candidates`)
_NEIGHBOURS = 12
#: How many comparisons the prior (the paper rule's fixed uncertainty) counts for in
#: :func:`rule_error_from_comparisons`: with fewer the measured moments lean on it, with many they take over.
RULE_PRIOR_WEIGHT = 5.0


@dataclasses.dataclass(frozen=True)
class SurfaceParams:
    """How the local surfaces are fitted.

    Attributes
    ----------
    radius : float
        Neighbourhood [m]: the nails within this distance of the contact's nail take part in its fit.
    scale : float
        Residual scale [m] of the robust loss (soft L1); a nail within three scales of the surface supports it.
        About the nails' own error: the fit then trusts a neighbour as much as the data deserve.
    max_deviation : float
        Largest angle [rad] between the fitted and the rule's direction for a fit to be taken (a larger one
        means a patch of another part).
    floor : float
        Angular uncertainty [rad] added to the fit's own (:data:`SURFACE_DIRECTION_FLOOR`).
    max_std : float
        Largest angular uncertainty [rad] of a fitted normal for the fit to be taken (a larger one means
        neighbours that do not fix the shape, e.g. one finger row on a barrel), from the residuals; below the
        paper rule's own (0.25 rad), so that a fit is taken only where it is the better estimate. (Where the
        nails' covariance is given, the normal must also be better known than the rule under the nails' own
        errors: :func:`surface_directions`.)
    """

    radius: float = 0.05
    scale: float = 0.0005
    max_deviation: float = np.deg2rad(50.0)
    floor: float = SURFACE_DIRECTION_FLOOR
    max_std: float = 0.2

    def __post_init__(self) -> None:
        for name in ("radius", "scale", "max_deviation", "max_std"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise EstimationError(f"SurfaceParams.{name} must be a finite number > 0, got {v!r}")
        if not (np.isfinite(self.floor) and self.floor >= 0):
            raise EstimationError(f"SurfaceParams.floor must be a finite number >= 0 radians, got {self.floor!r}")


@dataclasses.dataclass(frozen=True)
class SurfaceDirections:
    """Pad directions of every grasp's contacts from the fitted surface.

    Attributes
    ----------
    directions : (G, 5, 3) array
        Unit pad directions (nail -> pad, into the object), NaN where there is no contact.
    direction_std : (G, 5) array
        Their angular uncertainty [rad, 1 sigma] (the rule's where the rule stands).
    shape : (G, 5) array of str
        ``"plane"``, ``"sphere"``, ``"cylinder"``, ``"rule"`` (no fit taken) or ``""`` (no contact).
    rule_error : RuleError or None
        The paper rule's angular error measured where a fit took a contact (:func:`rule_error_from_comparisons`);
        None when not asked for.
    shapes : tuple of dict
        The fitted shapes, each the surface the nails lie on at their offsets, in the nails' frame (metres):
        ``{"kind": "plane", "normal": n, "offset": b}`` (the points with ``n . x = b``, ``n`` outward),
        ``{"kind": "sphere", "center": c, "radius": r}``, ``{"kind": "cylinder", "axis": a, "point": o,
        "radius": r}``, each with ``"contacts"``: the ``[grasp, finger]`` index pairs whose direction it gives.
    gradient : (G, 5, 5, 3, 3) array or None
        How each fitted direction turns with the nails of its own grasp, ``[g, j, i] = d u_j / d x_i``: the
        shape's normal evaluated at the nail (``-(I - n n^T) / |x - p|`` on a ball, the same across the axis on a
        barrel, zero on a plane) and the shape itself, which the grasp's nails help fix (the more, the fewer
        grasps share it); zero where the rule stands. A nail off along a convex part carries its contact less
        far than itself (by ``r / (r + d)`` on a shape many grasps fix), so the direction's error and the nails'
        are not independent.
    """

    directions: np.ndarray
    direction_std: np.ndarray
    shape: np.ndarray
    rule_error: RuleError | None = None
    gradient: np.ndarray | None = None
    shapes: tuple = ()


@dataclasses.dataclass(frozen=True)
class RuleError:
    """The paper rule's direction error on one recording, from its comparisons with the fitted surface.

    Attributes
    ----------
    sin2 : float
        ``E[sin² θ]`` of the angle ``θ`` between the rule's and the true pad direction (the part across ``u``).
    chord2 : float
        ``E[(1 - cos θ)²]`` (the part along ``u``: a large error also pulls the contact towards the nail).
    n : int
        Comparisons behind them (the prior counts for :data:`RULE_PRIOR_WEIGHT` more).
    rms_deg : float
        The comparisons' RMS angle [deg] alone (NaN without comparisons), for reports.
    """

    sin2: float
    chord2: float
    n: int
    rms_deg: float

    @property
    def std(self) -> float:
        """The equivalent per-axis angular uncertainty [rad] across the pad, ``sqrt(sin2 / 2)``."""
        return float(np.sqrt(self.sin2 / 2))


def rule_error_from_comparisons(rule: np.ndarray, fitted: np.ndarray, prior_std: float,
                                prior_weight: float = RULE_PRIOR_WEIGHT) -> RuleError:
    """The rule's direction-error moments from ``n`` comparisons of its directions ``rule`` ``[n, 3]`` with the
    fitted surface's ``fitted`` ``[n, 3]`` (unit vectors) at the same contacts.

    Where a surface fit takes a contact its direction errs by a degree or two, so the angle between the two is
    the rule's own error there, on this object and hand; a part held once (where only the rule stands) is taken to
    be held the same way (an assumption: the comparisons cannot see a grasp no fit takes). The rule's errors are heavy-tailed (a few grasps where its geometry is off by tens of degrees),
    so their *second moments* are measured, not a Gaussian scale: ``sin2 = E[sin² θ]``, ``chord2 = E[(1 - cos
    θ)²]``, each shrunk towards the prior ``prior_std`` (the first-order model's per-axis angle: ``sin2 = 2 σ²``,
    ``chord2 = 2 σ⁴``, as for a Rayleigh angle) with the weight of ``prior_weight`` comparisons. The fit's own
    error is left in (a slightly larger, conservative moment).
    """
    R = np.asarray(rule, float).reshape(-1, 3)
    F = np.asarray(fitted, float).reshape(-1, 3)
    ok = np.all(np.isfinite(R), axis=1) & np.all(np.isfinite(F), axis=1)
    c = np.clip(np.einsum("ij,ij->i", R[ok], F[ok]), -1.0, 1.0)
    n = int(c.size)
    s0, c0 = 2 * prior_std**2, 2 * prior_std**4
    w = float(prior_weight)
    sin2 = (float(np.sum(1 - c**2)) + w * s0) / (n + w) if n + w > 0 else s0
    chord2 = (float(np.sum((1 - c) ** 2)) + w * c0) / (n + w) if n + w > 0 else c0
    rms = float(np.degrees(np.sqrt(np.mean(np.arccos(c) ** 2)))) if n else float("nan")
    return RuleError(sin2, chord2, n, rms)


def surface_directions(nails: np.ndarray | Sequence[np.ndarray], fingers: np.ndarray, offsets: np.ndarray,
                       rule_std: float, params: SurfaceParams | None = None,
                       nail_cov: np.ndarray | None = None, compare: bool = False) -> SurfaceDirections:
    """Pad directions from the surface all grasps' nails sample (module docstring).

    Parameters
    ----------
    nails : (G, 5, 3) array-like
        Each grasp's nail diodes, thumb..little, in one frame (the object frame), metres; NaN where unseen.
    fingers : (G, 5) bool
        The fingers in contact.
    offsets : (G, 5) array
        Each finger's nail-to-pad distance [m] (its hand's calibrated offsets).
    rule_std : float
        Angular uncertainty [rad] of the paper's rule, for the contacts where the rule stands.
    params : SurfaceParams, optional
    nail_cov : (G, 15, 15) array, optional
        Each grasp's nails' joint covariance [m²] (thumb..little, x y z each; NaN where unknown), e.g. the
        estimator's. A fitted normal's uncertainty is then at least what the other grasps' errors put into the
        fit (:func:`_nail_normal_covs`): the nails of different grasps are off by their own pose-chain errors,
        which the residuals of a patch one or two grasps fix do not show. A grasp's own nails' errors reach its
        contacts through :attr:`SurfaceDirections.gradient` instead, which moves them with the shape. A shape's
        contact is taken only where its normal is better known than the rule's direction (``rule_std``) under
        every grasp's nail errors as well (the others keep the rule): a patch that two grasps' finger rows fix
        along one line has small residuals but a tilt about that line their pose chains leave open.
    compare : bool
        Also measure the paper rule's error where a fit took a contact (:attr:`SurfaceDirections.rule_error`,
        :func:`rule_error_from_comparisons`; contacts where the rule cannot tell the direction,
        :func:`~dualgrasp_fg.calibration.rule_across_row`, are not compared: their error has its own model).
    """
    from .calibration import offset_directions

    p = params if params is not None else SurfaceParams()
    N = np.asarray(nails, float).reshape(-1, 5, 3)
    F = np.asarray(fingers, bool).reshape(-1, 5) & np.all(np.isfinite(N), axis=2)
    D = np.asarray(offsets, float).reshape(-1, 5)
    G = N.shape[0]
    rule = np.stack([offset_directions(N[g], F[g]) for g in range(G)]) if G else np.zeros((0, 5, 3))
    F &= np.all(np.isfinite(rule), axis=2)
    out = np.where(F[..., None], rule, np.nan)
    std = np.where(F, float(rule_std), np.nan)
    shape = np.where(F, "rule", "").astype(object)
    grad = np.zeros((G, 5, 5, 3, 3))
    gi, fi = np.nonzero(F)
    X, L, U = N[gi, fi], D[gi, fi], rule[gi, fi]
    shapes = []
    for shape_, geo, cov, idx in _with_strays(_segment(X, L, U, gi, p), X, L, U, p):
        ii = np.asarray(idx, dtype=int)
        Jq, Nq = _fit_jacobians(shape_, cov, X, L, ii)
        Hi = _fit_hessian_inverse(Jq) if ii.size else None
        infl = _shape_influence(shape_, geo, Jq, Nq, Hi, X, ii) if Hi is not None else None
        # the other grasps' nails' errors in the fitted normal; a grasp's own reach its contacts through the
        # gradient below (all of them, where the shape's response to its nails is not formed)
        ncov, every = (_nail_normal_covs(shape_, geo, cov, Jq, Hi, X, gi, fi, ii, nail_cov,
                                         leave_own=infl is not None)
                       if nail_cov is not None and Hi is not None else ({}, None))
        # a fit is taken where its normal is better known than the rule's direction under every nail's error too
        # (the residuals of a patch two grasps' finger rows fix along one line do not show how little its tilt
        # about that line is known); first order, the grasps' errors independent, which likely overstates it
        taken = [every is None or _normal_std(shape_, geo, every, X[k]) < rule_std for k in idx]
        if any(taken):
            shapes.append({**_describe(shape_, geo),
                           "contacts": [[int(gi[k]), int(fi[k])] for k, ok in zip(idx, taken) if ok]})
        for t, k in enumerate(idx):
            if not taken[t]:
                continue
            sd = _normal_std(shape_, geo, cov, X[k])
            if ncov.get(int(gi[k])) is not None:
                sd = max(sd, _normal_std(shape_, geo, ncov[int(gi[k])], X[k]))
            out[gi[k], fi[k]] = -_normal(shape_, geo, X[k])
            grad[gi[k], fi[k], fi[k]] = -_normal_gradient(shape_, geo, X[k])
            if infl is not None:    # and through the shape, which this grasp's nails help fix
                for s_, i in enumerate(idx):
                    if gi[i] == gi[k]:
                        grad[gi[k], fi[k], fi[i]] -= infl[0][t] @ infl[1][s_]
            std[gi[k], fi[k]] = float(np.hypot(sd, p.floor))
            shape[gi[k], fi[k]] = shape_
    rerr = _compare(N, F, rule, out, shape, rule_std) if compare else None
    return SurfaceDirections(out, std, shape, rerr, grad, tuple(shapes))


def _describe(shape: str, geo) -> dict:
    """A fitted shape as :attr:`SurfaceDirections.shapes` holds it (floats and lists: JSON-ready)."""
    if shape == "plane":
        return {"kind": "plane", "normal": [float(v) for v in geo[0]], "offset": float(geo[1])}
    if shape == "sphere":
        return {"kind": "sphere", "center": [float(v) for v in geo[0]], "radius": float(geo[1])}
    a, o, r = geo
    o = np.asarray(o, float) - (np.asarray(o, float) @ a) * a      # the axis point nearest the origin
    return {"kind": "cylinder", "axis": [float(v) for v in a], "point": [float(v) for v in o], "radius": float(r)}


def _fit_jacobians(shape: str, cov, X: np.ndarray, L: np.ndarray, idx: np.ndarray):
    """Central-difference Jacobians in the shape's parameters ``q`` (``cov``'s) at the nails ``idx``: of the level
    residuals ``[n, nq]`` and of the outward normals ``[n, 3, nq]``."""
    _, q, (shape_, base) = cov
    h = 1e-7
    J = np.zeros((idx.size, len(q)))
    Nq = np.zeros((idx.size, 3, len(q)))
    for i in range(len(q)):
        a, b = q.copy(), q.copy()
        a[i] += h
        b[i] -= h
        ga, gb = _unpack(shape_, a, base), _unpack(shape_, b, base)
        J[:, i] = (_residual(shape, ga, X[idx], L[idx]) - _residual(shape, gb, X[idx], L[idx])) / (2 * h)
        Nq[:, :, i] = [(_normal(shape, ga, X[k]) - _normal(shape, gb, X[k])) / (2 * h) for k in idx]
    return J, Nq


def _fit_hessian_inverse(J: np.ndarray) -> np.ndarray | None:
    """``(J^T J)^-1``, or None where the nails do not fix the shape."""
    H = J.T @ J
    if not np.all(np.isfinite(H)) or np.linalg.cond(H) > 1e14:
        return None
    return np.linalg.inv(H)


def _shape_influence(shape: str, geo, J: np.ndarray, Nq: np.ndarray, Hi: np.ndarray, X: np.ndarray,
                     idx: np.ndarray) -> tuple:
    """How the fitted shape moves with its nails ``idx``: ``(dn/dq [n, 3, nq] at each nail, dq/dx [n, nq, 3] of
    each nail)`` for the least-squares fit of the level residuals (``dq/dx_k = -H^-1 J_k^T n_k^T``, ``J`` the
    residuals' Jacobian in the parameters, ``H = J^T J``; a nail moves its residual along its normal)."""
    n = _normals(shape, geo, X[idx])
    dq_dr = -Hi @ J.T                                        # [nq, n]
    return Nq, dq_dr.T[:, :, None] * n[:, None, :]


def _normal_gradient(shape: str, geo, x: np.ndarray) -> np.ndarray:
    """``d n / d x`` ``[3, 3]`` of :func:`_normal` at ``x``, the shape held fixed."""
    if shape == "plane":
        return np.zeros((3, 3))
    if shape == "sphere":
        v = x - geo[0]
        r = float(np.linalg.norm(v))
        n = v / r
        return (np.eye(3) - np.outer(n, n)) / r
    a, o, _ = geo
    v = x - o
    w = v - (v @ a) * a
    r = float(np.linalg.norm(w))
    n = w / r
    return (np.eye(3) - np.outer(n, n)) @ (np.eye(3) - np.outer(a, a)) / r


def _compare(N: np.ndarray, F: np.ndarray, rule: np.ndarray, fitted: np.ndarray, shape: np.ndarray,
             rule_std: float) -> RuleError:
    """:func:`rule_error_from_comparisons` over the fitted contacts ``shape`` ``[G, 5]`` whose rule direction the
    geometry does not rule out (not :func:`~dualgrasp_fg.calibration.rule_across_row`)."""
    from .calibration import rule_across_row

    use = F & (shape != "rule") & (shape != "")
    for g in range(N.shape[0]):
        use[g] &= ~rule_across_row(N[g], F[g])[0]
    return rule_error_from_comparisons(rule[use], fitted[use], rule_std)


@dataclasses.dataclass(frozen=True)
class PadDirections:
    """Every grasp's pad directions with their error model, as ``ContactUncertainty`` asks (:func:`pad_directions`).

    Attributes
    ----------
    directions : tuple of (5, 3) arrays or None
        Per grasp, the unit pad directions, or None where the paper's rule is taken (a function of the nails,
        so that :func:`~dualgrasp_fg.estimate._common.contacts_with_covariance` propagates through it).
    direction_std : tuple of float or (5,) arrays
        Per grasp, the angular uncertainty [rad] of the first-order model (a fitted direction's own).
    moments : (G, 5, 3, 3) array
        The direction error's second moment where it replaces the first-order model
        (:func:`~dualgrasp_fg.calibration.rule_direction_moments`), NaN elsewhere (all NaN with
        ``rule_error="fixed"``).
    rule_error : RuleError or None
        The rule's error measured on the recording (``rule_error="calibrated"``).
    mode : str
        The rule-error model used (one of :data:`~dualgrasp_fg.calibration.RULE_ERRORS`).
    source : (G, 5) array of str
        Where each contact's direction comes from: a fitted ``"plane"``, ``"sphere"`` or ``"cylinder"``, the
        paper's ``"rule"``, or ``""`` (no contact).
    across_row : (G, 5) bool array
        Contacts of a finger row without the thumb (:func:`~dualgrasp_fg.calibration.rule_across_row`), where the
        rule cannot tell the pad's direction about the row.
    gradients : tuple of (5, 5, 3, 3) arrays or None
        Per grasp, how each given direction turns with the grasp's nails (:attr:`SurfaceDirections.gradient`), for
        the contacts' covariance; None where the directions are the rule's (a function of the nails already).
    shapes : tuple of dict
        The object's surface as the fit found it (:attr:`SurfaceDirections.shapes`; empty with the paper's rule).
    """

    directions: tuple
    direction_std: tuple
    moments: np.ndarray
    rule_error: RuleError | None
    mode: str
    source: np.ndarray
    across_row: np.ndarray
    gradients: tuple = ()
    shapes: tuple = ()

    def summary(self) -> dict:
        """What a model records of its contacts' pad directions (``meta["contacts"]``): the rule-error model, the
        error measured on the recording (or None), the count of contacts per source, the thumbless-row contacts,
        every grasp's five sources and the fitted surface (``shapes``, contacts named ``[grasp, finger]``)."""
        src = [s for s in self.source.ravel() if s]
        r = self.rule_error

        def num(x) -> float | None:  # as MODEL.json stores it (NaN: null)
            return float(x) if np.isfinite(x) else None

        return {
            "rule_error": self.mode,
            "rule_error_measured": None if r is None else {
                "sin2": num(r.sin2), "chord2": num(r.chord2), "n": int(r.n), "rms_deg": num(r.rms_deg),
                "std_rad": num(r.std)},
            "sources": {k: src.count(k) for k in sorted(set(src))},
            "across_row": int(self.across_row.sum()),
            "per_grasp": [list(map(str, row)) for row in self.source],
            "shapes": [{**{k: v for k, v in sh.items() if k != "contacts"},
                        "contacts": [[int(g), FINGER_NAMES[f]] for g, f in sh["contacts"]]} for sh in self.shapes],
        }


def pad_directions(nails: np.ndarray, fingers: np.ndarray, offsets: np.ndarray, direction: str = "surface",
                   direction_std: float = 0.25, rule_error: str | None = None,
                   nail_cov: np.ndarray | None = None, params: SurfaceParams | None = None) -> PadDirections:
    """Pad directions and their error model for every grasp (``nails`` ``[G, 5, 3]`` in the object frame,
    ``fingers`` ``[G, 5]``, ``offsets`` ``[G, 5]`` metres, ``nail_cov`` as in :func:`surface_directions`).

    ``direction``: ``"paper"`` (the rule everywhere) or ``"surface"`` (:func:`surface_directions`, the rule where
    no fit takes a contact). ``rule_error`` (:data:`~dualgrasp_fg.calibration.RULE_ERRORS`; None: ``"calibrated"``
    with the surface, whose fit gives the comparisons at no cost, ``"geometry"`` with the paper's rule, which
    would have to run the fit for them) sets the error of the contacts where the rule stands. ``"calibrated"``
    with ``direction="paper"`` runs the surface fit for its comparisons only; the directions stay the rule's.
    """
    from .calibration import RULE_ERRORS, offset_directions, rule_across_row, rule_direction_moments

    mode = rule_error if rule_error is not None else ("calibrated" if direction == "surface" else "geometry")
    if mode not in RULE_ERRORS:
        raise EstimationError(f"rule_error must be one of {', '.join(RULE_ERRORS)}, got {mode!r}")
    if direction not in DIRECTIONS:
        raise EstimationError(f"direction must be one of {', '.join(DIRECTIONS)}, got {direction!r}")
    N = np.asarray(nails, float).reshape(-1, 5, 3)
    F = np.asarray(fingers, bool).reshape(-1, 5)
    G = N.shape[0]
    sd = None
    if G and (direction == "surface" or mode == "calibrated"):
        sd = surface_directions(N, F, offsets, direction_std, params, nail_cov=nail_cov,
                                compare=mode == "calibrated")
    rerr = sd.rule_error if sd is not None else None
    moments = np.full((G, 5, 3, 3), np.nan)
    across = np.stack([rule_across_row(N[g], F[g])[0] for g in range(G)]) if G else np.zeros((0, 5), bool)
    if mode != "fixed":
        s2, c2 = (rerr.sin2, rerr.chord2) if rerr is not None else (None, None)
        for g in range(G):
            if direction == "surface" and sd is not None:
                M = rule_direction_moments(N[g], F[g], direction_std, mode, s2, c2, directions=sd.directions[g])
                # a fitted direction keeps the fit's own uncertainty, except across a finger row without the
                # thumb: the fit was checked against the rule's direction there, which runs along the row
                M[(sd.shape[g] != "rule") & ~across[g]] = np.nan
            else:
                M = rule_direction_moments(N[g], F[g], direction_std, mode, s2, c2)
            moments[g] = M
    if direction == "surface" and sd is not None:
        return PadDirections(tuple(sd.directions), tuple(sd.direction_std), moments, rerr, mode,
                             np.asarray(sd.shape, dtype=object), across,
                             tuple(sd.gradient) if sd.gradient is not None else (None,) * G, sd.shapes)
    ruled = [np.all(np.isfinite(offset_directions(N[g], F[g])), axis=1) for g in range(G)]
    source = np.where(F & np.stack(ruled), "rule", "").astype(object) if G else np.zeros((0, 5), dtype=object)
    return PadDirections((None,) * G, (float(direction_std),) * G, moments, rerr, mode, source, across, (None,) * G)


def _with_strays(segments: list, X: np.ndarray, L: np.ndarray, U: np.ndarray, p: SurfaceParams) -> list:
    """The segments, each nail no shape took given to the shape it lies on (within three scales, the nearest;
    its normal fixed there and within the largest deviation of the rule's): a shape's last few nails."""
    taken = np.zeros(len(X), bool)
    for seg in segments:
        taken[seg[3]] = True
    extra: list[list[int]] = [[] for _ in segments]
    for k in np.flatnonzero(~taken):
        r = [abs(_residual(sh, geo, X[k][None], L[k:k + 1])[0])
             if -_normal(sh, geo, X[k]) @ U[k] > np.cos(p.max_deviation) else np.inf for sh, geo, _, _ in segments]
        if r and min(r) < 3 * p.scale:
            j = int(np.argmin(r))
            sh, geo, cov, _ = segments[j]
            if _normal_std(sh, geo, cov, X[k]) < p.max_std:
                extra[j].append(int(k))
    return [(sh, geo, cov, list(idx) + extra[j]) for j, (sh, geo, cov, idx) in enumerate(segments)]


def _candidates(X: np.ndarray, U: np.ndarray, grasp: np.ndarray, p: SurfaceParams):
    """``(shape, nail indices)`` to fit: every grasp alone and with every grasp whose nails come within the radius
    of its own and which is one of its :data:`_NEIGHBOURS` nearest or has it among its own; spheres and cylinders
    to all their nails, planes to the nails facing one way (a thin part's two faces are two planes); and planes to
    the nails within the radius of each nail facing its way."""
    gs = np.unique(grasp)
    sets = [grasp == g for g in gs]
    dmin = np.full((gs.size, gs.size), np.inf)
    for i, g in enumerate(gs):
        for j in range(i + 1, gs.size):
            dmin[i, j] = dmin[j, i] = np.min(np.linalg.norm(X[grasp == g][:, None] - X[grasp == gs[j]][None],
                                                            axis=2))
    # each grasp with its nearest neighbours only: the pairs' fits are seeds, refitted to every nail they explain,
    # and a long recording's many grasps would otherwise make their number grow with its square
    near = np.zeros_like(dmin, bool)
    for i in range(gs.size):
        order = np.argsort(dmin[i], kind="stable")[:_NEIGHBOURS]
        near[i, order[dmin[i, order] < p.radius]] = True
    for i in range(gs.size):
        for j in range(i + 1, gs.size):
            if near[i, j] or near[j, i]:
                sets.append((grasp == gs[i]) | (grasp == gs[j]))
    out = []
    for m in sets:
        idx = np.flatnonzero(m)
        out += [("sphere", idx), ("cylinder", idx)]
        for k in idx:
            side = idx[U[idx] @ U[k] > np.cos(np.deg2rad(45.0))]
            out.append(("plane", side))
    for kk in range(len(X)):  # and the nails near each one facing its way, whichever grasp (a slab's thumb side)
        near = (np.linalg.norm(X - X[kk], axis=1) < p.radius) & (U @ U[kk] > np.cos(np.deg2rad(45.0)))
        out.append(("plane", np.flatnonzero(near)))
    return out


def _segment(X: np.ndarray, L: np.ndarray, U: np.ndarray, grasp: np.ndarray, p: SurfaceParams) -> list:
    """The object's surface as shapes, each with the nails it explains: ``[(shape, geometry, covariance,
    nail indices)]``. Greedy, as in RANSAC shape detection: of the candidate fits (:func:`_candidates`) the one
    that explains the most free nails (a soft count: ``1 - (r / 3 scale)²`` per nail within three scales whose
    rule direction the normal agrees with) is refitted to them and takes those whose normal it fixes; repeated
    while a shape explains :data:`_MIN_SUPPORT` nails or more."""
    todo, seen = [], set()
    for shape, idx in _candidates(X, U, grasp, p):
        key = (shape, tuple(idx))
        if key not in seen and idx.size >= _MIN_POINTS[shape]:
            seen.add(key)
            todo.append((shape, idx))
    fits = _fit_candidates(todo, X, L, U, p.scale)
    free = np.ones(len(X), bool)
    out = []
    held = [_explained(sh, geo, X, L, U, p) for sh, geo in fits]   # a candidate's geometry does not change
    while fits:
        scores = [float(np.sum(w[free[idx]])) - 0.1 * _N_PARAMS[sh] for (sh, _), (idx, w) in zip(fits, held)]
        i = int(np.argmax(scores))
        shape, geo = fits.pop(i)
        held.pop(i)
        if scores[i] < _MIN_SUPPORT:
            break
        inl = np.flatnonzero(_support(shape, geo, X, L, U, free, p)[1])
        f = _fit(shape, X[inl], L[inl], U[inl], None, p.scale, start=_start_of(shape, geo))
        if f is None:
            continue
        geo, _, cov = f
        inl = np.flatnonzero(_support(shape, geo, X, L, U, free, p)[1])
        pieces = _as_planes(shape, geo, X, L, inl, p) if shape != "plane" else None
        for shape_, geo_, cov_, idx in pieces or [(shape, geo, cov, inl)]:
            keep = [k for k in idx if _normal_std(shape_, geo_, cov_, X[k]) < p.max_std]
            if len(keep) >= _MIN_SUPPORT or (pieces and keep):
                out.append((shape_, geo_, cov_, keep))
                free[keep] = False
    return out


def _fit_candidates(todo: list, X: np.ndarray, L: np.ndarray, U: np.ndarray, scale: float) -> list:
    """``[(shape, geometry)]`` of the candidates ``todo`` ``[(shape, nail indices)]`` that fit, in their order:
    the soft-L1 fit of :func:`_fit`, by :func:`~dualgrasp_fg._batch_lsq.robust_fits` for all candidates of one
    shape and about one size at once, from each of its starts (:func:`_starts`), the lowest cost kept."""
    from ._batch_lsq import robust_fits

    rows: dict[tuple[str, int], list] = {}                   # (shape, padded size) -> [(candidate, q0, base, idx)]
    for c, (shape, idx) in enumerate(todo):
        for q0, base in _starts(shape, X[idx], L[idx], U[idx], _unit(-U[idx].mean(axis=0))):
            rows.setdefault((shape, 1 << int(np.ceil(np.log2(idx.size)))), []).append((c, q0, base, idx))
    best: dict[int, tuple[float, tuple]] = {}
    for (shape, n), rs in rows.items():
        pad = np.array([np.r_[idx, np.full(n - idx.size, idx[0])] for _, _, _, idx in rs])
        mask = np.arange(n)[None] < np.array([idx.size for _, _, _, idx in rs])[:, None]
        base = {k: np.array([b[k] for _, _, b, _ in rs]) for k in rs[0][2]}
        Xb, Lb = X[pad], L[pad]

        def fun_jac(q, sel, base=base, Xb=Xb, Lb=Lb, shape=shape):
            return _batch_residuals(shape, q, {k: v[sel] for k, v in base.items()}, Xb[sel], Lb[sel])

        q, cost = robust_fits(fun_jac, np.array([q0 for _, q0, _, _ in rs]), mask, scale)
        for (c, _, b, _), qi, ci in zip(rs, q, cost):
            if np.isfinite(ci) and np.all(np.isfinite(qi)) and (c not in best or ci < best[c][0]):
                best[c] = (float(ci), _unpack(shape, qi, b))
    out = []
    for c, (shape, _) in enumerate(todo):
        if c in best and (shape == "plane" or 0 < best[c][1][-1] < 1.0):   # a shape of plausible size
            out.append((shape, best[c][1]))
    return out


def _as_planes(shape: str, geo, X, L, inl: np.ndarray, p: SurfaceParams):
    """The nails ``inl`` a sphere or cylinder explains as planes instead, one per group facing one way, when
    that is the better model by the Bayesian information criterion (on the nails of the groups of four or more):
    a slab's two faces also lie near a barrel. None when the planes are not better or not fixed by their nails."""
    nrm = _normals(shape, geo, X[inl])
    groups, left = [], np.ones(len(inl), bool)
    while left.any():
        k = int(np.flatnonzero(left)[0])
        g = left & (nrm @ nrm[k] > np.cos(np.deg2rad(30.0)))
        groups.append(inl[g])
        left &= ~g
    pieces, rss = [], 0.0
    for idx in groups:
        if idx.size < _MIN_POINTS["plane"] + 1:
            continue  # too few to test a plane (three fit any): compared on neither side, these stay free
        n0 = _unit(np.mean([_normal(shape, geo, x) for x in X[idx]], axis=0))
        f = _fit("plane", X[idx], L[idx], None, n0, p.scale)
        if f is None:
            return None
        rss += float(np.sum(f[1] ** 2))
        pieces.append(("plane", f[0], f[2], idx))
    if not pieces:
        return None
    covered = np.concatenate([pc[3] for pc in pieces])
    n = covered.size
    own = float(np.sum(_residual(shape, geo, X[covered], L[covered]) ** 2))

    def bic(rss_: float, k: int) -> float:  # Gaussian residuals of unknown scale (floored at 10 µm)
        return n * np.log(rss_ / n + 1e-10) + k * np.log(n)

    if bic(rss, _N_PARAMS["plane"] * len(pieces)) < bic(own, _N_PARAMS[shape]):
        return pieces
    return None


def _support(shape: str, geo, X, L, U, free, p: SurfaceParams):
    """``(soft count, inlier mask [n])`` of the free nails a fitted shape explains."""
    idx, w = _explained(shape, geo, X, L, U, p)
    inl = np.zeros(len(X), bool)
    inl[idx[free[idx]]] = True
    return float(np.sum(w[free[idx]])), inl


def _explained(shape: str, geo, X, L, U, p: SurfaceParams) -> tuple[np.ndarray, np.ndarray]:
    """The nails a fitted shape explains, free or not: their indices (ascending) and soft weights
    ``1 - (r / 3 scale)²`` (within three scales, the normal within :attr:`SurfaceParams.max_deviation` of the
    rule's direction). A shape's score over the free nails is the sum of the free ones' weights."""
    r = _residual(shape, geo, X, L) / (3 * p.scale)
    agree = np.einsum("ij,ij->i", -_normals(shape, geo, X), U) > np.cos(p.max_deviation)
    idx = np.flatnonzero(agree & (np.abs(r) < 1))
    return idx, 1 - r[idx] ** 2


def _start_of(shape: str, geo) -> list:
    """The fit's starting point ``[(q0, base)]`` at a given geometry (to refit a shape to its inliers)."""
    if shape == "plane":
        return [(np.array([0.0, 0.0, geo[1]]), {"n0": geo[0], "t": _basis(geo[0])})]
    if shape == "sphere":
        return [(np.r_[geo[0], geo[1]], {})]
    a, o, r = geo
    t = _basis(a)
    return [(np.r_[0.0, 0.0, t @ (o - (o @ a) * a), r], {"a0": a, "t": t, "o": np.zeros(3)})]


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _basis(e: np.ndarray) -> np.ndarray:
    """Two unit vectors ``[2, 3]`` orthogonal to the unit ``e`` and to each other."""
    t = np.eye(3)[int(np.argmin(np.abs(e)))]
    a = _unit(np.cross(e, t))
    return np.stack([a, np.cross(e, a)])


# Each shape is a parameter vector with a base frame kept in the closure of the fit: plane (n0 + tangent
# step, offset b), sphere (centre, radius), cylinder (axis a0 + tangent step, a point of the axis in the
# plane across a0 as two coordinates, radius). ``_unpack`` turns the vector into the geometric quantities.

def _unpack(shape: str, q: np.ndarray, base: dict):
    if shape == "plane":
        return _unit(base["n0"] + q[:2] @ base["t"]), q[2]
    if shape == "sphere":
        return q[:3], q[3]
    a = _unit(base["a0"] + q[:2] @ base["t"])
    return a, base["o"] + q[2:4] @ base["t"], q[4]


def _residual(shape: str, geo, X: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Level residuals ``[n]`` [m]: each nail's distance from the surface minus its own offset."""
    if shape == "plane":
        n, b = geo
        return X @ n - b - L
    if shape == "sphere":
        c, r = geo
        return np.linalg.norm(X - c, axis=1) - r - L
    a, o, r = geo
    v = X - o
    return np.linalg.norm(v - np.outer(v @ a, a), axis=1) - r - L


def _residual_jacobian(shape: str, q: np.ndarray, base: dict, X: np.ndarray) -> np.ndarray:
    """``d r / d q`` ``[n, nq]`` of :func:`_residual` at :func:`_unpack` ``(shape, q, base)`` (the levels do not
    enter it)."""
    one = {k: np.asarray(v, float)[None] for k, v in base.items()}
    return _batch_residuals(shape, np.asarray(q, float)[None], one, X[None], np.zeros((1, len(X))))[1][0]


def _batch_residuals(shape: str, Q: np.ndarray, base: dict, X: np.ndarray, L: np.ndarray):
    """Level residuals ``[B, n]`` and their Jacobians ``[B, n, nq]`` of ``B`` fits of one shape at once: parameters
    ``Q`` ``[B, nq]`` in :func:`_unpack`'s layout, ``base`` its entries stacked ``[B, ...]``, nails ``X`` ``[B, n, 3]``
    at levels ``L`` ``[B, n]``. A tangent step ``s`` of a unit direction ``e = unit(e0 + s t)`` turns it by
    ``(I - e eᵀ) t / |e0 + s t|``."""
    if shape == "sphere":
        v = X - Q[:, None, :3]
        dist = np.linalg.norm(v, axis=2)
        J = np.concatenate([-v / dist[..., None], -np.ones(dist.shape + (1,))], axis=2)
        return dist - Q[:, 3:4] - L, J
    t = base["t"]                                                       # [B, 2, 3]
    m = base["n0" if shape == "plane" else "a0"] + np.einsum("bi,bij->bj", Q[:, :2], t)
    mn = np.linalg.norm(m, axis=1)
    e = m / mn[:, None]
    de = (t - np.einsum("bi,bj->bij", np.einsum("bij,bj->bi", t, e), e)) / mn[:, None, None]   # d e / d s_i
    ones = -np.ones(X.shape[:2] + (1,))
    if shape == "plane":
        return np.einsum("bnj,bj->bn", X, e) - Q[:, 2:3] - L, np.concatenate(
            [np.einsum("bnj,bij->bni", X, de), ones], axis=2)
    v = X - (base["o"] + np.einsum("bi,bij->bj", Q[:, 2:4], t))[:, None]
    along = np.einsum("bnj,bj->bn", v, e)
    w = v - along[..., None] * e[:, None]
    dist = np.linalg.norm(w, axis=2)
    w = w / dist[..., None]
    # r = |w| - R - L with w the part of v across the axis: d r / d e = -(v . e) ŵ, d r / d o = -ŵ (ŵ ⊥ e)
    J = np.concatenate([-along[..., None] * np.einsum("bnj,bij->bni", w, de),
                        -np.einsum("bnj,bij->bni", w, t), ones], axis=2)
    return dist - Q[:, 4:5] - L, J


def _normal(shape: str, geo, x: np.ndarray) -> np.ndarray:
    """Outward unit normal ``[3]`` of the fitted shape at (the nail) ``x``."""
    return _normals(shape, geo, np.asarray(x, float)[None])[0]


def _normals(shape: str, geo, X: np.ndarray) -> np.ndarray:
    """Outward unit normals ``[n, 3]`` of the fitted shape at the nails ``X`` ``[n, 3]``."""
    if shape == "plane":
        return np.broadcast_to(geo[0], X.shape).copy()
    if shape == "sphere":
        return _unit(X - geo[0])
    a, o, _ = geo
    v = X - o
    return _unit(v - np.outer(v @ a, a))


def _fit(shape: str, X: np.ndarray, L: np.ndarray, U: np.ndarray | None, n0, scale: float, start=None):
    """``(geometry, residuals [n], covariance of the geometry's normal-relevant vector)`` of the robust fit of
    ``shape`` to nails ``X`` at levels ``L`` (rule directions ``U``), started from the outward normal guess ``n0``
    at the contact; None when
    the fit fails or is degenerate."""
    best = None
    for q0, base in (start if start is not None else _starts(shape, X, L, U, n0)):
        try:
            r = least_squares(lambda q, b=base: _residual(shape, _unpack(shape, q, b), X, L), q0,
                              jac=lambda q, b=base: _residual_jacobian(shape, q, b, X),
                              loss="soft_l1", f_scale=scale, method="trf", max_nfev=60)
        except (ValueError, np.linalg.LinAlgError):
            continue
        if not np.all(np.isfinite(r.x)) or (best is not None and r.cost >= best[0].cost):
            continue
        best = (r, base)
    if best is None:
        return None
    r, base = best
    geo = _unpack(shape, r.x, base)
    if shape != "plane" and not (0 < geo[-1] < 1.0):
        return None  # a shape of no plausible size
    return geo, r.fun, _geo_cov(r, scale, (shape, base))


def _starts(shape: str, X: np.ndarray, L: np.ndarray, U: np.ndarray | None, n0: np.ndarray):
    """Starting points ``(q0, base)`` of a fit."""
    if shape == "plane":
        return [(np.array([0.0, 0.0, float(np.median(X @ n0 - L))]), {"n0": n0, "t": _basis(n0)})]
    if shape == "sphere":
        c, r = _algebraic_circle(X, L)
        if c is None:
            return []
        return [(np.r_[c, r], {})]
    starts = []
    for a0 in _axis_guesses(X, n0, U if U is not None else np.zeros((0, 3))):
        t = _basis(a0)
        c, r = _algebraic_circle(X @ t.T, L)
        if c is None:
            continue
        starts.append((np.r_[0.0, 0.0, c, r], {"a0": a0, "t": t, "o": np.zeros(3)}))
    return starts


def _axis_guesses(X: np.ndarray, n0: np.ndarray, U: np.ndarray) -> list[np.ndarray]:
    """Candidate cylinder axes: the direction across the neighbours' rule directions ``U`` (a barrel's normals
    are all across its axis, and the rule keeps each grasp's direction across its finger row), and the nails'
    principal directions roughly across the contact's normal (a grasp's finger row runs along a barrel)."""
    _, _, vt = np.linalg.svd(U, full_matrices=False)
    C = X - X.mean(axis=0)
    _, _, vx = np.linalg.svd(C, full_matrices=False)
    cands = [vt[-1]] + [v for v in vx if abs(v @ n0) < 0.9]
    return [_unit(v - (v @ n0) * n0) for v in cands]


def _algebraic_circle(X: np.ndarray, L: np.ndarray):
    """Centre and radius of the sphere (3-D ``X``) or circle (2-D) ``|x - c| = r + l``: the algebraic fit
    ``|x|² = 2 c.x + k`` to the nails, less their mean level; ``(None, None)`` when degenerate or of no positive
    radius."""
    A = np.column_stack([2 * X, np.ones(len(X))])
    if len(X) < A.shape[1] + 1 or np.linalg.matrix_rank(A, tol=1e-9) < A.shape[1]:
        return None, None
    sol, *_ = np.linalg.lstsq(A, np.sum(X**2, axis=1), rcond=None)
    c = sol[:-1]
    R2 = sol[-1] + c @ c
    r = np.sqrt(R2) - float(np.mean(L)) if R2 > 0 else -1.0
    if not np.isfinite(r) or r <= 0:
        return None, None
    return c, float(r)


def _geo_cov(r, scale: float, spec) -> tuple:
    """Covariance of the fit's parameter vector: ``(JᵀJ)⁻¹ σ²`` with ``σ²`` the residuals' variance (per degree
    of freedom; at least a tenth of ``scale``, squared)."""
    J = r.jac
    dof = max(len(r.fun) - J.shape[1], 1)
    s2 = max(float(np.sum(r.fun**2)) / dof, (0.1 * scale)**2)
    H = J.T @ J
    if not np.all(np.isfinite(H)) or np.linalg.cond(H) > 1e14:
        cov = np.full((J.shape[1], J.shape[1]), np.inf)  # a direction the neighbours do not fix
    else:
        cov = np.linalg.inv(H) * s2
    return (cov, r.x, spec)


def _nail_normal_covs(shape: str, geo, cov, J: np.ndarray, Hi: np.ndarray, X: np.ndarray, gi: np.ndarray,
                      fi: np.ndarray, idx: np.ndarray, nail_cov: np.ndarray,
                      leave_own: bool) -> tuple[dict, tuple | None]:
    """Per grasp ``g`` of the shape, its parameter covariance from the nails' own errors: ``H^-1 J^T Σ_r J H^-1``
    (``J`` the residuals' Jacobian in the parameters, ``H = J^T J``), each residual moving with its nail along the
    outward normal, ``Σ_r[i, j] = n_i^T Σ_ij n_j`` for nails of one grasp (their joint covariance) and 0 across
    grasps; with ``leave_own`` grasp ``g``'s own nails left out of ``Σ_r`` (their share, which the contacts'
    Jacobian carries). Same layout as the fit's own (``(C, q, spec)``); None for a grasp where a counted nail has
    no covariance. Returned with the covariance from every grasp's nails that has one (None where none has)."""
    _, q, spec = cov
    n = _normals(shape, geo, X[idx])
    part: dict[int, np.ndarray | None] = {}                  # grasp -> its share H^-1 J^T Σ_r,g J H^-1
    for g in np.unique(gi[idx]):
        rows = np.flatnonzero(gi[idx] == g)
        dofs = (3 * fi[idx[rows]][:, None] + np.arange(3)).ravel()
        blk = nail_cov[g][np.ix_(dofs, dofs)].reshape(rows.size, 3, rows.size, 3)
        Sg = np.einsum("ai,aibj,bj->ab", n[rows], blk, n[rows])
        A = Hi @ J[rows].T
        part[int(g)] = A @ Sg @ A.T if np.all(np.isfinite(Sg)) else None
    out = {}
    for g in part:
        counted = [v for h, v in part.items() if not (leave_own and h == g)]
        known = [v for v in counted if v is not None]
        out[g] = ((np.sum(known, axis=0) if known else np.zeros_like(Hi)), q, spec) if len(known) == len(counted) \
            else None
    every = [v for v in part.values() if v is not None]     # each share adds: the known ones are a lower bound
    return out, ((np.sum(every, axis=0), q, spec) if every else None)


def _normal_std(shape: str, geo, cov, x: np.ndarray) -> float:
    """Angular standard deviation [rad] of the fitted normal at ``x``: the parameters' covariance through a
    central-difference Jacobian of the normal (per tangent axis)."""
    C, q, (shape_, base) = cov
    h = 1e-6
    J = np.zeros((3, len(q)))
    for i in range(len(q)):
        a, b = q.copy(), q.copy()
        a[i] += h
        b[i] -= h
        J[:, i] = (_normal(shape, _unpack(shape_, a, base), x) - _normal(shape, _unpack(shape_, b, base), x)) / (2 * h)
    Cn = J @ C @ J.T
    v = float(np.trace(Cn)) / 2
    return float(np.sqrt(v)) if np.isfinite(v) and v >= 0 else np.inf


def surface_meshes(model, margin: float = 0.005, n: int = 24) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The model's fitted surface (``meta["contacts"]["shapes"]``) as triangle meshes over the part each shape
    was seen on: ``[(name, vertices [V, 3], faces [F, 3])]`` in the object frame (metres), for a figure or a
    scene. A ball over the cap its contacts span, ``margin`` beyond; a barrel over the length its contacts span along the axis, ``margin`` beyond each end;
    a plane over the convex hull of its contacts in the plane, ``margin`` wider. Empty when the model has no
    fitted surface (the paper's rule, or no shape held twice). ``name`` is ``surface_<k>_<kind>``."""
    meta = model.meta if isinstance(model.meta, dict) else dict(model.meta or {})
    shapes = (meta.get("contacts") or {}).get("shapes") or []
    grasps = {g.id: g for g in model.grasps}
    out = []
    for k, sh in enumerate(shapes):
        pts = []
        for gid, finger in sh.get("contacts", []):
            g = grasps.get(int(gid))
            if g is not None and finger in FINGER_NAMES:
                c = np.asarray(g.contacts, float)[FINGER_NAMES.index(finger)]
                if np.all(np.isfinite(c)):
                    pts.append(c)
        P = np.asarray(pts, float).reshape(-1, 3)
        kind = sh.get("kind")
        if kind == "sphere" and len(P):
            V, F = _sphere_mesh(np.asarray(sh["center"], float), float(sh["radius"]), P, margin, n)
        elif kind == "cylinder" and len(P):
            a, o = _unit(np.asarray(sh["axis"], float)), np.asarray(sh["point"], float)
            t = (P - o) @ a
            V, F = _cylinder_mesh(a, o, float(sh["radius"]), t.min() - margin, t.max() + margin, n)
        elif kind == "plane" and len(P) >= 3:
            mesh = _plane_mesh(_unit(np.asarray(sh["normal"], float)), float(sh["offset"]), P, margin)
            if mesh is None:
                continue
            V, F = mesh
        else:
            continue
        out.append((f"surface_{k}_{kind}", V, F))
    return out


def _sphere_mesh(c: np.ndarray, r: float, P: np.ndarray, margin: float, n: int):
    """The cap of the ball about its contacts' mean direction from the centre, out to the farthest contact and
    ``margin`` beyond (the whole ball where they surround it)."""
    w = P - c
    z = _unit(w.mean(axis=0)) if np.linalg.norm(w.mean(axis=0)) > 1e-9 else np.array([0.0, 0.0, 1.0])
    cos = np.clip((w / np.linalg.norm(w, axis=1, keepdims=True)) @ z, -1.0, 1.0)
    top = min(float(np.arccos(cos.min())) + margin / max(r, 1e-9), np.pi)
    e1, e2 = _basis(z)
    th, ph = np.linspace(0, top, n // 2 + 1), np.linspace(0, 2 * np.pi, n, endpoint=False)
    T, Ph = np.meshgrid(th, ph, indexing="ij")
    d = (np.sin(T)[..., None] * (np.cos(Ph)[..., None] * e1 + np.sin(Ph)[..., None] * e2)
         + np.cos(T)[..., None] * z)
    return c + r * d.reshape(-1, 3), _grid_faces(th.size, n)


def _cylinder_mesh(a: np.ndarray, o: np.ndarray, r: float, t0: float, t1: float, n: int):
    e1, e2 = _basis(a)
    ph = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = r * (np.outer(np.cos(ph), e1) + np.outer(np.sin(ph), e2))
    V = np.concatenate([o + t0 * a + ring, o + t1 * a + ring])
    return V, _grid_faces(2, n)


def _grid_faces(rows: int, n: int) -> np.ndarray:
    """Triangles of a ``rows x n`` grid closed around its second index."""
    F = []
    for i in range(rows - 1):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            F += [[a, b, b + n], [a, b + n, a + n]]
    return np.asarray(F, dtype=np.int64)


def _plane_mesh(nrm: np.ndarray, b: float, P: np.ndarray, margin: float):
    from scipy.spatial import ConvexHull, QhullError

    B = _basis(nrm)
    Q = (P - np.outer(P @ nrm - b, nrm)) @ B.T               # in the plane's own 2-D coordinates
    try:
        hull = Q[ConvexHull(Q).vertices]
    except (QhullError, ValueError):
        return None
    m = hull.mean(axis=0)
    d = hull - m
    hull = hull + margin * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    V = np.concatenate([m[None], hull]) @ B + b * nrm
    F = np.asarray([[0, 1 + i, 1 + (i + 1) % len(hull)] for i in range(len(hull))], dtype=np.int64)
    return V, F
