"""The Fig. 8-like figure: what is drawn, where, and that a PNG is written headless."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dualgrasp_fg import features as F
from dualgrasp_fg import plot
from dualgrasp_fg.errors import DualgraspError

from ._truth_model import model_of, synthetic_drill


@pytest.fixture(scope="module")
def drill():
    m, *_ = synthetic_drill(0)
    fm = F.extract_features(m)
    # make one grasp unclustered, to see the triangles
    gs = list(fm.grasps)
    gs[0] = dataclasses.replace(gs[0], body=None, gobb=None)
    return dataclasses.replace(fm, grasps=tuple(gs))


def test_png_is_written_with_three_views(drill, tmp_path):
    out = tmp_path / "fig.png"
    fig = plot.plot_model(drill, out, title="drill")
    assert out.stat().st_size > 20_000
    with open(out, "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    axes = [a for a in fig.axes if hasattr(a, "zaxis")]
    assert len(axes) == 3
    assert fig._suptitle.get_text() == "drill"
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any(t.startswith("body 0") and "approach spread" in t for t in labels)
    assert any(t.startswith("unclustered (1 grasps)") for t in labels)


def test_every_point_box_and_arrow_is_drawn(drill):
    from matplotlib.figure import Figure

    fig = Figure()
    ax = fig.add_subplot(projection="3d")
    out = plot.plot_model(drill, ax=ax)
    assert out is fig and len(fig.axes) == 1
    n_points = sum(len(g.contact_points()) for g in drill.grasps)
    n_unclustered = sum(len(g.contact_points()) for g in drill.grasps if g.body is None)
    scat = [c for c in ax.collections if hasattr(c, "_offsets3d") and len(c._offsets3d[0]) > 0]
    assert sum(len(c._offsets3d[0]) for c in scat) == n_points
    n_boxes = sum(1 for g in drill.grasps if g.gobb is not None)
    assert len(ax.lines) == 12 * n_boxes
    quivers = [c for c in ax.collections if type(c).__name__ == "Line3DCollection"]
    assert len(quivers) == sum(1 for g in drill.grasps if g.approach is not None)
    assert n_unclustered > 0
    # the box edges are the box: every drawn corner is a corner of some GOBB
    corners = np.concatenate([plot.box_corners(g.gobb) for g in drill.grasps if g.gobb is not None])
    for line in ax.lines[:24]:
        xs, ys, zs = line.get_data_3d()
        for p in np.stack([xs, ys, zs], axis=1):
            assert np.min(np.linalg.norm(corners - p, axis=1)) < 1e-12


def test_equal_aspect_limits(drill):
    fig = plot.plot_model(drill)
    for ax in [a for a in fig.axes if hasattr(a, "zaxis")]:
        spans = [np.diff(ax.get_xlim())[0], np.diff(ax.get_ylim())[0], np.diff(ax.get_zlim())[0]]
        np.testing.assert_allclose(spans, spans[0], rtol=1e-9)
        pts = np.concatenate([g.contact_points() for g in drill.grasps])
        for k, lim in enumerate((ax.get_xlim(), ax.get_ylim(), ax.get_zlim())):
            assert lim[0] <= pts[:, k].min() and pts[:, k].max() <= lim[1]


def test_box_corners_are_the_box():
    m, *_ = synthetic_drill(1)
    box = F.extract_features(m).grasps[0].gobb
    C = plot.box_corners(box)
    assert box.contains(C, tol=1e-12).all()
    assert not box.contains(box.center + 1.01 * (C - box.center)).any()


def test_model_without_features_is_plotted_as_unclustered(tmp_path):
    m, *_ = synthetic_drill(0)
    fig = plot.plot_model(m, tmp_path / "raw.svg")
    assert (tmp_path / "raw.svg").read_text().lstrip().startswith("<?xml")
    assert "12 unclustered" in fig._suptitle.get_text()


def test_bad_input_and_paths(tmp_path, drill):
    with pytest.raises(DualgraspError, match="no contact points"):
        plot.plot_model(model_of([]))
    with pytest.raises(DualgraspError, match="does not exist"):
        plot.plot_model(drill, tmp_path / "nope" / "fig.png")
    with pytest.raises(DualgraspError, match="unknown figure format"):
        plot.plot_model(drill, tmp_path / "fig.bmpx")
    from matplotlib.figure import Figure

    with pytest.raises(DualgraspError, match="3D axes"):
        plot.plot_model(drill, ax=Figure().add_subplot())


def test_grasps_placed_by_the_second_pass_are_hollow(tmp_path):
    """A grasp whose thumb was never seen joins its body by the features' second pass: drawn as a hollow
    square in its body's colour, and named in the legend."""
    from matplotlib.colors import to_rgba

    from dualgrasp_fg.layout import FINGERS

    m, *_ = synthetic_drill(0)
    gs = list(m.grasps)
    c = np.array(gs[2].contacts)
    c[FINGERS.index("thumb")] = np.nan
    gs[2] = dataclasses.replace(gs[2], contacts=c)
    fm = F.extract_features(dataclasses.replace(m, grasps=tuple(gs)), F.FeatureParams(n_samples=0))
    assert fm.meta["features_assigned"] == [2] and fm.grasps[2].body is not None
    from matplotlib.figure import Figure

    fig = Figure()
    ax = fig.add_subplot(projection="3d")
    plot.plot_model(fm, ax=ax)
    scat = [col for col in ax.collections if hasattr(col, "_offsets3d") and len(col._offsets3d[0]) > 0]
    hollow = [col for col in scat if len(col.get_facecolor()) == 0 or col.get_facecolor()[0][3] == 0.0]
    assert len(hollow) == 1 and len(hollow[0]._offsets3d[0]) == len(fm.grasps[2].contact_points())
    np.testing.assert_allclose(hollow[0].get_edgecolor()[0], to_rgba(plot.BODY_COLORS[fm.grasps[2].body]))
    fig3 = plot.plot_model(fm, tmp_path / "fig.png")
    labels = [t.get_text() for t in fig3.legends[0].get_texts()]
    assert "partially observed, placed by the second pass (1 grasps)" in labels
