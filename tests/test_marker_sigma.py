"""estimate._graph_markers.measured_marker_sigma: the object markers' own error, from their rigid set alone."""

import dataclasses
import json

import numpy as np
import pytest

from dualgrasp_fg.estimate import _graph_markers as mk
from dualgrasp_fg.estimate.graph import GraphParams

pytest.importorskip("drivers.sim")
from drivers.sim import simulate


@pytest.mark.parametrize("noise, markers", [("default", 3), ("measured", 5)])
def test_the_markers_error_is_measured_from_their_rigid_set(noise, markers):
    """Within 15 % of the simulator's per-frame error ``sqrt(white^2 + slow^2)`` per axis (0.57 mm and 0.16 mm):
    the markers' outlier bursts (20–60 mm) do not count, nor the six degrees of freedom each frame's fit takes."""
    rec = simulate("bottle", seed=7, rate=60.0, grasps=4, noise=noise, calibration=False, object_markers=markers)
    nz = json.loads(rec.meta["params"])["noise"]
    true = np.hypot(nz["diode_sigma"], nz["diode_bias_sigma"])
    got = mk.measured_marker_sigma(rec, GraphParams(), 0, rec.n_frames)
    assert got == pytest.approx(true, rel=0.15)
    # a marker seen 40 mm off in a run of frames (an outlier burst) changes it by little
    Z = np.array(rec.object_markers)
    Z[100:110, 0] += 0.04
    bad = dataclasses.replace(rec, object_markers=Z)
    assert mk.measured_marker_sigma(bad, GraphParams(), 0, rec.n_frames) == pytest.approx(got, rel=0.05)


def test_no_measure_without_markers_in_use_or_enough_frames():
    rec = simulate("bottle", seed=7, rate=60.0, grasps=4, calibration=False, object_markers=3)
    assert mk.measured_marker_sigma(rec, GraphParams().with_(object_markers=False), 0, rec.n_frames) is None
    assert mk.measured_marker_sigma(rec, GraphParams(), 0, mk.MIN_SIGMA_FRAMES - 1) is None
    two = simulate("bottle", seed=7, rate=60.0, grasps=4, calibration=False, object_markers=2)
    assert mk.measured_marker_sigma(two, GraphParams(), 0, two.n_frames) is None
    plain = simulate("bottle", seed=7, rate=60.0, grasps=4, calibration=False)
    assert mk.measured_marker_sigma(plain, GraphParams(), 0, plain.n_frames) is None
