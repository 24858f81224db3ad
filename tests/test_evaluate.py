"""evaluate: the truth re-expressed in the model's object frame, and every CONTRACT metric.

The scenes here are built by hand (no simulator, no estimator): a model made from the truth must score
exactly zero, and a model perturbed by a known pose must score exactly that perturbation.
"""

import dataclasses
import json

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import dualgrasp_fg as dg
from dualgrasp_fg.errors import EvaluationError
from dualgrasp_fg.evaluate import (
    METRIC_KEYS,
    evaluate,
    match_grasps,
    metrics_table,
    nees_interval,
    rotation_angle_deg,
    truth_in_object_frame,
)
from dualgrasp_fg.model import GOBB, Body, GraspEstimate, ObjectModel, load_model, save_model


def _pose(rng, rot_scale=1.0, trans_scale=0.3):
    xi = np.r_[rot_scale * rng.standard_normal(3), trans_scale * rng.standard_normal(3)]
    return gtsam.Pose3.Expmap(xi).matrix()


def scene(seed=0, T=120, world=None):
    """A hand-made Recording with GroundTruth: three grasps (L, R, L) with overlaps, on two parts.

    ``world`` (4x4) moves the whole world by one rigid transform.
    """
    rng = np.random.default_rng(seed)
    G = np.eye(4) if world is None else world
    base = _pose(rng, 0.5, 0.0)
    base[:3, 3] = [0.4, 0.1, 1.0]
    W = np.empty((T, 4, 4))
    for i in range(T):  # smooth motion of the body
        s = i / T
        W[i] = G @ base @ gtsam.Pose3.Expmap(np.r_[0.8 * s, -0.5 * s, 0.3 * s, 0.2 * s, 0.1 * s, -0.15 * s]).matrix()
    spans = [(0, 10, 50), (1, 40, 90), (0, 80, 115)]
    parts = ["handle", "core", "handle"]
    grasps = []
    for (hand, s, e), part in zip(spans, parts):
        contacts = 0.05 * rng.standard_normal((5, 3))
        fingers = (True, True, True, True, bool(rng.random() < 0.5))
        contacts[~np.array(fingers)] = np.nan
        grasps.append(dg.TrueGrasp(hand=hand, start=s, end=e, fingers=fingers, part=part,
                                   contacts_object=contacts, diodes_object=0.08 * rng.standard_normal((9, 3))))
    contact = np.zeros((T, 2, 5), bool)
    for g in grasps:
        contact[g.start:g.end, g.hand] = g.fingers
    truth = dg.GroundTruth(
        world_T_object=W, world_T_hand=np.broadcast_to(np.eye(4), (T, 2, 4, 4)),
        hand_diodes=np.zeros((T, 2, 9, 3)), contact=contact, grasps=tuple(grasps),
        diode_offsets=np.full((2, 5), 0.011), object_name="handmade", part_names=("handle", "core"),
    )
    diodes = np.full((T, 2, 9, 3), np.nan)
    for g in grasps:  # the diodes of the grasping hand, rigid with the body
        for i in range(g.start, g.end):
            diodes[i, g.hand] = (W[i, :3, :3] @ g.diodes_object.T).T + W[i, :3, 3]
    t = np.arange(T) / 100.0
    return dg.Recording(t=t, diodes=diodes, fsr=np.zeros((T, 2, 5)), truth=truth, meta={"source": "handmade"})


def model_from_truth(rec, method="graph", perturb=None, cov=None, contact_shift=None, frame_shift=0):
    """The model a perfect estimator would give (object frame = world at the first held frame).

    ``perturb`` (4x4) is applied in the body frame of every pose: ``world_T_object_est = truth @ perturb``.
    """
    truth = rec.truth
    frames = np.arange(truth.grasps[0].start, truth.grasps[-1].end)
    t0 = int(frames[0])
    W = truth_in_object_frame(truth, t0)[frames]
    if perturb is not None:
        W = W @ perturb
    obj_T_body = truth.world_T_object[t0]
    grasps = []
    for k, g in enumerate(truth.grasps):
        c = (obj_T_body[:3, :3] @ g.contacts_object.T).T + obj_T_body[:3, 3]
        if contact_shift is not None:
            c = c + contact_shift
        fingers = tuple(f for f, on in zip(dg.FINGERS, g.fingers) if on)
        s, e = g.start + frame_shift, g.end + frame_shift
        grasps.append(GraspEstimate(id=k, hand=g.hand, start=s, end=e, t_start=rec.t[s], t_end=rec.t[e - 1],
                                    fingers=fingers, diodes_object=np.full((9, 3), np.nan), contacts=c))
    covariance = None if cov is None else np.broadcast_to(cov, (len(frames), 6, 6))
    return ObjectModel(method=method, frames=frames, t=rec.t[frames], world_T_object=W, covariance=covariance,
                       grasps=tuple(grasps))


