"""Figures of an object model, like the paper's Fig. 8.

:func:`plot_model` draws, in the model's object frame: the contact points (squares coloured by body for
clustered grasps — hollow for the partially observed grasps that the features' second pass placed,
``meta["features_assigned"]`` — grey triangles for unclustered ones), every grasp-oriented bounding box (GOBB) as a wire
box in its body's colour, and every approach vector as a blue arrow from its origin ``a_i`` to the grasp
center. Axes are 3D with equal aspect. Without an ``ax`` the figure has three views: a perspective one and
two orthographic ones (looking down the object frame's z axis, and along its y axis).

The figure is a bare :class:`matplotlib.figure.Figure` (no pyplot, no global state), so it works headless;
it is written with the Agg renderer when ``path`` is given.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .errors import DualgraspError
from .model import GOBB, ObjectModel

__all__ = ["plot_model", "BODY_COLORS", "APPROACH_COLOR"]

#: body colours, in body order (blue is kept for the approach vectors, as in the paper's Fig. 8)
BODY_COLORS = ("tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
               "tab:cyan", "gold", "darkslategray")
APPROACH_COLOR = "tab:blue"
SURFACE_COLOR = "0.55"  # the fitted surface (grey)
UNCLUSTERED_COLOR = "0.45"

#: (title, elevation, azimuth, the axis looked along — None for the perspective view) of the default views
VIEWS = (("perspective", 22.0, -58.0, None), ("top (looking down z)", 90.0, -90.0, "z"),
         ("side (looking along y)", 0.0, -90.0, "y"))

# the 12 edges of a box, as pairs of corner indices (corners indexed by their sign bits along v1, v2, v3)
_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


class PlotError(DualgraspError):
    """A model or an output path that cannot be plotted."""


def _color(body: int | None) -> str:
    return UNCLUSTERED_COLOR if body is None else BODY_COLORS[body % len(BODY_COLORS)]


def box_corners(box: GOBB) -> np.ndarray:
    """``[8, 3]`` corners of a GOBB; corner ``i`` has sign ``+`` along axis ``k`` when bit ``k`` of ``i`` is set."""
    signs = np.array([[1.0 if (i >> k) & 1 else -1.0 for k in range(3)] for i in range(8)])
    half = np.asarray(box.extents) / 2.0
    return np.asarray(box.center) + (signs * half) @ np.asarray(box.axes)


def _assigned(model: ObjectModel) -> set[int]:
    """Ids of the grasps the features' second pass placed (:func:`dualgrasp_fg.features.assign_partial_grasps`), from the model's meta."""
    meta = model.meta if isinstance(model.meta, dict) else dict(model.meta or {})
    return {int(i) for i in meta.get("features_assigned", []) or []}


def _draw(ax, model: ObjectModel) -> list[np.ndarray]:
    """Draw the model into one 3D axes; return the arrays of drawn points (for the limits)."""
    extent = []
    assigned = _assigned(model)
    for g in model.grasps:
        pts = g.contact_points()
        if len(pts) == 0:
            continue
        extent.append(pts)
        clustered = g.body is not None
        if clustered and g.id in assigned:  # hollow: in its body by the second pass, not by eq. 12
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], marker="s", s=26, facecolors="none",
                       edgecolors=_color(g.body), linewidths=1.1, depthshade=False, zorder=3)
            continue
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], marker="s" if clustered else "^", s=26 if clustered else 34,
                   c=_color(g.body), edgecolors="k", linewidths=0.4, depthshade=False, zorder=3)
    for g in model.grasps:
        if g.gobb is None:
            continue
        C = box_corners(g.gobb)
        extent.append(C)
        for a, b in _EDGES:
            ax.plot(*C[[a, b]].T, color=_color(g.body), lw=0.7, alpha=0.55)
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from .contact_surface import surface_meshes

    for _, V, F in surface_meshes(model):  # the object's surface as the contacts' fit found it
        ax.add_collection3d(Poly3DCollection(V[F], facecolor=SURFACE_COLOR, edgecolor="none", alpha=0.15))
        extent.append(V)
    for g in model.grasps:
        if g.approach is None or g.center is None:
            continue
        o = np.asarray(g.approach.origin)
        v = np.asarray(g.center) - o
        extent.append(np.stack([o, o + v]))
        ax.quiver(o[0], o[1], o[2], v[0], v[1], v[2], color=APPROACH_COLOR, lw=1.1, arrow_length_ratio=0.18,
                  alpha=0.85 if g.body is not None else 0.4)
    return extent


def _equal_aspect(ax, extent: list[np.ndarray], zoom: float = 1.0) -> None:
    P = np.concatenate([np.atleast_2d(e) for e in extent]) if extent else np.zeros((1, 3))
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) == 0:
        P = np.zeros((1, 3))
    lo, hi = P.min(axis=0), P.max(axis=0)
    mid = (lo + hi) / 2.0
    half = max(float(np.max(hi - lo)) / 2.0 * 1.05, 0.01)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0), zoom=zoom)
    ax.set_xlabel("x [m]", fontsize=7, labelpad=-2)
    ax.set_ylabel("y [m]", fontsize=7, labelpad=-2)
    ax.set_zlabel("z [m]", fontsize=7, labelpad=-2)
    ax.tick_params(labelsize=6, pad=-1)


def _legend_handles(model: ObjectModel):
    from matplotlib.lines import Line2D

    from .features import approach_spread_deg

    spread = approach_spread_deg(model)
    handles: list[Any] = []
    for b in model.bodies:
        extra = f", approach spread {spread[b.id]:.0f}°" if b.id in spread else ""
        handles.append(Line2D([], [], ls="none", marker="s", mfc=_color(b.id), mec="k", mew=0.4, ms=6,
                              label=f"body {b.id} ({len(b.grasps)} grasps{extra})"))
    n_as = sum(1 for g in model.grasps if g.body is not None and g.id in _assigned(model))
    if n_as:
        handles.append(Line2D([], [], ls="none", marker="s", mfc="none", mec="k", mew=1.0, ms=6,
                              label=f"partially observed, placed by the second pass ({n_as} grasps)"))
    n_un = sum(1 for g in model.grasps if g.body is None)
    if n_un:
        handles.append(Line2D([], [], ls="none", marker="^", mfc=UNCLUSTERED_COLOR, mec="k", mew=0.4, ms=7,
                              label=f"unclustered ({n_un} grasps)"))
    if any(g.gobb is not None for g in model.grasps):
        handles.append(Line2D([], [], color="k", lw=0.8, label="GOBB (body colour)"))
    if any(g.approach is not None for g in model.grasps):
        handles.append(Line2D([], [], color=APPROACH_COLOR, lw=1.2, marker=">", ms=5, label="approach vector"))
    from .contact_surface import surface_meshes

    kinds = sorted({name.split("_")[-1] for name, _, _ in surface_meshes(model)})
    if kinds:
        from matplotlib.patches import Patch

        handles.append(Patch(facecolor=SURFACE_COLOR, alpha=0.3, label=f"fitted surface ({', '.join(kinds)})"))
    return handles


def plot_model(model: ObjectModel, path: str | Path | None = None, ax=None, title: str | None = None):
    """A Fig. 8-like figure of ``model`` (module docstring); written to ``path`` when given.

    Parameters
    ----------
    model : ObjectModel
        Best with features (:func:`dualgrasp_fg.features.extract_features`); without them every grasp is drawn
        as unclustered and there are no boxes or arrows.
    path : str or Path, optional
        Output file; the format follows its extension (``.png`` — rendered with Agg — ``.pdf``, ``.svg``).
    ax : mpl_toolkits.mplot3d.Axes3D, optional
        Draw into this 3D axes only (one view) instead of a new three-view figure.
    title : str, optional
        Figure title; default names the estimator and the numbers of grasps and bodies.

    Returns
    -------
    matplotlib.figure.Figure
    """
    if not isinstance(model, ObjectModel):
        raise PlotError(f"plot_model: expected an ObjectModel, got {type(model).__name__}")
    if not any(len(g.contact_points()) for g in model.grasps):
        raise PlotError(f"plot_model: the {model.method} model has no contact points to plot")
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3d projection)
    from matplotlib.figure import Figure

    n_un = sum(1 for g in model.grasps if g.body is None)
    default_title = (f"{model.method} model: {len(model.grasps)} grasps, {len(model.bodies)} bodies, "
                     f"{n_un} unclustered (object frame)")
    if ax is not None:
        if not hasattr(ax, "zaxis"):
            raise PlotError("plot_model: ax must be a 3D axes (add_subplot(..., projection='3d'))")
        fig = ax.figure
        _equal_aspect(ax, _draw(ax, model))
        ax.set_title(title or default_title, fontsize=9)
    else:
        fig = Figure(figsize=(13.5, 5.2), dpi=110)
        for k, (name, elev, azim, along) in enumerate(VIEWS):
            a = fig.add_subplot(1, len(VIEWS), k + 1, projection="3d")
            extent = _draw(a, model)
            _equal_aspect(a, extent, zoom=1.0 if along is None else 1.25)
            a.view_init(elev=elev, azim=azim)
            if along is not None:  # orthographic, and the axis seen end-on says nothing
                a.set_proj_type("ortho")
                getattr(a, f"set_{along}ticks")([])
                getattr(a, f"set_{along}label")("")
            a.set_title(name, fontsize=9, pad=0)
        fig.suptitle(title or default_title, fontsize=11)
        handles = _legend_handles(model)
        if handles:
            fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=8, frameon=False)
        fig.subplots_adjust(left=0.0, right=1.0, top=0.9, bottom=0.08, wspace=0.0)
    if path is not None:
        _save(fig, Path(path))
    return fig


#: the figure formats :func:`plot_model` writes (by the file's extension)
FIGURE_EXTS = (".png", ".pdf", ".svg")


def _save(fig, path: Path) -> None:
    if not path.parent.exists():
        raise PlotError(f"{path}: the folder {path.parent} does not exist; create it or choose another path")
    fmt = path.suffix.lower().lstrip(".") or "png"
    if fmt not in ("png", "pdf", "svg"):
        raise PlotError(f"{path}: unknown figure format {path.suffix!r}; use .png, .pdf or .svg")
    from ._output import atomic_write

    with atomic_write(path, "the figure") as tmp:  # a bare Figure renders with Agg; a pyplot one keeps its canvas
        fig.savefig(tmp, format=fmt)
