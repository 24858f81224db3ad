"""The graph estimator's results at the solution: pose and diode-set covariances, the grasps with their contact
points and covariances, the sightings' own noise scale, and the solver report's ``extra`` (:class:`GraphExtra`).

Pose covariances are 6x6 in GTSAM's tangent order (rotation, then translation), body frame; point covariances in
the object frame (m²).
"""

from __future__ import annotations

import dataclasses
from typing import TypedDict

import numpy as np

from ..contact_surface import PadDirections
from ..contact_surface import pad_directions as _pad_directions
from ..geometry import inverse_pose as pose_inv
from ..layout import WRIST
from ..model import GraspEstimate
from ..recording import Recording
from ..timeline import Timeline
from . import _graph_core as core
from ._common import contacts_with_covariance, grasp_estimate, offset_std, source_of, wrist_in_object
from ._graph_params import GraphParams
from ._graph_problem import held_diodes, split_pieces

__all__ = ["GraphExtra", "covariances", "marginal_groups", "separator_groups", "with_frame_separators",
           "frames_under_errors", "grasp_models", "sigma_hat", "noise_message", "report_extra", "SIGMA_WARN_RATIO"]

_CHI3_MEDIAN = 1.5381722  # median of a chi distribution with 3 degrees of freedom (sqrt of chi2(3)'s 2.36597)
#: warn when the sightings' robust scale at the solution exceeds GraphParams.noise.sigma by this factor
SIGMA_WARN_RATIO = 1.5


class GraphExtra(TypedDict):
    """``ObjectModel.solver.extra`` of the graph estimator (the keys MODEL.json carries under ``solver``)."""

    final_error_is: str
    n_frames: int
    n_sightings: int
    n_object_marker_sightings: int
    n_rejected: int
    n_downweighted: int
    n_shape_variables: int
    n_drift_knots: int
    n_separator_frames: int
    n_pieces: int
    iterations_before_gate: int
    iterations_after_gate: int
    cost_terms: dict
    sigma_hat_m: float
    rms_residual_m: float
    drift_angle_at_end_rad: list[float]
    log: list[dict]
    timings: dict[str, float]
    warnings: list[str]
    notes: list[str]
    timeline_grasps: list[int]


def marginal_groups(prob, fact, n_grasps: int) -> list[np.ndarray]:
    """The reduced dofs whose joint covariances the report gives: the final pose's six, then each grasp's diode
    variables (``3 n``, in diode order)."""
    nS = 6 * int(prob.sep.sum())
    groups = [fact.red_index[prob.N - 1] + np.arange(6)]
    for gi in range(n_grasps):
        vars_g = prob.shape_index[gi]
        groups.append(nS + (3 * vars_g[vars_g >= 0][:, None] + np.arange(3)[None, :]).ravel())
    return groups


#: Seconds: the longest interval between two frames whose covariance under the correlated errors is the
#: sandwich's own (:func:`with_frame_separators`), about half the shortest time constants of the errors it
#: models (real motion capture's slow diode error: 0.3-0.5 s; the hands' wobble: about 0.5 s). The sandwich's cost
#: grows about as the inverse square of it (the band in time order is as wide as a grasp's separators).
FRAME_SEPARATION_S = 0.25


def with_frame_separators(prob, lin, fact=None, seconds: float | None = None):
    """``(problem, factorisation)`` at the solution with a separator pair at least every ``seconds`` (``None``:
    :data:`FRAME_SEPARATION_S`; at least every four frames), for every frame's covariance under the correlated
    errors (:func:`frames_under_errors`): the same problem and the same normal equations, eliminated with more
    separators, so that the sandwich is exact at more frames. The problem and ``fact`` (its factorisation, where
    given) as they are where its separators are that close already."""
    seconds = FRAME_SEPARATION_S if seconds is None else float(seconds)
    dt = float(np.median(np.diff(prob.t))) if prob.N > 1 else 1.0
    every = max(4, int(np.floor(seconds / max(dt, 1e-12))) - 2)
    sep, pieces = split_pieces(prob.sep, every)
    if not np.any(sep != prob.sep):
        if fact is not None:
            return prob, fact
        fine = prob
    else:
        fine = dataclasses.replace(prob, sep=sep, pieces=pieces)
    return fine, core.solve_step(fine, lin, keep=True)[2]


