"""Markers fixed on the object as factors of the graph (issue 17, point 2): the kernel, the batch solve, the
gtsam oracle, the switch and the SVD baseline's use of them.

The recordings are ``tests.test_graph.synthetic``'s hand-made demonstrations (rigid diode sets on a smoothly
moving object, known truth) with markers added at fixed places on the object (:func:`with_markers`).
"""

from __future__ import annotations

import dataclasses
import warnings

import gtsam
import numpy as np
import pytest

from dualgrasp_fg import geometry as lie
from dualgrasp_fg.errors import EstimationError
from dualgrasp_fg.estimate import _graph_core as core
from dualgrasp_fg.estimate import factors as fx
from dualgrasp_fg.estimate._graph_problem import build_problem, initial_guess
from dualgrasp_fg.estimate.graph import GraphParams, NoiseParams, estimate_graph
from dualgrasp_fg.estimate.gtsam_graph import P, X, build_gtsam_graph
from dualgrasp_fg.estimate.svd import SVDParams, estimate_svd

from .test_factors import KINDS, _num_pose, _num_vec, _pose
from .test_graph import OFFSETS, _dense_information, pose_errors, synthetic

#: markers on the object, body frame (m): 6-12 cm apart, around the diode sets' region
MARKERS_BODY = np.array([[0.06, 0.0, 0.02], [-0.03, 0.05, -0.02], [-0.03, -0.05, 0.03], [0.0, 0.0, -0.06]])


def with_markers(rec, truth, n: int = 3, sigma: float = 0.5e-3, slow: float = 0.0, seed: int = 0, unseen=0.0,
                 outliers=0.0):
    """``rec`` with ``n`` markers fixed on the object (``MARKERS_BODY``): ``world_T_body @ m`` plus white noise
    ``sigma`` and a first-order Gauss-Markov part ``slow`` (1 s), a fraction ``unseen`` of sightings lost and a
    fraction ``outliers`` moved 2-5 cm (reflections)."""
    rng = np.random.default_rng([seed, 5])
    W = truth["world_T_body"]
    m = MARKERS_BODY[:n]
    z = np.einsum("tij,mj->tmi", W[:, :3, :3], m) + W[:, None, :3, 3]
    if slow:
        phi = np.exp(-np.median(np.diff(rec.t)))
        b = np.zeros_like(z)
        b[0] = slow * rng.normal(size=z.shape[1:])
        e = slow * np.sqrt(1 - phi * phi) * rng.normal(size=z.shape)
        for k in range(1, z.shape[0]):
            b[k] = phi * b[k - 1] + e[k]
        z = z + b
    z = z + sigma * rng.normal(size=z.shape)
    if outliers:
        bad = rng.random(z.shape[:2]) < outliers
        d = rng.normal(size=(int(bad.sum()), 3))
        z[bad] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.02, 0.05, size=(int(bad.sum()), 1))
    if unseen:
        z[rng.random(z.shape[:2]) < unseen] = np.nan
    layout = dataclasses.replace(rec.layout, object_markers=tuple((f"OBJ{j + 1}",) for j in range(n)))
    return dataclasses.replace(rec, layout=layout, object_markers=z)


def final_error(model, truth) -> tuple[float, float]:
    """``(rotation [rad], position [m])`` error of the final pose (object frame at the first held frame), the
    position taken at the object (the markers' centroid), not at the world origin a metre away."""
    W = truth["world_T_body"]
    xi = pose_errors(model, truth)[-1]
    f0, f1 = int(model.frames[0]), int(model.frames[-1])
    c = lie.transform_points(W[f0], MARKERS_BODY.mean(axis=0))          # object frame: the world at f0
    true_c = lie.transform_points(W[f1] @ lie.inverse_pose(W[f0]), c)
    return float(np.linalg.norm(xi[:3])), float(np.linalg.norm(lie.transform_points(model.world_T_object[-1], c)
                                                                 - true_c))


