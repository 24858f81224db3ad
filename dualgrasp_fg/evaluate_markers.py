"""Real ground truth from markers fixed on the object: ``dualgrasp evaluate MODEL.json --truth-markers REC``.

A recording whose object carries rigid markers (``Recording.object_markers``, named by the layout's
``[object]`` section) holds its own reference of the object's motion. :func:`evaluate_against_markers` scores
a model whose solve did not use those markers against it, with the pose metrics of :func:`dualgrasp_fg.evaluate`
(CONTRACT keys; those that need the simulator's truth — contacts, timeline, calibration, bodies, NEES — are
``None``) and figures of the reference's own quality.

How the reference is made (:func:`marker_reference`)
----------------------------------------------------
1. **The constellation** — where the markers sit relative to each other, in a frame ``C`` of their own — is
   estimated from the markers alone by generalised Procrustes: every frame with at least :data:`MIN_MARKERS`
   markers seen is fitted (eq. 4, :func:`~dualgrasp_fg.geometry.rigid_fit_batch`) to the current
   constellation, and the constellation becomes the mean of the sightings mapped back into ``C``: the
   per-axis median in the first rounds (robust to a wrong start), then the mean of the sightings within
   ``gate`` metres of the fit (unbiased for zero-mean noise, and efficient). A sighting farther than ``gate``
   from the fitted constellation is an outlier: the worst one of a frame is dropped and the frame refitted
   while more than three remain; a frame that keeps an outlier has no reference.

   *Why not from the model's trajectory.* The markers' object-frame positions could be taken as the mean of
   ``inv(world_T_object_est(t)) @ m(t)`` over the model's frames. That is biased towards the model: with
   ``est(t) = true(t) E(t)`` it gives a reference ``true(t) Ē`` — the model's mean pose error is absorbed —
   so a model that is consistently off would score as right. From the markers alone the reference's error is
   the markers' noise only: zero mean and independent of the model.
2. **Per frame** ``B(t) = world_T_C(t)``: the fit of the constellation to the frame's inlier sightings; a model
   frame without a fit is bridged by geodesic interpolation between the nearest fitted frames when they lie
   at most ``max_bridge_s`` apart.
3. **In the model's convention** (the object frame is the world frame at the model's first held frame ``t0``):
   ``world_T_objframe_ref(t) = B(t) B(t0)^-1``, as :func:`~dualgrasp_fg.evaluate.truth_in_object_frame` does with
   the simulator's truth. The fit at ``t0`` carries its noise into every frame (one common pose error).

The errors are taken, as the CONTRACT says, at the object: at the centroid of the model's own contact points
(the true ones are unknown here; a point a few millimetres off changes the position error by the rotation
error times that distance), or at the markers' centroid for a model without contacts.

The reference's quality (keys ``truth_markers_*``): the fit residual RMS (3-D distance), the per-axis noise
``sigma`` it implies (``sum r^2 / sum (3 n - 6)``, ``n`` markers in a frame), and the reference's expected RMS
position error at the error point and rotation error, propagated from ``sigma`` through the fit: per fit,
rotation covariance ``sigma^2 (sum_j |s_j|^2 I - s_j s_j^T)^-1`` (``s_j`` the centred constellation),
translation ``sigma^2 / M``; twice that for the relative pose ``B(t) B(t0)^-1`` (two independent fits).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import numpy as np

from .errors import EvaluationError
from .evaluate import METRIC_KEYS, _apply, _num, _rms, checked_frames, model_seconds, rotation_angle_deg
from .geometry import FIT_OK, fit_residuals, hat, interp_poses, inverse_pose, rigid_fit_batch, transform_points
from .model import ObjectModel
from .recording import Recording

__all__ = ["MIN_MARKERS", "OUTLIER_GATE_M", "MAX_BRIDGE_S", "MARKER_KEYS", "MarkerReference", "marker_reference",
           "reference_noise", "reference_poses", "error_point", "evaluate_against_markers"]

#: markers a rigid fit needs
MIN_MARKERS = 3
#: m: a sighting farther than this from the fitted constellation is an outlier (default)
OUTLIER_GATE_M = 0.005
#: s: a model frame without a fit is bridged between fitted frames at most this far apart (default)
MAX_BRIDGE_S = 0.2
_ROBUST_ROUNDS, _MEAN_ROUNDS = 2, 3

#: the keys :func:`evaluate_against_markers` adds to the CONTRACT's, in the order tables print them
MARKER_KEYS: tuple[str, ...] = (
    "truth_markers", "truth_markers_fit_rms_m", "truth_markers_sigma_m", "truth_markers_reference_position_m",
    "truth_markers_reference_rotation_deg", "truth_markers_frames_fraction", "truth_markers_rejected",
    "truth_markers_final_t",
)


@dataclasses.dataclass(frozen=True)
class MarkerReference:
    """The object's motion from its markers (module docstring), over every frame of the recording.

    - ``world_T_marker`` ``[T, 4, 4]``: ``B(t) = world_T_C(t)``, NaN where ``ok`` is False.
    - ``ok`` ``[T]``: a fit of at least :data:`MIN_MARKERS` inlier sightings.
    - ``constellation`` ``[M, 3]``: the markers in ``C`` (centred; NaN for a marker never used).
    - ``inlier`` ``[T, M]``: the sightings the fits used; ``rejected``: seen sightings not used.
    - ``fit_rms_m``: RMS 3-D residual of the inliers; ``sigma_m``: the per-axis noise it implies.
    """

    world_T_marker: np.ndarray
    ok: np.ndarray
    constellation: np.ndarray
    inlier: np.ndarray
    rejected: int
    fit_rms_m: float
    sigma_m: float


def _fit_frames(shape: np.ndarray, obs: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(B [T, 4, 4], ok [T], inlier [T, M])``: each frame's fit of ``shape`` ``[M, 3]`` to ``obs`` ``[T, M, 3]``,
    dropping the worst sighting beyond ``gate`` and refitting while more than :data:`MIN_MARKERS` remain
    (``gate = inf``: no rejection)."""
    obs = np.array(obs, dtype=float, copy=True)
    B, status = rigid_fit_batch(shape, obs)
    for _ in range(max(0, obs.shape[1] - MIN_MARKERS)):
        r = np.where((status == FIT_OK)[:, None], fit_residuals(B, shape, obs), np.nan)
        worst_r = np.max(np.where(np.isfinite(r), r, -1.0), axis=1)
        n = np.sum(np.isfinite(r), axis=1)
        bad = np.flatnonzero((worst_r > gate) & (n > MIN_MARKERS))
        if bad.size == 0:
            break
        worst = np.argmax(np.where(np.isfinite(r[bad]), r[bad], -1.0), axis=1)
        obs[bad, worst] = np.nan
        B[bad], status[bad] = rigid_fit_batch(shape, obs[bad])
    r = np.where((status == FIT_OK)[:, None], fit_residuals(B, shape, obs), np.nan)
    ok = (status == FIT_OK) & ~np.any(r > gate, axis=1)
    inlier = np.isfinite(r) & ok[:, None]
    return B, ok, inlier