def separator_groups(fact) -> list[np.ndarray]:
    """The six reduced dofs of every separator frame (``fact.plan.sep_frames``, in time order): the frames whose
    covariance the reduced system gives directly, under any error model."""
    six = np.arange(6)
    return [fact.red_index[f] + six for f in fact.plan.sep_frames]


def frames_under_errors(white: np.ndarray, sep_frames: np.ndarray, sep_cov: list, t: np.ndarray) -> np.ndarray:
    """Every frame's covariance ``[N, 6, 6]`` under the correlated errors, from the inverse information ``white``
    of every frame and the sandwich ``sep_cov`` at the separator frames ``sep_frames`` (both under the same
    weights).

    At a separator the sandwich itself. Between two separators the frame's own inverse information plus what the
    errors' correlations add to it at the two separators (the positive semi-definite part of ``sep_cov - white``),
    interpolated linearly in time. What the correlations add comes from errors that vary slowly (each diode's slow
    part, the hands' wobble: time constants of tenths of a second and more), and the separators sit at every
    change of the holding hands and at most :data:`FRAME_SEPARATION_S` apart (:func:`with_frame_separators`); what
    varies from frame to frame (the white part's share, a frame with fewer sightings) is each frame's own inverse
    information. A separator whose own frame is poorly seen can show the sandwich below its inverse information in
    a direction (its own geometry under the series weights, not the slow errors); carried to better seen
    neighbours that part would take more than they hold, so it is left out, and every frame's covariance is at
    least its inverse information. It is an approximation between separators: against
    separators 0.05 s apart, on the simulator's default profile at 120 Hz, within 0.64-1.43 of the variance in
    every direction on 98 % of the frames, 0.35-2.45 at the extremes (docs/results.md, *Every frame's
    covariance*)."""
    sep_frames = np.asarray(sep_frames, dtype=np.int64)
    if sep_frames.size == 0:
        return white.copy()
    C = np.asarray(sep_cov, dtype=np.float64).reshape(-1, 6, 6)
    C = 0.5 * (C + np.swapaxes(C, 1, 2))
    lam, V = np.linalg.eigh(0.5 * (C - white[sep_frames] + np.swapaxes(C - white[sep_frames], 1, 2)))
    add = (V * np.maximum(lam, 0.0)[:, None, :]) @ np.swapaxes(V, 1, 2)
    k = np.arange(white.shape[0])
    hi = np.clip(np.searchsorted(sep_frames, k), 0, sep_frames.size - 1)       # the first separator at or after k
    lo = np.clip(hi - (sep_frames[hi] > k), 0, sep_frames.size - 1)           # the last at or before k
    ta, tb = t[sep_frames[lo]], t[sep_frames[hi]]
    a = np.where(tb > ta, (t - ta) / np.where(tb > ta, tb - ta, 1.0), 0.0)
    a = np.clip(a, 0.0, 1.0)[:, None, None]
    out = white + (1.0 - a) * add[lo] + a * add[hi]
    out[sep_frames] = C
    out = 0.5 * (out + np.swapaxes(out, 1, 2))
    out[0] = 0.0
    return out


def covariances(prob, res, n_grasps: int, frame_covariances: bool):
    """``(pose covariances [N, 6, 6], marginals, factorisation)`` from the information at the solution: the final
    pose's (every frame's with ``frame_covariances``, the gauge frame 0), ``marginals[1 + g]`` the joint covariance
    of grasp ``g``'s diode variables (``3 n x 3 n``, in diode order; :func:`marginal_groups`), and the factorisation
    they came from (for the correlated covariances, which need it again)."""
    fact = res.fact
    if fact is None:  # the last accepted step was not followed by a factorisation at the new state
        _, _, fact = core.solve_step(prob, res.lin, keep=frame_covariances)
    N = prob.N
    nS = 6 * int(prob.sep.sum())
    cov = np.full((N, 6, 6), np.nan)
    cov[0] = 0.0
    sigs = core.reduced_marginals(fact, marginal_groups(prob, fact, n_grasps))
    if frame_covariances:
        cov = core.interior_frame_covariances(prob, fact, nS, res.lin)
    else:
        cov[N - 1] = sigs[0]
    return cov, sigs, fact


