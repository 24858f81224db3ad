"""Rigid marker sets: the reference shape, the per-frame fits, their residuals and projections, one set's
figures, outliers, gaps and rigidity verdict (:func:`measure_set`). See the package docstring."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from .._arrays import runs
from ..errors import RecordingError
from ..geometry import FIT_OK, inverse_pose, rigid_fit_batch, transform_points
from .model import ErrorFigures, LagSums, NoiseParams, figures, json_floats, json_number, lag_sums

__all__ = ["GapStats", "MarkerNoise", "SetNoise", "SetResiduals", "fit_set", "gap_stats", "measure_set",
           "set_lag_sums", "per_marker", "fit_segments", "standardised", "outlier_mask", "frame_interval", "AXES"]

AXES = ("x", "y", "z")
_MAD = 1.4826  # MAD -> standard deviation of a Gaussian


@dataclasses.dataclass(frozen=True)
class GapStats:
    """The runs of frames in which a marker is not seen, between its first and last sighting.

    Attributes
    ----------
    count : int
    median_s, longest_s : float
        Seconds (frames times the median frame interval); 0 without gaps.
    seen_fraction : float
        Fraction of all frames in which the marker is seen.
    """

    count: int
    median_s: float
    longest_s: float
    seen_fraction: float

    def to_dict(self) -> dict[str, Any]:
        return json_floats(dataclasses.asdict(self))


@dataclasses.dataclass(frozen=True)
class MarkerNoise:
    """One marker of a set.

    Attributes
    ----------
    name : str
    axes : tuple of 3 ErrorFigures
        Per world axis x, y, z.
    pooled : ErrorFigures
        The three axes together (an isotropic error's figures).
    outlier_rate : float
        Fraction of the marker's fitted samples that are outliers.
    gaps : GapStats
    """

    name: str
    axes: tuple[ErrorFigures, ...]
    pooled: ErrorFigures
    outlier_rate: float
    gaps: GapStats

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "pooled": self.pooled.to_dict(),
                "axes": {a: f.to_dict() for a, f in zip(AXES, self.axes)},
                "outlier_rate": json_number(self.outlier_rate), "gaps": self.gaps.to_dict()}


@dataclasses.dataclass(frozen=True)
class SetNoise:
    """One rigid marker set (or one hand's still diodes in a calibration session).

    Attributes
    ----------
    name : str
    kind : {"glove", "cluster", "still"}
    markers : tuple of MarkerNoise
    figures : ErrorFigures or None
        The set's pooled figures (every marker and axis); None when the set could not be measured.
    frames_used : int
        Frames fitted (or still frames used).
    residual_dof : int
        Residual degrees of freedom of a frame with every marker seen (``3k - 6``; ``3k - 3k/n`` still).
    outlier_rate : float
    rigid : bool or None
        The verdict; None when not measured or for still frames (no shape was fitted).
    reason : str
        Why the verdict (or why the set was not measured), with the figures it rests on.
    shape : (k, 3) ndarray or None
        Metres, the reference shape in its own frame (centroid at the origin).
    speed_correlation : float
        Correlation between a frame's residual size and the set's speed (NaN where not measured): near 0
        for a tracker's steady error, clearly positive where the error grows with motion (motion blur,
        camera timing) or the set flexes as it is moved.
    """

    name: str
    kind: str
    markers: tuple[MarkerNoise, ...]
    figures: ErrorFigures | None
    frames_used: int
    residual_dof: int
    outlier_rate: float
    rigid: bool | None
    reason: str
    shape: np.ndarray | None = None
    speed_correlation: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "frames_used": self.frames_used,
                "residual_dof": self.residual_dof, "outlier_rate": json_number(self.outlier_rate),
                "figures": None if self.figures is None else self.figures.to_dict(),
                "rigid": self.rigid, "reason": self.reason, "speed_correlation": json_number(self.speed_correlation),
                "shape_m": None if self.shape is None else np.round(self.shape, 7).tolist(),
                "markers": [m.to_dict() for m in self.markers]}


@dataclasses.dataclass(frozen=True)
class SetResiduals:
    """The residuals of a rigid set about its per-frame fit.

    Attributes
    ----------
    shape : (k, 3) ndarray
        Metres, the reference shape (centroid at the origin).
    world_T_set : (T, 4, 4) ndarray
        The per-frame fits (identity where a frame was not fitted).
    residuals : (T, k, 3) ndarray
        Metres, ``x - world_T_set · shape``; NaN where unseen, an outlier, or the frame not fitted.
    kept : (T, k, 3) ndarray
        ``1 - H_jj``: the fraction of a coordinate's error variance left in its residual; NaN as above.
    proj : (T, 3k, 3k) ndarray
        ``P = I - H``: the residual of frame ``t`` is ``P(t) e(t)`` to first order, coordinates in marker-major
        order (``3 i + axis``); zero rows and columns for coordinates not in the fit.
    used : (T,) bool
        Frames fitted.
    outlier : (T, k) bool
        Samples called outliers (of the first fit, with every seen marker).
    raw, raw_kept : (T, k, 3) ndarray
        The same as ``residuals`` and ``kept`` for the first fit, which keeps every seen marker (outliers
        too): what a shape that changes looks like, for the rigidity test.
    """

    shape: np.ndarray
    world_T_set: np.ndarray
    residuals: np.ndarray
    kept: np.ndarray
    proj: np.ndarray
    used: np.ndarray
    outlier: np.ndarray
    raw: np.ndarray
    raw_kept: np.ndarray

    def frame_rms(self) -> np.ndarray:
        """Metres ``[T]``: each frame's residual size, the RMS of the first fit's residual coordinates (NaN where
        the frame was not fitted). A rigid set's is a steady band; a deforming set's follows what is done to it."""
        flat = self.raw.reshape(len(self.raw), -1)
        v = np.isfinite(flat)
        size = np.sqrt(np.where(v, flat, 0.0) ** 2 @ np.ones(flat.shape[1]) / np.maximum(v.sum(axis=1), 1))
        return np.where(v.any(axis=1), size, np.nan)


# -- the rigid fit and its residuals ----------------------------------------------------------------------
def _reference_shape(points: np.ndarray, full: np.ndarray, iterations: int = 5) -> np.ndarray:
    """A robust shape ``[k, 3]`` from the frames with every marker seen: repeatedly fit the shape to those
    frames, bring them into the shape's frame and take the per-coordinate median (robust to outliers). The shape's
    frame is its principal axes at the start."""
    idx = np.flatnonzero(full)
    if idx.size > 2000:
        idx = idx[np.linspace(0, idx.size - 1, 2000).astype(int)]
    frames = points[idx]
    d = np.linalg.norm(frames[:, :, None] - frames[:, None, :], axis=-1).reshape(len(idx), -1)
    start = int(np.argmin(np.abs(d - np.median(d, axis=0)).sum(axis=1)))
    shape = frames[start] - frames[start].mean(axis=0)
    # in its own principal axes (a rotation, det +1): the per-coordinate median below is then taken along axes of
    # the set, not of the capture system, and a rotated world gives the same shape and residuals
    _, axes = np.linalg.eigh(shape.T @ shape)
    axes[:, 2] *= np.sign(np.linalg.det(axes))
    shape = shape @ axes
    for _ in range(iterations):
        T, ok = rigid_fit_batch(shape, frames, fast=True)
        local = transform_points(inverse_pose(T[ok == FIT_OK]), frames[ok == FIT_OK])
        shape = np.median(local, axis=0)
        shape = shape - shape.mean(axis=0)
    return shape


def _projection(q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The residual projection ``P = I - H`` ``[T, 3k, 3k]`` of the linearised rigid fit at the fitted
    positions ``q`` ``[T, k, 3]``, with the markers of weight ``w > 0`` ``[T, k]`` in the fit (zero rows and
    columns for the others), and its diagonal ``1 - H_jj`` as ``[T, k, 3]`` (NaN for the others).

    ``J_i = [-[c_i]_x, I]`` (rotation columns first, GTSAM's order) with ``c_i`` the positions about their
    centroid; ``H = J (J^T J)^+ J^T`` projects onto the fit's six rigid motions, so ``trace P = 3k - 6``."""
    T, k, _ = q.shape
    c = q - q.mean(axis=1, keepdims=True)
    J = np.zeros((T, k, 3, 6))
    J[..., 0, 1], J[..., 0, 2] = c[..., 2], -c[..., 1]  # -[c]_x, rotation columns first (GTSAM order)
    J[..., 1, 0], J[..., 1, 2] = -c[..., 2], c[..., 0]
    J[..., 2, 0], J[..., 2, 1] = c[..., 1], -c[..., 0]
    J[..., 3:] = np.eye(3)
    J = J * (w > 0)[..., None, None]
    Jf = J.reshape(T, 3 * k, 6)
    N = np.linalg.pinv(np.einsum("tji,tjl->til", Jf, Jf), hermitian=True)
    inside = np.repeat(w > 0, 3, axis=1).astype(np.float64)  # [T, 3k]
    # J N J^T as two products (a three-operand einsum loops over every index at once: several times slower)
    P = (np.eye(3 * k) - (Jf @ N) @ np.swapaxes(Jf, 1, 2)) * inside[:, :, None] * inside[:, None, :]
    diag = np.diagonal(P, axis1=1, axis2=2).reshape(T, k, 3)
    return P, np.where((w > 0)[..., None], diag, np.nan)


def standardised(r: np.ndarray, kept: np.ndarray, floor: float = 0.05) -> np.ndarray:
    """``r / sqrt(kept)``: residual coordinates in units of the marker's error, whatever the set's orientation
    (a triad's residual along a world axis shrinks to nothing as that axis turns normal to its plane). NaN where
    less than ``floor`` of the error is left in the residual (nothing to judge it by)."""
    with np.errstate(all="ignore"):
        return np.where(kept > floor, r / np.sqrt(np.where(kept > floor, kept, 1.0)), np.nan)


def outlier_mask(z: np.ndarray, n_mads: float) -> np.ndarray:
    """``[T, k]`` bool: a coordinate of ``z`` ``[T, k, 3]`` (:func:`standardised` residuals) beyond ``n_mads``
    robust sigmas (1.4826 MAD) from its marker-axis median."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a marker axis never judged: all NaN
        med = np.nanmedian(z, axis=0)
        sig = _MAD * np.nanmedian(np.abs(z - med), axis=0)
        far = np.abs(z - med) > n_mads * np.where(sig > 0, sig, np.inf)
    return np.any(far, axis=-1)


def fit_set(points: np.ndarray, params: NoiseParams | None = None) -> SetResiduals:
    """Fit a rigid set's reference shape to every frame and return the residuals (package docstring).

    Parameters
    ----------
    points : (T, k, 3) array
        Metres, the set's markers, NaN where unseen; ``k >= 3``.
    params : NoiseParams, optional

    Returns
    -------
    SetResiduals

    Raises
    ------
    RecordingError
        Fewer than 3 markers, or fewer than ``min_frames`` frames with every marker seen.
    """
    p = params or NoiseParams()
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 3 or x.shape[1] < 3 or x.shape[2] != 3:
        raise RecordingError(f"a rigid set is [T, k >= 3, 3] marker positions, got {list(x.shape)}")
    seen = np.all(np.isfinite(x), axis=-1)
    full = seen.all(axis=1)
    if full.sum() < p.min_frames:
        raise RecordingError(f"only {int(full.sum())} frames see all {x.shape[1]} markers (at least "
                             f"{p.min_frames} are needed for the reference shape)")
    shape = _reference_shape(x, full)
    w = seen.astype(np.float64)
    T, status = rigid_fit_batch(shape, x, w, fast=True)
    q = transform_points(T, shape)
    proj, raw_kept = _projection(q, w * (status == FIT_OK)[:, None])
    raw = np.where(np.isfinite(raw_kept), x - q, np.nan)
    out = outlier_mask(standardised(raw, raw_kept), p.outlier_mads) & np.isfinite(raw_kept[..., 0])
    w = np.where(out, 0.0, w)
    # the second fit without the outliers: each frame's fit is its own, so only the frames that lost a marker
    # change (the same numbers as refitting every frame)
    rows = np.flatnonzero(out.any(axis=1))
    T, status, q, kept = T.copy(), status.copy(), q.copy(), raw_kept.copy()
    if rows.size:
        T[rows], status[rows] = rigid_fit_batch(shape, x[rows], w[rows], fast=True)
        q[rows] = transform_points(T[rows], shape)
    used = status == FIT_OK
    if rows.size:
        proj[rows], kept[rows] = _projection(q[rows], w[rows] * used[rows, None])
    r = np.where(np.isfinite(kept), x - q, np.nan)
    return SetResiduals(shape=shape, world_T_set=T, residuals=r, kept=kept, proj=proj, used=used, outlier=out,
                        raw=raw, raw_kept=raw_kept)


def fit_segments(points: np.ndarray, segments: Sequence[tuple[int, int]], params: NoiseParams | None = None
                 ) -> tuple[SetResiduals, list[tuple[int, int]]]:
    """:func:`fit_set` on each half-open frame range of ``segments`` separately (a shape of its own each: a
    hand's diodes in each grasp), assembled into full-length arrays (frames outside: not used).

    Returns
    -------
    residuals : SetResiduals
        ``shape`` is the first fitted segment's.
    fitted : list of (start, end)
        The segments fitted (a segment with fewer than ``min_frames`` full frames is skipped).

    Raises
    ------
    RecordingError
        No segment could be fitted.
    """
    x = np.asarray(points, dtype=np.float64)
    T, k = x.shape[:2]
    nan3 = np.full((T, k, 3), np.nan)
    parts: dict[str, np.ndarray] = {"world_T_set": np.broadcast_to(np.eye(4), (T, 4, 4)).copy(),
                                    "residuals": nan3.copy(), "kept": nan3.copy(), "raw": nan3.copy(),
                                    "raw_kept": nan3.copy(), "proj": np.zeros((T, 3 * k, 3 * k)),
                                    "used": np.zeros(T, bool), "outlier": np.zeros((T, k), bool)}
    shape, fitted = None, []
    for a, b in segments:
        try:
            res = fit_set(x[a:b], params)
        except RecordingError:
            continue
        for key, arr in parts.items():
            arr[a:b] = getattr(res, key)
        shape = res.shape if shape is None else shape
        fitted.append((a, b))
    if shape is None:
        raise RecordingError(f"none of the {len(segments)} segments has {(params or NoiseParams()).min_frames} "
                             f"frames that see all {k} markers")
    return SetResiduals(shape=shape, **parts), fitted


# -- gaps, rigidity, a whole set --------------------------------------------------------------------------
def gap_stats(seen: np.ndarray, dt: float) -> GapStats:
    """The gaps of one marker (``seen`` ``[T]`` bool) between its first and last sighting (:class:`GapStats`)."""
    seen = np.asarray(seen, bool)
    if not seen.any():
        return GapStats(0, 0.0, 0.0, 0.0)
    first, last = np.flatnonzero(seen)[[0, -1]]
    s, e = runs(~seen[first: last + 1])
    n = e - s
    if n.size == 0:
        return GapStats(0, 0.0, 0.0, float(seen.mean()))
    return GapStats(int(n.size), float(np.median(n) * dt), float(n.max() * dt), float(seen.mean()))


def _spread_ratio(r: np.ndarray, kept: np.ndarray, dt: float, params: NoiseParams) -> float:
    """Worst over median of the windows' robust spread (1.4826 median ``|z|`` of the :func:`standardised`
    residuals; robust to a few outliers, not to a shape that changes for a while). Windows at least a quarter
    filled count; NaN with fewer than two."""
    z = standardised(r, kept)
    T = r.shape[0]
    n_win = max(4, int(T * dt / params.window_s))
    edges = np.linspace(0, T, n_win + 1).astype(int)
    spread = []
    for a, b in zip(edges[:-1], edges[1:]):
        zz = z[a:b]
        v = np.isfinite(zz)
        if v.sum() >= 0.25 * v.size and v.any():
            spread.append(_MAD * float(np.median(np.abs(zz[v]))))
    if len(spread) < 2 or np.median(spread) <= 0:
        return math.nan
    return float(max(spread) / np.median(spread))


def _verdict(fig: ErrorFigures, ratio: float, outlier_rate: float, speed_corr: float,
             params: NoiseParams) -> tuple[bool, str]:
    """``rigid`` and its reason: the error level, the steadiness of the spread, the outlier rate (and, when
    the residuals grow with the set's speed, that too: the shape changes or the error grows with motion)."""
    sig = fig.sigma_m
    why = []
    if not sig <= params.max_sigma_m:
        why.append(f"error {1e3 * sig:.2f} mm per axis exceeds {1e3 * params.max_sigma_m:.2f} mm")
    if np.isfinite(ratio) and ratio > params.max_spread_ratio:
        why.append(f"residual spread changes {ratio:.1f}x between {params.window_s:g} s windows "
                   f"(more than {params.max_spread_ratio:g}x)")
    if outlier_rate > params.max_outlier_rate:
        moving = (f", or the error grows with motion (residual size vs speed r = {speed_corr:+.2f})"
                  if speed_corr > 0.3 else "")
        why.append(f"{100 * outlier_rate:.1f}% of the samples lie beyond {params.outlier_mads:g} robust sigmas "
                   f"(more than {100 * params.max_outlier_rate:g}%): the shape changes{moving}")
    if why:
        return False, "; ".join(why)
    steady = f"{ratio:.1f}x" if np.isfinite(ratio) else "? (too few filled windows)"
    return True, (f"error {1e3 * sig:.2f} mm per axis, spread steady within {steady} between "
                  f"{params.window_s:g} s windows, {100 * outlier_rate:.1f}% outliers")


def set_lag_sums(residuals: np.ndarray, proj: np.ndarray, dt: float, params: NoiseParams | None = None,
                 segments: Sequence[tuple[int, int]] | None = None) -> LagSums:
    """:func:`~dualgrasp_fg.noise.model.lag_sums` of a set's residuals ``[T, k, 3]`` and projections
    ``[T, 3k, 3k]``, up to ``max_lag_s``."""
    p = params or NoiseParams()
    r = np.asarray(residuals, float)
    max_lag = int(min(r.shape[0] - 1, max(2, round(p.max_lag_s / dt))))
    return lag_sums(r.reshape(r.shape[0], -1), proj, max_lag, segments)


def per_marker(names: Sequence[str], seen: np.ndarray, r: np.ndarray, kept: np.ndarray, sums: LagSums,
               outlier: np.ndarray, fitted: np.ndarray, dt: float, p: NoiseParams,
               segment_lengths: Sequence[int] | None = None) -> tuple[MarkerNoise, ...]:
    """Per-marker records: ``seen``, ``outlier``, ``fitted`` ``[T, k]`` bool; ``r``, ``kept`` ``[T, k, 3]``;
    ``sums`` of the ``3k`` coordinate series (marker-major); ``segment_lengths`` for still stretches."""
    T = r.shape[0]
    rf, kf = r.reshape(T, -1), kept.reshape(T, -1)
    out = []
    for i, name in enumerate(names):
        axes = tuple(figures(sums, rf, kf, dt, p, [3 * i + a], segment_lengths) for a in range(3))
        pooled = figures(sums, rf, kf, dt, p, slice(3 * i, 3 * i + 3), segment_lengths)
        n_fit = int(fitted[:, i].sum())
        out.append(MarkerNoise(name=name, axes=axes, pooled=pooled,
                               outlier_rate=float(outlier[:, i].sum() / n_fit) if n_fit else math.nan,
                               gaps=gap_stats(seen[:, i], dt)))
    return tuple(out)


def _speed_correlation(res: SetResiduals, dt: float) -> float:
    """Correlation between a frame's residual size (RMS over the set, first fit) and the set's speed."""
    size = res.frame_rms()
    centre = res.world_T_set[:, :3, 3]
    speed = np.linalg.norm(np.gradient(centre, dt, axis=0), axis=1)
    ok = np.isfinite(size) & res.used & np.r_[res.used[1:], False] & np.r_[False, res.used[:-1]]
    if ok.sum() < 10 or np.std(size[ok]) == 0 or np.std(speed[ok]) == 0:
        return math.nan
    return float(np.corrcoef(size[ok], speed[ok])[0, 1])


def measure_set(name: str, t: np.ndarray, points: np.ndarray, marker_names: Sequence[str], kind: str = "cluster",
                params: NoiseParams | None = None, segments: Sequence[tuple[int, int]] | None = None,
                per_marker_figures: bool = True) -> SetNoise:
    """Measure one rigid set: fit, residual figures per marker and axis and pooled, outliers, gaps, verdict.

    Parameters
    ----------
    name : str
    t : (T,) array
        Seconds.
    points : (T, k, 3) array
        Metres, NaN where unseen.
    marker_names : sequence of k str
    kind : str
        ``"glove"``, ``"cluster"`` or ``"grasp"`` (carried into the record).
    params : NoiseParams, optional
    segments : sequence of (start, end), optional
        Frame ranges in which the set is rigid, each with its own shape (:func:`fit_segments`); default: the
        whole recording, one shape.
    per_marker_figures : bool
        False: the set's pooled figures and verdict only, ``markers=()`` (what the graph's error model needs;
        each marker's and axis's fits are most of the rest of the work after the rigid fits).

    Returns
    -------
    SetNoise
        With ``figures=None`` and the reason when the set cannot be fitted (too few full frames).
    """
    p = params or NoiseParams()
    x = np.asarray(points, float)
    dt = frame_interval(t)
    seen = np.all(np.isfinite(x), axis=-1)
    k = x.shape[1]
    try:
        res, fitted_segments = (fit_set(x, p), None) if segments is None else fit_segments(x, segments, p)
    except RecordingError as exc:
        markers = tuple(MarkerNoise(n, (), ErrorFigures.empty(), math.nan, gap_stats(seen[:, i], dt))
                        for i, n in enumerate(marker_names))
        return SetNoise(name, kind, markers, None, 0, 3 * k - 6, math.nan, None, f"not measured: {exc}")
    fitted = np.isfinite(res.raw_kept[..., 0])
    sums = set_lag_sums(res.residuals, res.proj, dt, p, fitted_segments)
    # a shape per segment absorbs each segment's mean error: modelled as for still stretches
    lengths = None if fitted_segments is None else [b - a for a, b in fitted_segments]
    markers = per_marker(marker_names, seen, res.residuals, res.kept, sums, res.outlier, fitted, dt, p, lengths) \
        if per_marker_figures else ()
    fig = figures(sums, res.residuals.reshape(len(x), -1), res.kept.reshape(len(x), -1), dt, p,
                  segment_lengths=lengths)
    ratio = _spread_ratio(res.raw, res.raw_kept, dt, p)
    n_fit = int(fitted.sum())
    rate = float(res.outlier.sum() / n_fit) if n_fit else math.nan
    speed_corr = _speed_correlation(res, dt)
    rigid, reason = _verdict(fig, ratio, rate, speed_corr, p)
    return SetNoise(name=name, kind=kind, markers=markers, figures=fig, frames_used=int(res.used.sum()),
                    residual_dof=3 * k - 6, outlier_rate=rate, rigid=rigid, reason=reason,
                    shape=res.shape if segments is None else None, speed_correlation=speed_corr)


def frame_interval(t: np.ndarray) -> float:
    """Seconds: the median frame interval of timestamps ``t`` ``[T]`` (errors if fewer than 2 or not rising)."""
    t = np.asarray(t, float)
    if t.ndim != 1 or t.size < 2:
        raise RecordingError(f"timestamps must be [T >= 2] seconds, got shape {list(t.shape)}")
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise RecordingError("timestamps must increase (the median frame interval is not positive)")
    return dt