# ----------------------------------------------------------------------------------------------------------------
# the kernel
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_object_marker_kernel_jacobians_against_central_differences(kind):
    rng = np.random.default_rng(10 + KINDS.index(kind))
    sigma = 0.0007
    for _ in range(3):
        T = _pose(kind, rng)
        m = rng.normal(scale=0.08, size=3)
        z = gtsam.Pose3(T).transformFrom(m) + rng.normal(scale=0.002, size=3)
        blk = fx.object_marker(T[None], m[None], z[None], sigma)
        # the residual in the object's axes, whitened
        np.testing.assert_allclose(blk.e[0] * sigma, m - (lie.inverse_pose(T) @ np.r_[z, 1.0])[:3], atol=1e-12)
        # pose and marker Jacobians of the world residual (gtsam's transformFrom) against central differences
        r, Jx, Jm, Jt = blk.world(T[None])
        assert Jt is None
        num_x = _num_pose(lambda TT, m=m, z=z: fx.object_marker(TT[None], m[None], z[None], sigma).world(TT[None])[0][0],
                          T)
        np.testing.assert_allclose(Jx[0], num_x, atol=1e-5 * np.abs(num_x).max())
        num_m = _num_vec(lambda mm, T=T, z=z: fx.object_marker(T[None], mm[None], z[None], sigma).world(T[None])[0][0],
                         m)
        np.testing.assert_allclose(Jm[0], num_m, atol=1e-6 * np.abs(num_m).max())
        # the object-axes Jacobian is the world one turned back by the pose's rotation
        np.testing.assert_allclose(T[:3, :3] @ blk.pose_jacobian()[0], Jx[0], atol=1e-9)
        np.testing.assert_allclose(blk.point_jacobian()[0], np.eye(3) / sigma, atol=1e-12)


def test_noise_params_check_the_marker_fields():
    with pytest.raises(EstimationError, match="object_marker_sigma"):
        NoiseParams(object_marker_sigma=-1e-3)
    with pytest.raises(EstimationError, match="object_markers"):
        NoiseParams(object_markers="yes")  # type: ignore[arg-type]
    assert NoiseParams(sigma=7e-4).marker_sigma == 7e-4
    assert GraphParams().with_(object_marker_sigma=2e-4).noise.marker_sigma == 2e-4


# ----------------------------------------------------------------------------------------------------------------
# the batch problem against the gtsam oracle
# ----------------------------------------------------------------------------------------------------------------
def test_batch_linearization_with_markers_equals_gtsam():
    rec, tl, truth = synthetic(seed=4, rate=40.0, duration=3.0, n_grasps=2, sigma=1e-3, outliers=0.02)
    rec = with_markers(rec, truth, n=3, sigma=1e-3, unseen=0.1)
    params = GraphParams(noise=NoiseParams(sigma=1e-3, object_marker_sigma=6e-4))
    T0, shapes = initial_guess(rec, tl, params)
    assert len(shapes) == len(tl.grasps) + 1                       # the markers' set after the grasps
    rng = np.random.default_rng(4)
    T0 = T0 @ lie.se3_exp(np.r_[np.zeros((1, 6)), 1e-3 * rng.normal(size=(T0.shape[0] - 1, 6))])
    prob, _ = build_problem(rec, tl, params, init_shapes=shapes)
    assert prob.n_marker_sets == 1 and prob.is_marker().sum() == np.isfinite(rec.object_markers[..., 0]).sum()
    st = core.State(T0, np.array([shapes[g][d] for g, d in zip(prob.var_g, prob.var_d)]), np.zeros(prob.n_knot))
    graph, values, _ = build_gtsam_graph(rec, tl, params, world_T_object=st.T, shapes=shapes, gauge=False)
    lin = core.linearize(prob, st, None, prob.fg_columns())
    assert lin.cost == pytest.approx(graph.error(values), rel=1e-10)
    order = gtsam.Ordering()
    for k in [X(i) for i in range(prob.N)] + [P(g, d) for g, d in zip(prob.var_g, prob.var_d)]:
        order.push_back(k)
    Hg, eta = graph.linearize(values).hessian(order)
    H = _dense_information(prob, lin)
    g = np.r_[lin.gf.ravel(), lin.gy]
    sl = slice(6, None)  # frame 0 is clamped by the batch's gauge
    np.testing.assert_allclose(H[sl, sl], Hg[sl, sl], rtol=1e-7, atol=1e-6 * np.abs(Hg).max())
    np.testing.assert_allclose(g[sl], -eta[sl], rtol=1e-7, atol=1e-6 * np.abs(eta).max())