def grasp_models(rec: Recording, timeline: Timeline, prob, st, sigs, offsets, params: GraphParams,
                  filled) -> tuple[list[GraspEstimate], dict]:
    """Each grasp's diode set with covariances, its wrist mean and its contact points with covariances; and what
    the model records of the contacts' pad directions (:meth:`~dualgrasp_fg.contact_surface.PadDirections.summary`
    with the direction rule, for ``meta["contacts"]``)."""
    off_std = offset_std(offsets, params.contacts.offset_std)
    Zall = held_diodes(rec, filled)
    sets = []
    for gi, g in enumerate(timeline.grasps):
        vars_g = prob.shape_index[gi]
        ok = vars_g >= 0
        Sig = sigs[1 + gi]
        diodes = np.full((9, 3), np.nan)
        dcov = np.full((9, 3, 3), np.nan)
        diodes[:8][ok] = st.P[vars_g[ok]]
        for j, d in enumerate(np.flatnonzero(ok)):
            dcov[d] = Sig[3 * j:3 * j + 3, 3 * j:3 * j + 3]
        fr = np.arange(g.start, g.end)
        wv = Zall[fr, g.hand, WRIST]
        sel = np.isfinite(wv[:, 0])
        if sel.any():
            diodes[WRIST] = wrist_in_object(pose_inv(st.T[fr[sel] - prob.f0]), wv[sel])
        sets.append((diodes, dcov, ok))
    # each grasp's nails' joint covariance: their rows of the grasp's marginal (over its variables, in diode
    # order), in thumb..little x y z slots (NaN where a nail has no variable) for the surface fit
    nail_cov = np.full((len(sets), 15, 15), np.nan)
    nail_dofs = []
    for gi, (_, _, ok) in enumerate(sets):
        pos = np.cumsum(ok) - 1
        have = np.flatnonzero(ok[:5])
        src = (3 * pos[have][:, None] + np.arange(3)).ravel()
        dst = (3 * have[:, None] + np.arange(3)).ravel()
        nail_cov[gi][np.ix_(dst, dst)] = sigs[1 + gi][np.ix_(src, src)]
        nail_dofs.append(dst)
    pd = pad_directions(timeline, [s[0] for s in sets], offsets, params.contacts, nail_cov)
    dirs, dstd, moms = list(pd.directions), list(pd.direction_std), list(pd.moments)
    grads = list(pd.gradients) or [None] * len(dirs)
    out = []
    for gi, g in enumerate(timeline.grasps):
        diodes, dcov, ok = sets[gi]
        contacts, ccov = contacts_with_covariance(
            diodes[:5], g.finger_mask, offsets[g.hand], nail_cov[gi][np.ix_(nail_dofs[gi], nail_dofs[gi])], ok[:5],
            offset_std_hand=off_std[g.hand], direction_std=dstd[gi], directions=dirs[gi], direction_moment=moms[gi],
            direction_gradient=grads[gi])
        out.append(grasp_estimate(rec, gi, g, diodes, offsets[g.hand], contacts=contacts, diodes_cov=dcov,
                                  contact_cov=ccov))
    return out, {"direction": params.contacts.direction, **pd.summary()}


def pad_directions(timeline: Timeline, diode_sets, offsets, contacts, nail_cov=None) -> PadDirections:
    """Every grasp's pad directions with their error model (:class:`~dualgrasp_fg.contact_surface.PadDirections`:
    per grasp the directions ``[5, 3]``, None for the paper's rule; their angular uncertainty [rad]; the
    direction error's second moments ``[5, 3, 3]`` where they replace it), as ``ContactUncertainty`` says
    (:func:`dualgrasp_fg.contact_surface.pad_directions`; ``nail_cov`` ``[G, 15, 15]``, the nails' covariances,
    for the fitted normals' uncertainty)."""
    G = len(timeline.grasps)
    nails = (np.stack([np.asarray(d)[:5] for d in diode_sets]) if G else np.zeros((0, 5, 3)))
    fingers = (np.stack([g.finger_mask for g in timeline.grasps]) if G else np.zeros((0, 5), bool))
    offs = (np.stack([np.asarray(offsets)[g.hand] for g in timeline.grasps]) if G else np.zeros((0, 5)))
    return _pad_directions(nails, fingers, offs, contacts.direction, contacts.direction_std, contacts.rule_error,
                           nail_cov=nail_cov)