def test_truth_is_identity_at_t0_and_maps_body_points_consistently():
    rec = scene()
    truth = rec.truth
    t0 = 10
    W = truth_in_object_frame(truth, t0)
    np.testing.assert_allclose(W[t0], np.eye(4), atol=1e-12)
    p_body = np.array([0.01, -0.02, 0.03])
    p_obj = truth.world_T_object[t0, :3, :3] @ p_body + truth.world_T_object[t0, :3, 3]
    for t in (0, 37, 119):
        world_a = W[t, :3, :3] @ p_obj + W[t, :3, 3]
        world_b = truth.world_T_object[t, :3, :3] @ p_body + truth.world_T_object[t, :3, 3]
        np.testing.assert_allclose(world_a, world_b, atol=1e-12)


def test_model_from_truth_scores_zero():
    rec = scene()
    m = evaluate(model_from_truth(rec, cov=np.eye(6) * 1e-4), rec)
    assert set(METRIC_KEYS) <= set(m)
    for k in ("final_position_error_m", "trajectory_rmse_position_m", "contact_rmse_m"):
        assert m[k] == pytest.approx(0.0, abs=1e-12), k
    for k in ("final_rotation_error_deg", "trajectory_rmse_rotation_deg"):
        assert m[k] == pytest.approx(0.0, abs=1e-6), k
    assert m["final_pose_nees"] == pytest.approx(0.0, abs=1e-12)
    assert m["method"] == "graph"
    json.dumps(m)  # one JSON object


def test_perturbation_gives_exactly_the_perturbation():
    rng = np.random.default_rng(3)
    rec = scene(seed=1)
    truth = rec.truth
    # translation only: the position error is its length, the rotation error 0
    D = np.eye(4)
    D[:3, 3] = [0.003, -0.004, 0.0]
    m = evaluate(model_from_truth(rec, perturb=D), rec)
    assert m["final_position_error_m"] == pytest.approx(0.005, rel=1e-9)
    assert m["trajectory_rmse_position_m"] == pytest.approx(0.005, rel=1e-9)
    assert m["final_rotation_error_deg"] == pytest.approx(0.0, abs=1e-6)
    # a general body-frame perturbation: rotation error = its angle, position error at the contact centroid
    xi = np.r_[0.02 * rng.standard_normal(3), 0.004 * rng.standard_normal(3)]
    D = gtsam.Pose3.Expmap(xi).matrix()
    m = evaluate(model_from_truth(rec, perturb=D), rec)
    assert m["final_rotation_error_deg"] == pytest.approx(np.degrees(np.linalg.norm(xi[:3])), rel=1e-7)
    assert m["trajectory_rmse_rotation_deg"] == pytest.approx(np.degrees(np.linalg.norm(xi[:3])), rel=1e-7)
    pts = np.concatenate([g.contacts_object[np.array(g.fingers)] for g in truth.grasps])
    t0 = truth.grasps[0].start
    c_obj = truth.world_T_object[t0, :3, :3] @ pts.mean(0) + truth.world_T_object[t0, :3, 3]
    expected = np.linalg.norm(D[:3, :3] @ c_obj + D[:3, 3] - c_obj)  # same at every frame: R_true is an isometry
    assert m["final_position_error_m"] == pytest.approx(expected, rel=1e-9)
    assert m["trajectory_rmse_position_m"] == pytest.approx(expected, rel=1e-9)


def test_position_error_is_taken_at_the_object_not_the_world_origin():
    """A rotation about the contact centroid moves the centroid by nothing, wherever the world origin is."""
    rec = scene(seed=2)
    truth = rec.truth
    t0 = truth.grasps[0].start
    pts = np.concatenate([g.contacts_object[np.array(g.fingers)] for g in truth.grasps])
    c = truth.world_T_object[t0, :3, :3] @ pts.mean(0) + truth.world_T_object[t0, :3, 3]
    R = gtsam.Rot3.Expmap(np.array([0.0, 0.0, 0.05])).matrix()
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = c - R @ c  # rotation about c (in the object frame)
    m = evaluate(model_from_truth(rec, perturb=D), rec)
    assert m["final_position_error_m"] == pytest.approx(0.0, abs=1e-12)
    assert m["final_rotation_error_deg"] == pytest.approx(np.degrees(0.05), rel=1e-9)


