"""Markers fixed on the object in the graph estimator: their sightings as point sets of the problem.

A recording may carry markers fixed on the object itself (``Recording.object_markers`` ``[T, M, 3]``, metres,
world frame, NaN unseen; named by ``layout.object_markers``). Each marker sits at an unknown, fixed place ``m_j``
in the object frame and is seen in every frame: ``z = world_T_object · m_j + n`` (the object-marker sighting of
:func:`.factors.object_marker`, the rigid sighting's equation). The batch problem holds them as *point sets*
after the timeline's grasps: set ``s`` is markers ``8 s .. 8 s + 7`` (a (frame, grasp) pair has eight point
slots), spanning every held frame, with no drift and no wobble (no hand), ``grasp_hand = 2 + s`` (so that each
marker is a track of its own in the correlated covariance), and the markers' own noise
(``NoiseParams.object_marker_sigma``). Everything else — the robust loss, the outlier gate, the structured solve,
the covariances — treats them as it treats a grasp's diodes.

The solved span stays the held period (``ObjectModel.frames``, the MODEL.json contract): the markers' sightings
outside it are not used.
"""

from __future__ import annotations

import numpy as np

from ..geometry import FIT_OK, inverse_pose, rigid_fit_batch
from ..recording import Recording
from ._graph_params import GraphParams

__all__ = ["MARKERS_PER_SET", "n_marker_sets", "marker_sightings", "marker_counts", "marker_shapes", "with_markers",
           "pinned_by_markers", "measured_marker_sigma"]

#: markers per point set (the point slots of a (frame, grasp) pair, ``_graph_core.N_SLOTS``)
MARKERS_PER_SET = 8