def sigma_hat(prob, e: np.ndarray, rejected) -> float:
    """The sightings' own scale [m]: the median 3-D distance of the kept sightings over that of a chi with 3 dof,
    corrected for the diode sets fitted to them (residuals shrink by ``sqrt(1 - unknowns / residuals)``). The
    poses are not counted: at high rates the motion prior takes most of their freedom (with free poses, at low
    rates and many diodes per frame, the estimate is then somewhat low)."""
    kept = e if rejected is None else e[~rejected]
    n_res, n_unk = 3 * kept.shape[0], 3 * prob.n_shape
    if n_res <= n_unk:
        return float("nan")
    return float(np.median(np.linalg.norm(kept, axis=1)) / _CHI3_MEDIAN / np.sqrt(1.0 - n_unk / n_res))


def noise_message(rec: Recording, prob, e: np.ndarray, sigma_hat: float, params: GraphParams, n_rej: int) -> str:
    u = np.linalg.norm(e, axis=1) / prob.sighting_sigma()
    sigma = params.noise.sigma
    return (f"{source_of(rec)}: the sightings scatter about the solution like a per-axis sigma of "
            f"{1e3 * sigma_hat:.2f} mm, {sigma_hat / sigma:.1f} times GraphParams.noise.sigma={1e3 * sigma:.2f} mm: "
            f"the Huber loss down-weights {np.mean(u > (params.noise.robust_k or np.inf)):.0%} of them, the gate "
            f"rejected {n_rej}, and the covariances assume the smaller noise (too small by about that factor in "
            f"standard deviation). Give the mocap's noise: GraphParams(noise=NoiseParams(sigma={sigma_hat:.2g}))")


def report_extra(prob, res, solve, e: np.ndarray, sigma_hat: float, log: list, timings: dict,
           warn_list: list[str], notes: list[str], timeline_grasps: list[int]) -> GraphExtra:
    """The solver report's ``extra`` (:class:`GraphExtra`)."""
    rejected = solve.rejected
    u = np.linalg.norm(e, axis=1) / prob.sighting_sigma()
    kept = e if rejected is None else e[~rejected]
    rms = (float(np.sqrt(np.mean(np.sum(kept ** 2, axis=1)) / 3))
           if e.size and (rejected is None or not rejected.all()) else float("nan"))
    return GraphExtra(
        final_error_is="0.5 * sum of whitened squared residuals (Huber loss for sightings), as gtsam's graph.error",
        n_frames=int(prob.N),
        n_sightings=int(prob.s_fg.size),
        n_object_marker_sightings=int(prob.is_marker().sum()),
        n_rejected=solve.n_rejected,
        n_downweighted=int(np.sum(u > (prob.robust_k or np.inf))),
        n_shape_variables=int(prob.n_shape),
        n_drift_knots=int(prob.n_knot),
        n_separator_frames=int(prob.sep.sum()),
        n_pieces=len(prob.pieces),
        iterations_before_gate=solve.iterations_before_gate,
        iterations_after_gate=solve.iterations_after_gate,
        cost_terms=core.total_cost(prob, res.state, rejected)[1],
        sigma_hat_m=sigma_hat,
        rms_residual_m=rms,
        drift_angle_at_end_rad=[float(res.state.K[kv[-1]]) if kv[-1] >= 0 else 0.0
                                for kv in prob.knot_var[:prob.n_hand_grasps]],
        log=log,
        timings=timings,
        warnings=warn_list,
        notes=notes,
        # the timeline's grasp index of each model grasp (they differ when on_weak_handover='longest' cut it)
        timeline_grasps=timeline_grasps,
    )