def test_nees_is_the_mahalanobis_norm_of_the_tangent_error():
    rec = scene(seed=4)
    xi = np.array([0.01, -0.02, 0.005, 0.002, 0.001, -0.003])  # (rotation, translation)
    sig = np.array([0.01, 0.01, 0.02, 0.001, 0.002, 0.002])
    P = np.diag(sig**2)
    # T_est = T_true Exp(-xi)  =>  Log(T_est^-1 T_true) = xi
    D = gtsam.Pose3.Expmap(-xi).matrix()
    m = evaluate(model_from_truth(rec, perturb=D, cov=P), rec)
    assert m["final_pose_nees"] == pytest.approx(float(np.sum((xi / sig) ** 2)), rel=1e-9)
    # tangent order matters: swapping rotation and translation sigmas changes the value
    P_swapped = np.diag(np.r_[sig[3:], sig[:3]] ** 2)
    m2 = evaluate(model_from_truth(rec, perturb=D, cov=P_swapped), rec)
    assert abs(m2["final_pose_nees"] - m["final_pose_nees"]) > 1.0
    # no covariance (e.g. the SVD baseline): None
    assert evaluate(model_from_truth(rec, perturb=D), rec)["final_pose_nees"] is None


def test_contact_rmse_is_the_shift_and_grasps_match_through_frame_offsets():
    rec = scene(seed=5)
    d = np.array([0.001, 0.002, -0.002])
    model = model_from_truth(rec, contact_shift=d, frame_shift=3)
    assert match_grasps(model, rec) == {0: 0, 1: 1, 2: 2}
    m = evaluate(model, rec)
    assert m["contact_rmse_m"] == pytest.approx(np.linalg.norm(d), rel=1e-9)


def test_match_grasps_respects_hands_and_is_one_to_one():
    rec = scene(seed=6)
    model = model_from_truth(rec)
    g = list(model.grasps)
    g[1] = dataclasses.replace(g[1], hand=0)  # a left grasp where only a right one was: overlaps grasp 0 and 2
    g.append(dataclasses.replace(g[0], id=3))  # a duplicate of grasp 0
    model = dataclasses.replace(model, grasps=tuple(g))
    matches = match_grasps(model, rec)
    assert sorted(matches.values()) == sorted(set(matches.values()))  # one-to-one
    assert 1 not in matches.values()  # no left estimate is matched to the right true grasp


def _rigid(rng):
    return _pose(rng, 1.0, 0.5)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000))
def test_moving_the_whole_world_changes_no_metric(seed):
    """The metrics are a property of the object, not of where the world origin lies."""
    rng = np.random.default_rng(seed)
    G = _rigid(rng)
    xi = np.r_[0.03 * rng.standard_normal(3), 0.005 * rng.standard_normal(3)]
    D = gtsam.Pose3.Expmap(xi).matrix()
    a = scene(seed=seed % 7)
    b = scene(seed=seed % 7, world=G)
    # the same estimate in both worlds: the object frame is the world at t0, so it moves with the world
    ma = model_from_truth(a, perturb=D, cov=np.eye(6) * 1e-4)
    mb_truth = model_from_truth(b)
    W = np.array([G @ Wa @ np.linalg.inv(G) for Wa in ma.world_T_object])
    grasps = tuple(dataclasses.replace(ga, contacts=(G[:3, :3] @ ga.contacts.T).T + G[:3, 3]) for ga in ma.grasps)
    mb = dataclasses.replace(mb_truth, world_T_object=W, grasps=grasps, covariance=None)
    ra, rb = evaluate(ma, a), evaluate(mb, b)
    for k in ("final_position_error_m", "trajectory_rmse_position_m", "contact_rmse_m"):
        assert rb[k] == pytest.approx(ra[k], rel=1e-6, abs=1e-12), k
    for k in ("final_rotation_error_deg", "trajectory_rmse_rotation_deg"):
        assert rb[k] == pytest.approx(ra[k], rel=1e-6, abs=1e-9), k


def test_rotation_angle_is_accurate_near_zero_and_pi():
    for a in (1e-9, 1e-4, 0.5, np.pi - 1e-6):
        R = gtsam.Rot3.Expmap(np.array([a, 0.0, 0.0])).matrix()
        assert rotation_angle_deg(np.eye(3), R) == pytest.approx(np.degrees(a), rel=1e-6)