# ----------------------------------------------------------------------------------------------------------------
# the solve
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def demo():
    """A 4-grasp demonstration at 60 Hz with slowly varying diode errors (which chaining through the hands
    accumulates) and markers on the object with the same errors."""
    rec, tl, truth = synthetic(seed=7, rate=60.0, duration=8.0, n_grasps=4, sigma=0.4e-3, drift=0.02)
    return rec, tl, truth, with_markers(rec, truth, n=3, sigma=0.4e-3, slow=0.2e-3, seed=7, unseen=0.05)


def _solve(rec, tl, params):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return estimate_graph(rec, tl, OFFSETS, params)


def test_markers_lower_the_final_pose_error(demo):
    rec, tl, truth, recm = demo
    params = GraphParams(noise=NoiseParams(sigma=0.5e-3))
    without = _solve(rec, tl, params)
    with_ = _solve(recm, tl, params)
    rot0, pos0 = final_error(without, truth)
    rot1, pos1 = final_error(with_, truth)
    assert with_.solver.extra["n_object_marker_sightings"] > 0.9 * 3 * rec.n_frames
    # the markers tie the last frame to the first directly: the hands' drift no longer accumulates
    assert rot1 < 0.2 * rot0 and pos1 < 0.2 * pos0
    assert np.degrees(rot1) < 1.0 and pos1 < 1e-3


def test_marker_outliers_are_rejected_as_the_diodes_are(demo):
    rec, tl, truth, recm = demo
    params = GraphParams(noise=NoiseParams(sigma=0.5e-3))
    clean = _solve(recm, tl, params)
    dirty = _solve(with_markers(rec, truth, n=3, sigma=0.4e-3, slow=0.2e-3, seed=7, unseen=0.05, outliers=0.02),
                   tl, params)
    n_bad = int(0.02 * 3 * rec.n_frames)
    assert dirty.solver.extra["n_rejected"] >= 0.5 * n_bad
    rot0, pos0 = final_error(clean, truth)
    rot1, pos1 = final_error(dirty, truth)
    assert np.degrees(rot1) < np.degrees(rot0) + 0.1 and pos1 < pos0 + 0.2e-3


def test_switched_off_markers_give_the_solve_without_them(demo):
    rec, tl, truth, recm = demo
    params = GraphParams(noise=NoiseParams(sigma=0.5e-3, object_markers=False))
    off = _solve(recm, tl, params)
    plain = _solve(rec, tl, params)
    np.testing.assert_array_equal(off.world_T_object, plain.world_T_object)
    np.testing.assert_array_equal(off.covariance[-1], plain.covariance[-1])
    assert off.solver.extra["n_object_marker_sightings"] == 0
    assert len(off.solver.extra["drift_angle_at_end_rad"]) == len(tl.grasps)


def test_markers_with_the_drift_model_and_moved_world(demo):
    """The drift knots ignore the markers' set (no hand), and the world origin does not matter."""
    rec, tl, truth, recm = demo
    params = GraphParams(noise=NoiseParams(sigma=0.5e-3)).with_(drift=True)
    a = _solve(recm, tl, params)
    assert len(a.solver.extra["drift_angle_at_end_rad"]) == len(tl.grasps)
    shift = np.array([3.0, -2.0, 0.5])
    moved = dataclasses.replace(recm.with_diodes(np.asarray(recm.diodes) + shift),
                                object_markers=np.asarray(recm.object_markers) + shift)
    b = _solve(moved, tl, params)
    np.testing.assert_allclose(b.world_T_object[:, :3, :3], a.world_T_object[:, :3, :3], atol=1e-7)
    assert np.degrees(final_error(a, truth)[0]) < 1.0          # 5 degrees without the markers