def _constellation(obs: np.ndarray, gate: float) -> np.ndarray:
    """``[M, 3]``: the markers' constellation by generalised Procrustes (module docstring), centred."""
    counts = np.isfinite(obs[..., 0]).sum(axis=1)
    shape = obs[int(np.argmax(counts))].copy()
    for k in range(_ROBUST_ROUNDS + _MEAN_ROUNDS):
        robust = k < _ROBUST_ROUNDS
        B, ok, inlier = _fit_frames(shape, obs, np.inf if robust else gate)
        use = inlier if not robust else (ok[:, None] & np.isfinite(obs[..., 0]))
        if not use.any():
            break
        q = np.where(use[..., None], transform_points(inverse_pose(B), obs), np.nan)
        n = use.sum(axis=0)
        with warnings.catch_warnings():  # a marker no frame uses: all-NaN column, kept as it was below
            warnings.simplefilter("ignore", RuntimeWarning)
            new = np.nanmedian(q, axis=0) if robust else np.nanmean(q, axis=0)
        shape = np.where((n > 0)[:, None], new, shape)
        shape = shape - np.nanmean(shape, axis=0)
    return shape


def marker_reference(rec: Recording, gate: float = OUTLIER_GATE_M) -> MarkerReference:
    """The object's motion from ``rec``'s object markers (module docstring); an :class:`EvaluationError` when
    the recording has none or never sees :data:`MIN_MARKERS` of them at once."""
    obs = _checked_markers(rec)
    shape = _constellation(obs, gate)
    B, ok, inlier = _fit_frames(shape, obs, gate)
    B = np.where(ok[:, None, None], B, np.nan)
    r = fit_residuals(B, shape, obs)[inlier]
    dof = np.sum(3 * inlier.sum(axis=1)[ok] - 6)
    sigma = float(np.sqrt(np.sum(r**2) / dof)) if dof > 0 else float("nan")
    seen = int(np.isfinite(obs[..., 0]).sum())
    return MarkerReference(world_T_marker=B, ok=ok, constellation=shape, inlier=inlier,
                           rejected=seen - int(inlier.sum()), fit_rms_m=_rms(r) if r.size else float("nan"),
                           sigma_m=sigma)