def n_marker_sets(rec: Recording, params: GraphParams) -> int:
    """How many point sets the object markers take in the problem (0: none, or ``noise.object_markers`` off)."""
    m = rec.object_markers
    if not params.noise.object_markers or m is None or m.shape[1] == 0:
        return 0
    return -(-int(m.shape[1]) // MARKERS_PER_SET)


def marker_sightings(rec: Recording, params: GraphParams, f0: int, f1: int) -> np.ndarray:
    """``[N, n_sets, 8, 3]`` the object markers' sightings over the held frames ``f0:f1`` (m, world), NaN where
    unseen and in the unused slots of the last set."""
    n = n_marker_sets(rec, params)
    out = np.full((f1 - f0, n * MARKERS_PER_SET, 3), np.nan)
    if n:
        m = np.asarray(rec.object_markers, dtype=np.float64)[f0:f1]
        out[:, :m.shape[1]] = m
    return out.reshape(f1 - f0, n, MARKERS_PER_SET, 3)


def marker_counts(Zm: np.ndarray) -> np.ndarray:
    """``[n_sets, 8]`` sightings of each marker over the held frames (of :func:`marker_sightings`)."""
    return np.isfinite(Zm[..., 0]).sum(axis=0)


def marker_shapes(Zm: np.ndarray, T: np.ndarray) -> list[np.ndarray]:
    """Initial marker positions, one ``[8, 3]`` per set (object frame, m): the median over the held frames of
    each sighting brought into the object frame by the initial poses ``T`` ``[N, 4, 4]`` (robust to the frames
    the hands' fits got wrong); NaN for a marker never seen."""
    Ti = inverse_pose(T)
    out = []
    for s in range(Zm.shape[1]):
        Zo = np.einsum("nij,nkj->nki", Ti[:, :3, :3], Zm[:, s]) + Ti[:, None, :3, 3]
        seen = np.isfinite(Zo[..., 0]).any(axis=0)
        sh = np.full((MARKERS_PER_SET, 3), np.nan)
        if seen.any():
            sh[seen] = np.nanmedian(Zo[:, seen], axis=0)
        out.append(sh)
    return out


def with_markers(rec: Recording, Zf: np.ndarray, pair_g: np.ndarray, pair_i: np.ndarray, n_grasps: int,
                 params: GraphParams, f0: int, f1: int) -> np.ndarray:
    """``Zf`` ``[F, 8, 3]`` (the pairs' sightings) with the marker sets' pairs (``pair_g >= n_grasps``) filled
    from :func:`marker_sightings` of the held frames ``f0:f1``."""
    mp = pair_g >= n_grasps
    if mp.any():
        Zm = marker_sightings(rec, params, f0, f1)
        Zf[mp] = Zm[pair_i[mp], pair_g[mp] - n_grasps]
    return Zf


def pinned_by_markers(rec: Recording, params: GraphParams) -> np.ndarray | None:
    """``[T]`` bool: frames in which the object markers fix the object's pose by themselves (three or more seen,
    spread more than ``handover.min_spread`` across the line that fits them best, as a hand must be,
    :func:`._graph_checks.pinned_frames`); None when the solve does not use markers."""
    if not n_marker_sets(rec, params):
        return None
    Z = np.asarray(rec.object_markers, dtype=np.float64)
    out = np.isfinite(Z[..., 0]).sum(axis=1) >= 3
    rows = np.flatnonzero(out)
    if rows.size:
        _, status = rigid_fit_batch(Z[rows], Z[rows], min_spread=params.handover.min_spread)
        out[rows] = np.asarray(status) == FIT_OK
    return out


#: an object marker whose scatter about its place in the object frame exceeds this many times the sightings'
#: own scatter (``sigma_hat``) does not move with the object
RIGIDITY_RATIO = 3.0


def rigidity_problems(rec: Recording, params: GraphParams, T: np.ndarray, f0: int, sigma_hat: float) -> list[str]:
    """Warnings for object markers that do not hold still in the object frame of the solved poses ``T``
    ``[N, 4, 4]`` (frames ``f0 ..``): a soft object, or a marker that slid or was swapped. The robust loss would
    otherwise down-weight such a marker's sightings silently and let it bend the poses where it is the only
    one seen. The scatter of a marker is the median over its sightings of its distance from its median place
    (robust to the outliers the solve rejects), against that of 3-D noise of ``sigma_hat`` per axis (1.54 sigma)."""
    if not n_marker_sets(rec, params):
        return []
    names = rec.layout.object_marker_names()
    m = np.asarray(rec.object_markers, dtype=np.float64)[f0:f0 + T.shape[0]]
    Ti = inverse_pose(T)
    Zo = np.einsum("nij,nkj->nki", Ti[:, :3, :3], m) + Ti[:, None, :3, 3]
    typical = 1.54 * max(float(sigma_hat), 1e-6)  # median distance of 3-D Gaussian noise of sigma per axis
    out = []
    for j, name in enumerate(names):
        z = Zo[np.isfinite(Zo[:, j, 0]), j]
        if z.shape[0] < 3:
            continue
        d = float(np.median(np.linalg.norm(z - np.median(z, axis=0), axis=1)))
        if d > RIGIDITY_RATIO * typical:
            out.append(f"{rec.meta.get('source', 'recording')}: object marker {name} lies {1e3 * d:.2f} mm (median) "
                       f"from its place on the object, {d / typical:.1f} times what the sightings' own scatter gives: "
                       "the object is not rigid there or the marker slid; leave it out of the layout's "
                       "[object] markers, or all of them (NoiseParams(object_markers=False), "
                       "reconstruct --no-object-markers)")
    return out


#: frames with every object marker seen that :func:`measured_marker_sigma` needs
MIN_SIGMA_FRAMES = 20
#: a frame whose largest marker residual is this many rough sigmas holds an outlier (:func:`measured_marker_sigma`)
OUTLIER_SIGMAS = 6.0


def measured_marker_sigma(rec: Recording, params: GraphParams, f0: int, f1: int) -> float | None:
    """The object markers' own sighting error per axis [m] over the held frames ``f0:f1``, from their rigid set
    alone; None where it cannot be measured (markers not used, fewer than three, fewer than
    :data:`MIN_SIGMA_FRAMES` frames with all of them seen).

    Why: the markers and the gloves' diodes are seen by one capture system, but a diode of a holding hand also
    carries the hand's wobble in the grasp, which the markers on the object do not; weighted with the diodes'
    ``sigma`` the markers count for less than they know wherever their own error is smaller (under the
    ``measured`` profile's errors: 0.16 mm per axis against the diodes' 0.5 mm ``sigma``), and the graph's final
    pose lies well above the Cramér–Rao bound (``benchmarks/bench_object_markers.py --bound``, docs/results.md).
    Pass it as ``NoiseParams.object_marker_sigma``.

    How: every frame with all markers seen is fitted rigidly (eq. 4) to their configuration (the median over
    those frames of the sightings brought into the first such frame, refined once); the frames whose largest
    residual exceeds :data:`OUTLIER_SIGMAS` times a rough scale (``sqrt(median(r^2) / 0.455)``) are left out
    (they hold an outlier); the mean square residual of the others, corrected for the six degrees of freedom each
    fit takes (``3 M / (3 M - 6)``), is the per-frame error: white and slowly varying parts together, as each
    frame's pose sees them."""
    if not n_marker_sets(rec, params):
        return None
    Z = np.asarray(rec.object_markers, dtype=np.float64)[f0:f1]
    M = Z.shape[1]
    full = Z[np.isfinite(Z[..., 0]).all(axis=1)]
    if M < 3 or full.shape[0] < MIN_SIGMA_FRAMES:
        return None
    ref = full[0]
    for _ in range(2):
        T, status = rigid_fit_batch(full, ref)                       # ref_T_frame
        ok = np.asarray(status) == FIT_OK
        if ok.sum() < MIN_SIGMA_FRAMES:
            return None
        moved = np.einsum("nij,nkj->nki", T[ok, :3, :3], full[ok]) + T[ok, None, :3, 3]
        ref = np.median(moved, axis=0)
    r = moved - ref
    rough = np.sqrt(np.median(r * r) / 0.4549)
    clean = np.abs(r).max(axis=(1, 2)) <= OUTLIER_SIGMAS * rough        # frames without an outlier
    return float(np.sqrt(np.mean(r[clean] ** 2) * (3 * M) / (3 * M - 6)))