def test_features_metrics_use_bodies_and_gobbs():
    rec = scene(seed=7)
    model = model_from_truth(rec)
    # two bodies matching the true parts (grasps 0 and 2 on the handle, 1 on the core)
    big = GOBB(center=np.zeros(3), axes=np.eye(3), extents=np.full(3, 10.0))
    tiny = GOBB(center=np.full(3, 5.0), axes=np.eye(3), extents=np.full(3, 1e-3))
    g = list(model.grasps)
    g[0] = dataclasses.replace(g[0], body=0, gobb=big)
    g[2] = dataclasses.replace(g[2], body=0, gobb=tiny)
    g[1] = dataclasses.replace(g[1], body=1, gobb=big)
    model = dataclasses.replace(model, grasps=tuple(g), bodies=(Body(0, (0, 2)), Body(1, (1,))))
    m = evaluate(model, rec)
    # body 0: one box holds all its true points, the other none -> 0.5; body 1: 1.0; mean over bodies 0.75
    assert m["gobb_containment"] == pytest.approx(0.75)
    assert m["clustering_ari"] == pytest.approx(1.0)
    # one body for everything: the parts are split, the ARI drops to 0
    g = [dataclasses.replace(x, body=0) for x in model.grasps]
    one = dataclasses.replace(model, grasps=tuple(g), bodies=(Body(0, (0, 1, 2)),))
    assert evaluate(one, rec)["clustering_ari"] == pytest.approx(0.0)
    assert evaluate(model_from_truth(rec), rec)["clustering_ari"] is None  # no features, no ARI


def test_model_json_round_trip_evaluates_the_same(tmp_path):
    rec = scene(seed=8)
    D = gtsam.Pose3.Expmap(np.array([0.01, 0, 0, 0.001, 0, 0])).matrix()
    model = model_from_truth(rec, perturb=D, cov=np.eye(6) * 1e-4)
    back = load_model(save_model(model, tmp_path / "m.json"))
    a, b = evaluate(model, rec), evaluate(back, rec)
    for k in METRIC_KEYS:
        if a[k] is None:
            assert b[k] is None
        elif k != "seconds":
            assert b[k] == pytest.approx(a[k], rel=1e-9, abs=1e-12), k


def test_errors_name_the_problem():
    rec = scene()
    model = model_from_truth(rec)
    no_truth = dataclasses.replace(rec, truth=None)
    with pytest.raises(EvaluationError, match="no ground truth"):
        evaluate(model, no_truth)
    short = dg.Recording(t=rec.t[:60], diodes=rec.diodes[:60], fsr=None, meta={"source": "short.h5"})
    with pytest.raises(EvaluationError, match="no ground truth"):
        evaluate(model, short)
    late = dataclasses.replace(model, frames=model.frames + 100)
    with pytest.raises(EvaluationError, match="refers to frames 110..214 but the recording has 120 frames"):
        evaluate(late, rec)
    shifted = dataclasses.replace(model, t=model.t + 0.5)
    with pytest.raises(EvaluationError, match="evaluate the model against the recording it was made from"):
        evaluate(shifted, rec)


def test_nees_interval_brackets_the_mean_and_shrinks():
    lo50, hi50 = nees_interval(50)
    lo500, hi500 = nees_interval(500)
    assert lo50 < 6.0 < hi50 and lo500 < 6.0 < hi500
    assert hi500 - lo500 < hi50 - lo50
    # the coverage of the interval on honest samples is about 95 %
    rng = np.random.default_rng(0)
    means = rng.chisquare(6, size=(2000, 50)).mean(axis=1)
    cover = np.mean((means > lo50) & (means < hi50))
    assert 0.93 < cover < 0.97


def test_metrics_table_lists_every_metric_and_method():
    rec = scene()
    a = evaluate(model_from_truth(rec, method="svd"), rec)
    b = evaluate(model_from_truth(rec, method="graph", cov=np.eye(6)), rec)
    txt = metrics_table({"svd": a, "graph": b})
    lines = txt.splitlines()
    assert lines[0].split()[-2:] == ["svd", "graph"]
    assert len(lines) == 2 + len(METRIC_KEYS)
    assert "final position error [mm]" in txt


def test_a_simulated_noise_free_reconstruction_scores_near_zero_with_every_front_end_metric():
    import drivers.sim as sim
    from dualgrasp_fg.pipeline import reconstruct

    rec = sim.simulate("drill", seed=1, rate=25.0, grasps=6, noise="noise-free")
    r = reconstruct(rec, "svd")
    m = evaluate(r.model, rec, timeline=r.timeline, calibration_offsets=r.offsets)
    assert m["final_position_error_m"] < 1e-6 and m["final_rotation_error_deg"] < 1e-4
    assert m["trajectory_rmse_position_m"] < 1e-6
    assert m["contact_f1"] == pytest.approx(1.0)
    assert m["grasp_boundary_error_s"] == pytest.approx(0.0, abs=1e-9)
    assert m["calibration_offset_error_m"] < 1e-6
    assert m["clustering_ari"] is not None and m["gobb_containment"] is not None
    assert m["seconds"] > 0
    assert set(METRIC_KEYS) <= set(m)
