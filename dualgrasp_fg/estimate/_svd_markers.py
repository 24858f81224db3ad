"""The SVD baseline's use of markers fixed on the object: one more rigid set, fitted frame by frame (eq. 4).

Beyond the paper (which had the gloves only). Where the recording has object markers
(``Recording.object_markers``) and ``SVDParams.object_markers`` is on, the markers' configuration at a reference
frame — the first held frame showing three of them that are not in a row, brought into the object frame by the
hands' pose there (the identity at the first held frame) — is the object's own rigid set: at every held frame
showing three or more of its markers, the pose is the LS fit (Kabsch, :func:`dualgrasp_fg.geometry.rigid_fit_batch`)
of that configuration onto the markers seen, and the key states' poses are taken from those fits where their
reference frames have one, so the grasps' configurations are brought into the object frame by the markers too.
Frames without a marker fit keep the hands' chained pose.
"""

from __future__ import annotations

import numpy as np

from ..geometry import FIT_OK, rigid_fit_batch, transform_points
from ..geometry import inverse_pose as pose_inv
from ..recording import Recording

__all__ = ["marker_reference", "marker_poses"]


def marker_reference(rec: Recording, frames: np.ndarray, hand_poses: np.ndarray, collinear_tol: float,
                     min_spread: float) -> tuple[np.ndarray, int] | None:
    """``(configuration [M, 3] in the object frame, NaN for markers unseen there; its local frame)`` at the first
    held frame (of ``frames``) with three markers that fix a pose, placed by the hands' pose ``hand_poses`` of
    that frame; None when no held frame has one."""
    Z = np.asarray(rec.object_markers, dtype=np.float64)[frames]
    n_seen = np.isfinite(Z[..., 0]).sum(axis=1)
    for i in np.flatnonzero(n_seen >= 3):
        # a configuration must fix a rotation: fit it onto itself
        _, status = rigid_fit_batch(Z[i][None], Z[i][None], collinear_tol=collinear_tol, min_spread=min_spread)
        if status[0] == FIT_OK:
            return transform_points(pose_inv(hand_poses[i]), Z[i]), int(i)
    return None


def marker_poses(rec: Recording, frames: np.ndarray, config: np.ndarray, collinear_tol: float,
                 min_spread: float) -> tuple[np.ndarray, np.ndarray]:
    """``(world_T_object [N, 4, 4], ok [N] bool)`` at the held ``frames``: the LS fit of the object-frame marker
    ``config`` onto each frame's seen markers (``ok`` False where fewer than three fix a pose)."""
    Z = np.asarray(rec.object_markers, dtype=np.float64)[frames]
    src = np.broadcast_to(config, Z.shape)
    T, status = rigid_fit_batch(src, Z, collinear_tol=collinear_tol, min_spread=min_spread)
    return T, np.asarray(status) == FIT_OK