def _checked_markers(rec: Recording) -> np.ndarray:
    """``rec.object_markers`` ``[T, M, 3]``, or one :class:`EvaluationError` saying what is missing."""
    src = rec.meta.get("source", "") or "the recording"
    names = rec.layout.object_marker_names()
    if rec.object_markers is None or not names:
        raise EvaluationError(
            f"{src}: has no object markers (its layout {rec.layout.name!r} names none); name the markers fixed on "
            "the object in a LAYOUT.toml ([object] markers = [\"Obj1\", ...]) and pass it with --layout")
    obs = np.asarray(rec.object_markers, dtype=float)
    seen = np.isfinite(obs[..., 0])
    if len(names) < MIN_MARKERS or seen.sum(axis=1).max(initial=0) < MIN_MARKERS:
        per = ", ".join(f"{n} {100 * seen[:, j].mean():.0f} %" for j, n in enumerate(names))
        raise EvaluationError(
            f"{src}: the object markers are never seen {MIN_MARKERS} at a time (seen: {per}); a rigid fit needs at "
            f"least {MIN_MARKERS}: check the layout's [object] names against the file's marker labels")
    return obs


def reference_noise(constellation: np.ndarray, sigma: float, point: np.ndarray) -> tuple[float, float]:
    """``(position m, rotation deg)``: the expected RMS error of the reference's relative pose ``B(t) B(t0)^-1``
    at ``point`` (in ``C``), for per-axis marker noise ``sigma`` (module docstring)."""
    s = constellation[np.all(np.isfinite(constellation), axis=1)]
    c = s.mean(axis=0)
    s = s - c
    info = np.sum(np.einsum("mi,mi->m", s, s)) * np.eye(3) - s.T @ s
    cov_rot = sigma**2 * np.linalg.inv(info)
    d = hat(np.asarray(point, float) - c)
    var_pos = 3 * sigma**2 / len(s) + np.trace(d @ cov_rot @ d.T)
    return float(np.sqrt(2 * var_pos)), float(np.degrees(np.sqrt(2 * np.trace(cov_rot))))


def _bridged(ref: MarkerReference, frames: np.ndarray, t: np.ndarray, max_bridge_s: float):
    """``(B [K, 4, 4], ok [K])`` at the model's ``frames``: the fit, or the geodesic interpolation between the
    nearest fitted frames before and after when they lie at most ``max_bridge_s`` apart."""
    B = ref.world_T_marker[frames].copy()
    ok = ref.ok[frames].copy()
    fitted = np.flatnonzero(ref.ok)
    miss = np.flatnonzero(~ok)
    if miss.size and fitted.size:
        j = np.searchsorted(fitted, frames[miss])
        inner = (j > 0) & (j < fitted.size)
        a, b = fitted[np.clip(j - 1, 0, fitted.size - 1)], fitted[np.clip(j, 0, fitted.size - 1)]
        near = inner & (t[b] - t[a] <= max_bridge_s)
        if near.any():
            m, a, b = miss[near], a[near], b[near]
            alpha = (t[frames[m]] - t[a]) / (t[b] - t[a])
            B[m] = interp_poses(ref.world_T_marker[a], ref.world_T_marker[b], alpha)
            ok[m] = True
    return B, ok


def error_point(model: ObjectModel, ref: MarkerReference, B0: np.ndarray) -> np.ndarray:
    """Where the position errors are taken (object frame): the model's contacts' centroid, else the markers'."""
    pts = [g.contacts[np.all(np.isfinite(g.contacts), axis=1)] for g in model.grasps]
    pts = [p for p in pts if len(p)]
    if pts:
        return np.concatenate(pts).mean(axis=0)
    return _apply(B0, np.nanmean(ref.constellation, axis=0))


