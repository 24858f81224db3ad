"""Models a robot can use: pre-grasp hypotheses for planners (YAML) and a 3-D scene for viewers (GLB, PLY).

- :func:`grasps_yaml` — each grasp that has an approach vector (eq. 13) as a pre-grasp hypothesis, with field
  names of ``moveit_msgs/Grasp`` where they apply (``grasp_pose`` a ``PoseStamped``, ``pre_grasp_approach`` a
  ``GripperTranslation``), its GOBB (Section IV-C) and its contact points. Units metres; quaternions
  ``x, y, z, w`` as ROS ``geometry_msgs/Quaternion``; every position in the object frame (the world frame at
  the first held frame), named by ``frame_id``. The format is documented in docs/formats.md.
- :func:`scene` — a ``trimesh.Scene``: contacts as small spheres, GOBBs as boxes, approach vectors as arrows,
  and the object's surface as the contacts' fit found it (balls, barrels, planes), translucent.
- :func:`export_model` — either one written to a file the project's one safe way (a failed export leaves no
  half-written file).

The grasp frame (``object_T_grasp``) is gripper-agnostic: its origin is the grasp center ``c_i`` (eq. 11, the
point the fingers close around), its z axis the approach direction (the hand moves along +z onto the
object), its y axis the grasp direction ``D_i`` (eq. 10, the row of the fingers) made perpendicular to z, and
``x = y × z``. A planner maps it onto its own gripper's frame.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from ._output import atomic_write
from .errors import DualgraspError
from .layout import FINGERS
from .model import ObjectModel

__all__ = ["ExportError", "ExportParams", "FORMATS", "GRASPS_FORMAT", "grasps_yaml", "scene", "export_model",
           "format_of"]

#: the formats of :func:`export_model` (``dualgrasp export --format``) and the file extensions they imply
FORMATS = {"grasps-yaml": (".yaml", ".yml"), "glb": (".glb",), "ply": (".ply",)}
GRASPS_FORMAT = "dualgrasp-grasps"

_HAND_RGBA = {"left": (40, 110, 230, 255), "right": (230, 80, 40, 255)}
_BOX_RGBA = (90, 180, 90, 90)
_ARROW_RGBA = (30, 30, 30, 255)
_SURFACE_RGBA = (160, 160, 160, 70)


class ExportError(DualgraspError):
    """A model that cannot be exported (nothing to draw, an unknown format, a missing mesh library)."""


@dataclasses.dataclass(frozen=True)
class ExportParams:
    """Parameters of the export.

    Attributes
    ----------
    frame_id : str
        The object frame's name in ``header.frame_id`` (a planner's TF frame of the object).
    desired_distance_m, min_distance_m : float
        ``pre_grasp_approach``'s travel along the approach direction onto the grasp pose (metres), as in
        ``moveit_msgs/GripperTranslation``; the demonstration gives the direction, not a robot's stand-off.
    contact_radius_m, arrow_radius_m : float
        Sizes in the scene: contact spheres' radius, approach arrows' shaft radius (metres).
    """

    frame_id: str = "object"
    desired_distance_m: float = 0.10
    min_distance_m: float = 0.05
    contact_radius_m: float = 0.004
    arrow_radius_m: float = 0.0015

    def __post_init__(self) -> None:
        if not self.frame_id.strip():
            raise ExportError("ExportParams.frame_id must name the object frame, got an empty name")
        for name in ("desired_distance_m", "min_distance_m", "contact_radius_m", "arrow_radius_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ExportError(f"ExportParams.{name} must be > 0 metres, got {v!r}")
        if self.min_distance_m > self.desired_distance_m:
            raise ExportError(f"ExportParams.min_distance_m={self.min_distance_m} must not exceed "
                              f"desired_distance_m={self.desired_distance_m}")


def _perp(v: np.ndarray, z: np.ndarray) -> np.ndarray | None:
    """The unit part of ``v`` perpendicular to the unit ``z``; None where it (nearly) vanishes."""
    u = v - (v @ z) * z
    n = float(np.linalg.norm(u))
    return u / n if n > 1e-9 else None


def grasp_frame(g) -> np.ndarray:
    """``object_T_grasp`` ``[4, 4]`` of a grasp with an approach vector (module docstring for its axes)."""
    z = np.asarray(g.approach.direction, float)
    z = z / np.linalg.norm(z)
    y = None
    for v in (g.direction, None if g.gobb is None else g.gobb.axes[0]):
        if v is not None and np.all(np.isfinite(v)):
            y = _perp(np.asarray(v, float), z)
            if y is not None:
                break
    if y is None:  # no usable direction: the coordinate axis least aligned with z (never parallel to it)
        e = np.eye(3)[int(np.argmin(np.abs(z)))]
        y = (e - (e @ z) * z) / np.linalg.norm(e - (e @ z) * z)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    T[:3, 3] = _center(g)
    return T


def _center(g) -> np.ndarray:
    """The grasp center (eq. 11), or the mean of its contact points where the model has none."""
    if g.center is not None and np.all(np.isfinite(g.center)):
        return np.asarray(g.center, float)
    return np.asarray(g.contact_points(), float).mean(axis=0)


def _quaternion_xyzw(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()  # scipy's order is x, y, z, w (scalar last), as ROS
    q = -q if q[3] < 0 else q
    return [float(x) for x in q]


def _xyz(v) -> dict[str, float]:
    return {k: float(x) for k, x in zip("xyz", np.asarray(v, float))}


def _pose_stamped(T: np.ndarray, frame_id: str) -> dict[str, Any]:
    q = _quaternion_xyzw(T[:3, :3])
    return {"header": {"frame_id": frame_id},
            "pose": {"position": _xyz(T[:3, 3]), "orientation": dict(zip("xyzw", q))}}


def _floats(a) -> list:
    return np.asarray(a, float).tolist()


def _hypothesis(g, p: ExportParams) -> dict[str, Any]:
    """One grasp as a pre-grasp hypothesis (moveit_msgs/Grasp's names where they apply)."""
    a = g.approach
    return {
        "id": int(g.id),
        "body": None if g.body is None else int(g.body),
        "hand": g.hand_name,
        "fingers": list(g.fingers),
        "t_start": float(g.t_start), "t_end": float(g.t_end),
        "grasp_pose": _pose_stamped(grasp_frame(g), p.frame_id),
        "pre_grasp_approach": {
            "direction": {"header": {"frame_id": p.frame_id}, "vector": _xyz(a.direction)},
            "desired_distance": p.desired_distance_m, "min_distance": p.min_distance_m,
        },
        "approach_origin": _floats(a.origin),
        "box": None if g.gobb is None else {"center": _floats(g.gobb.center), "axes": _floats(g.gobb.axes),
                                            "extents": _floats(g.gobb.extents)},
        "contacts": [{"finger": f, "position": _floats(g.contacts[FINGERS.index(f)])} for f in g.fingers
                     if np.all(np.isfinite(g.contacts[FINGERS.index(f)]))],
    }


def _why_no_approach(g) -> str:
    if g.center is None:
        return "no features: the model was saved before feature extraction (dualgrasp_fg.features)"
    return "no approach vector: its BACK1, BACK2 or WRIST diode was never seen (eq. 13)"


def grasps_yaml(model: ObjectModel, params: ExportParams | None = None) -> dict[str, Any]:
    """The model's pre-grasp hypotheses as a plain dict (what :func:`export_model` writes as YAML).

    Every grasp with an approach vector is one hypothesis (a grasp without one — its back-of-hand diodes were
    never seen — is listed in ``skipped`` with the reason). ``object_pose`` is the object's final pose in the
    world (``world_T_object`` at the last held frame), for placing the object frame.
    """
    p = params if params is not None else ExportParams()
    hyps = [_hypothesis(g, p) for g in model.grasps if g.approach is not None]
    skipped = [{"id": int(g.id), "why": _why_no_approach(g)} for g in model.grasps if g.approach is None]
    return {
        "format": GRASPS_FORMAT, "version": 1, "units": "m", "quaternion_order": "xyzw",
        "frame_id": p.frame_id, "object_frame": "world frame at the first held frame",
        "method": model.method, "source": str(model.meta.get("source", "")),
        "object_pose": _pose_stamped(np.asarray(model.final_world_T_object, float), "world"),
        "bodies": [{"id": int(b.id), "grasps": [int(i) for i in b.grasps]} for b in model.bodies],
        "grasps": hyps,
        "skipped": skipped,
    }


def _arrow(origin: np.ndarray, tip: np.ndarray, radius: float):
    """A cylinder from ``origin`` to ``tip`` with a cone head (trimesh meshes, metres)."""
    import trimesh

    v = tip - origin
    n = float(np.linalg.norm(v))
    head = min(0.3 * n, 12 * radius)
    neck = origin + v * (1 - head / n)
    shaft = trimesh.creation.cylinder(radius=radius, segment=np.stack([origin, neck]))
    T = np.eye(4)
    T[:3, :3] = trimesh.geometry.align_vectors([0, 0, 1], v / n)[:3, :3]
    T[:3, 3] = neck
    cone = trimesh.creation.cone(radius=3 * radius, height=head, transform=T)
    return trimesh.util.concatenate([shaft, cone])


def _colour(mesh, rgba) -> None:
    mesh.visual.face_colors = np.tile(np.asarray(rgba, np.uint8), (len(mesh.faces), 1))


def scene(model: ObjectModel, params: ExportParams | None = None):
    """A ``trimesh.Scene`` of the model in the object frame (metres).

    Geometry names say what each is: ``contact_<grasp>_<finger>`` (spheres, coloured by hand),
    ``gobb_<grasp>`` (one box per GOBB, translucent), ``approach_<grasp>`` (an arrow from the approach origin
    to the grasp center), ``surface_<k>_<kind>`` (the fitted surface's shapes over the part each was seen on,
    translucent, both sides; :func:`dualgrasp_fg.contact_surface.surface_meshes`).
    """
    trimesh = _trimesh()
    p = params if params is not None else ExportParams()
    out = trimesh.Scene()
    for g in model.grasps:
        for f in g.fingers:
            xyz = g.contacts[FINGERS.index(f)]
            if np.all(np.isfinite(xyz)):
                s = trimesh.creation.icosphere(subdivisions=1, radius=p.contact_radius_m)
                s.apply_translation(xyz)
                _colour(s, _HAND_RGBA[g.hand_name])
                out.add_geometry(s, geom_name=f"contact_{g.id}_{f}", node_name=f"contact_{g.id}_{f}")
        if g.gobb is not None:
            T = np.eye(4)
            T[:3, :3] = np.asarray(g.gobb.axes, float).T  # columns: the box's axes v1, v2, v3
            T[:3, 3] = g.gobb.center
            box = trimesh.creation.box(extents=np.asarray(g.gobb.extents, float), transform=T)
            _colour(box, _BOX_RGBA)
            out.add_geometry(box, geom_name=f"gobb_{g.id}", node_name=f"gobb_{g.id}")
        if g.approach is not None and float(np.linalg.norm(_center(g) - g.approach.origin)) > 1e-6:
            arrow = _arrow(np.asarray(g.approach.origin, float), _center(g), p.arrow_radius_m)
            _colour(arrow, _ARROW_RGBA)
            out.add_geometry(arrow, geom_name=f"approach_{g.id}", node_name=f"approach_{g.id}")
    from .contact_surface import surface_meshes

    for name, V, F in surface_meshes(model):
        mesh = trimesh.Trimesh(vertices=V, faces=np.concatenate([F, F[:, ::-1]]), process=False)
        _colour(mesh, _SURFACE_RGBA)
        out.add_geometry(mesh, geom_name=name, node_name=name)
    if not out.geometry:
        raise ExportError("the model has no contact point, GOBB or approach vector to draw")
    return out


def _trimesh():
    try:
        import trimesh
    except ImportError:
        raise ExportError("the 3-D export needs trimesh: pip install trimesh") from None
    return trimesh


def format_of(path: str | Path, format: str | None = None) -> str:
    """``format``, checked, or the one ``path``'s extension implies (:data:`FORMATS`)."""
    if format is not None:
        if format not in FORMATS:
            raise ExportError(f"unknown export format {format!r}; choose one of {', '.join(FORMATS)}")
        return format
    ext = Path(path).suffix.lower()
    for name, exts in FORMATS.items():
        if ext in exts:
            return name
    raise ExportError(f"{path}: the extension {ext or '(none)'} names no export format; give one of "
                      f"{', '.join(FORMATS)}")


def _encode(model: ObjectModel, format: str, params: ExportParams | None) -> bytes:
    if format == "grasps-yaml":
        import yaml

        return yaml.safe_dump(grasps_yaml(model, params), sort_keys=False, default_flow_style=None).encode()
    sc = scene(model, params)
    if format == "glb":
        return bytes(sc.export(file_type="glb"))
    return bytes(sc.to_mesh().export(file_type="ply"))


def export_model(model: ObjectModel, path: str | Path, format: str | None = None,
                 params: ExportParams | None = None) -> Path:
    """Write ``model`` as ``format`` (:data:`FORMATS`; default: from the extension) to ``path``.

    Written through :func:`dualgrasp_fg._output.atomic_write` (a temporary file next to ``path``, fsynced, then
    moved into place), so a failure leaves any earlier file as it was. Whether an existing ``path`` may be replaced is the caller's
    decision (``dualgrasp export`` asks for ``--force``).
    """
    path = Path(path)
    data = _encode(model, format_of(path, format), params)
    with atomic_write(path, "the export") as tmp:
        tmp.write_bytes(data)
    return path