def test_markers_carry_a_handover_the_gloves_leave_weak():
    rec, tl, truth = synthetic(seed=12, rate=60.0, duration=6.0, n_grasps=3)
    o, g0 = tl.overlaps[0], tl.grasps[0]
    d = np.array(rec.diodes)
    d[o.start - 12:g0.end, g0.hand, 1:8] = np.nan      # the old hand shows one diode through the handover
    weak = rec.with_diodes(d)
    with pytest.raises(EstimationError, match="weak handover from grasp 0"):
        estimate_graph(weak, tl, OFFSETS)
    recm = with_markers(weak, truth, n=3, sigma=0.5e-3)
    with pytest.raises(EstimationError, match="weak handover from grasp 0"):
        estimate_graph(recm, tl, OFFSETS, GraphParams().with_(object_markers=False))
    with warnings.catch_warnings():
        warnings.simplefilter("error", category=UserWarning)           # no weak-handover or row warning either
        model = estimate_graph(recm, tl, OFFSETS)
    assert len(model.grasps) == 3
    assert np.degrees(final_error(model, truth)[0]) < 0.5


def test_svd_uses_the_markers_behind_its_switch(demo):
    rec, tl, truth, recm = demo
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = estimate_svd(rec, tl, OFFSETS)
        on = estimate_svd(recm, tl, OFFSETS)
        off = estimate_svd(recm, tl, OFFSETS, SVDParams(object_markers=False))
    np.testing.assert_array_equal(off.world_T_object, plain.world_T_object)
    assert any("object markers" in n for n in on.solver.extra["notes"])
    rot0, pos0 = final_error(plain, truth)
    rot1, pos1 = final_error(on, truth)
    assert rot1 < 0.5 * rot0 and pos1 < pos0


def test_live_estimator_says_it_leaves_the_markers_out():
    from dualgrasp_fg.estimate.live import estimate_live

    rec, tl, truth = synthetic(seed=4, rate=40.0, duration=3.0, n_grasps=2, sigma=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = estimate_live(rec, OFFSETS, timeline=tl)
        model = estimate_live(with_markers(rec, truth, n=3, sigma=1e-3), OFFSETS, timeline=tl)
    assert any("object markers are not used by the live estimator" in p for p in model.meta["problems"])
    assert not any("object markers" in p for p in plain.meta["problems"])
    np.testing.assert_array_equal(model.world_T_object, plain.world_T_object)


def test_reconstruct_command_leaves_the_markers_out_when_told(tmp_path):
    import json

    from dualgrasp_fg.cli import main
    from dualgrasp_fg.io import save_recording
    from dualgrasp_fg.timeline_file import write_grasps

    rec, tl, truth = synthetic(seed=4, rate=40.0, duration=3.0, n_grasps=2, sigma=1e-3)
    src = tmp_path / "rec.h5"
    recm = with_markers(rec, truth, n=3, sigma=1e-3)
    save_recording(recm, src)
    grasps = write_grasps(tl, tmp_path / "GRASPS.csv")
    counts = {}
    for method in ("graph", "svd"):
        for flag in ([], ["--no-object-markers"]):
            out = tmp_path / f"{method}{len(flag)}.json"
            argv = ["reconstruct", str(src), "--method", method, "--out", str(out), "--grasps", str(grasps),
                    "--quiet", *flag]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                assert main(argv) == 0
            solver = json.loads(out.read_text())["solver"]
            counts[method, bool(flag)] = (solver.get("n_object_marker_sightings"),
                                          any("object markers" in n for n in solver.get("notes", [])))
    assert counts["graph", False][0] == np.isfinite(recm.object_markers[..., 0]).sum()
    assert counts["graph", True][0] == 0
    assert counts["svd", False][1] and not counts["svd", True][1]


def test_a_marker_that_slides_on_the_object_is_named():
    from drivers.sim import simulate
    from dualgrasp_fg.pipeline import reconstruct

    rec = simulate("bottle", seed=21, rate=60.0, grasps=4, object_markers=3)
    m = np.array(rec.object_markers)
    m[:, 2, 0] += 0.005 * np.sin(2 * np.pi * 0.3 * rec.t)  # OBJ3 slides by 5 mm: a soft object
    for r, expect in ((rec, False), (dataclasses.replace(rec, object_markers=m), True)):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            reconstruct(r, method="graph", features=False)
        named = [str(x.message) for x in w if "object marker OBJ3" in str(x.message)]
        assert bool(named) == expect, named
        assert not any("object marker OBJ1" in str(x.message) or "object marker OBJ2" in str(x.message) for x in w)