def reference_poses(model: ObjectModel, rec: Recording, *, gate: float = OUTLIER_GATE_M,
                    max_bridge_s: float = MAX_BRIDGE_S) -> tuple[np.ndarray, np.ndarray, MarkerReference, np.ndarray]:
    """``(world_T_objframe_ref [K, 4, 4], ok [K], reference, B(t0))`` at the model's ``K`` held frames: the
    markers' reference in the model's convention (NaN where ``ok`` is False), with the fits behind it and the
    anchor pose ``B(t0) = world_T_C`` at the model's first held frame (module docstring)."""
    src = rec.meta.get("source", "") or "the recording"
    frames = checked_frames(model, rec, src)
    ref = marker_reference(rec, gate)
    B, ok = _bridged(ref, frames, rec.t, max_bridge_s)
    if not ok[0]:
        f0 = int(frames[0])
        raise EvaluationError(
            f"{src}: at the model's first held frame {f0} (t={rec.t[f0]:.3f} s) fewer than {MIN_MARKERS} object "
            f"markers are seen and no fitted frames within {max_bridge_s:g} s bridge it; the reference frame cannot "
            "be fixed there")
    W = np.where(ok[:, None, None], B @ inverse_pose(B[0]), np.nan)
    return W, ok, ref, B[0]


def evaluate_against_markers(model: ObjectModel, rec: Recording, *, gate: float = OUTLIER_GATE_M,
                             max_bridge_s: float = MAX_BRIDGE_S, point: np.ndarray | None = None) -> dict[str, Any]:
    """The pose metrics of ``model`` against the object-marker reference of ``rec`` (module docstring).

    Parameters
    ----------
    model : ObjectModel
        An estimate whose ``frames`` index into ``rec`` (its own recording), made without the markers.
    rec : Recording
        With ``object_markers`` (at least :data:`MIN_MARKERS` seen at once, and at the model's first held frame
        or bridged there).
    gate : float
        Metres: the outlier gate of the fits.
    max_bridge_s : float
        Seconds: the longest span of frames without a fit that is bridged by interpolation.
    point : (3,) array, optional
        Where the position errors are taken, in the object frame (metres); default :func:`error_point`. (With
        a simulated recording, the true contacts' centroid gives the point ``evaluate`` uses.)

    Returns
    -------
    dict
        Every key of :data:`~dualgrasp_fg.evaluate.METRIC_KEYS` (the pose errors and ``seconds``; ``None`` for
        the others), ``method``, and :data:`MARKER_KEYS`. The "final" pose is the model's last held frame, or
        the last one with a reference (``truth_markers_final_t`` says which).
    """
    W_ref, ok, ref, B0 = reference_poses(model, rec, gate=gate, max_bridge_s=max_bridge_s)
    frames = np.asarray(model.frames, dtype=np.int64)
    W_ref = W_ref[ok]
    W_est = np.asarray(model.world_T_object, dtype=float)[ok]
    c = error_point(model, ref, B0) if point is None else np.asarray(point, dtype=float).reshape(3)
    pos = np.linalg.norm(_apply(W_est, c) - _apply(W_ref, c), axis=-1)
    rot = rotation_angle_deg(W_est[:, :3, :3], W_ref[:, :3, :3])
    ref_pos, ref_rot = reference_noise(ref.constellation, ref.sigma_m, _apply(inverse_pose(B0), c))
    out: dict[str, Any] = {k: None for k in METRIC_KEYS}
    out.update(
        final_position_error_m=float(pos[-1]), final_rotation_error_deg=float(rot[-1]),
        trajectory_rmse_position_m=_rms(pos), trajectory_rmse_rotation_deg=_rms(rot),
        seconds=model_seconds(model), method=model.method,
        truth_markers=len(rec.layout.object_markers), truth_markers_fit_rms_m=_num(ref.fit_rms_m),
        truth_markers_sigma_m=_num(ref.sigma_m), truth_markers_reference_position_m=_num(ref_pos),
        truth_markers_reference_rotation_deg=_num(ref_rot), truth_markers_frames_fraction=float(ok.mean()),
        truth_markers_rejected=ref.rejected, truth_markers_final_t=float(rec.t[frames[np.flatnonzero(ok)[-1]]]),
    )
    return out
