"""The SVD baseline (the paper, Section III): exactness on noise-free data, occlusions, the object frame,
world-frame equivariance, filled samples, parameters and errors. Hand-built scenes (two rigid hands moving
with an object) plus, where the simulator is installed, simulated recordings."""

import dataclasses
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dualgrasp_fg import Recording
from dualgrasp_fg.calibration import DEFAULT_OFFSETS, contact_points
from dualgrasp_fg.errors import EstimationError
from dualgrasp_fg.estimate.svd import SVDParams, SVDWarning, estimate_svd
from dualgrasp_fg.geometry import inverse_pose, make_pose, pose_distance, transform_points
from dualgrasp_fg.layout import RIGID_ROLES
from dualgrasp_fg.model import load_model, save_model
from dualgrasp_fg.timeline import HandGrasp, Timeline, TwoHandState

GRASPS = ((0, 20, 120), (1, 100, 220), (0, 200, 320), (1, 300, 380))
FINGERS4 = ("thumb", "index", "middle", "ring")


def make_timeline(T, t, grasps, fingers=FINGERS4):
    hg = tuple(HandGrasp(i, h, s, e, fingers) for i, (h, s, e) in enumerate(grasps))
    ov = tuple(TwoHandState(i, i, i + 1, max(hg[i].start, hg[i + 1].start), min(hg[i].end, hg[i + 1].end))
               for i in range(len(hg) - 1))
    contacts = np.zeros((T, 2, 5), bool)
    for g in hg:
        contacts[g.start:g.end, g.hand] = g.finger_mask
    held = np.zeros(T, bool)
    held[hg[0].start:hg[-1].end] = True
    return Timeline(hg, ov, contacts, held, np.array(t))


def scene(seed=0, T=400, grasps=GRASPS, noise=0.0, p_hide=0.0, rate=100.0, still=None):
    """Two hands whose 8 rigid diodes move rigidly with an object while they grasp it; the object rotates and
    translates the whole time (handovers included) except in the frames ``still = (a, b)``, if given; the
    wrist diode wobbles. Returns the recording, its
    timeline, the true ``world_T_object`` in the model's convention (identity at the first held frame) and
    each grasp's true diodes in that object frame."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) / rate
    w = 2 * np.pi / (T / rate)
    rv = np.stack([0.8 * np.sin(w * t), 0.5 * np.sin(2 * w * t + 1), 1.2 * np.sin(0.5 * w * t + 2)], -1)
    pos = np.stack([0.3 + 0.2 * np.sin(w * t), 0.1 * np.cos(w * t), 1.0 + 0.15 * np.sin(2 * w * t)], -1)
    world_T_body = make_pose(Rotation.from_rotvec(rv).as_matrix(), pos)
    if still is not None:
        world_T_body[still[0]:still[1]] = world_T_body[still[0]]
    diodes = np.empty((T, 2, 9, 3))
    for h in range(2):  # a free hand: somewhere else, moving
        diodes[:, h] = (np.array([0.0, -0.5 if h == 0 else 0.5, 0.9]) + 0.05 * rng.standard_normal((1, 9, 3))
                        + 0.05 * np.sin(3 * t)[:, None, None])
    body_diodes = []
    for h, s, e in grasps:
        d = 0.04 * rng.standard_normal((9, 3)) + 0.05 * rng.standard_normal(3)
        world = transform_points(world_T_body[s:e], np.broadcast_to(d, (e - s, 9, 3))).copy()
        world[:, 8] += 0.01 * np.sin(5 * t[s:e])[:, None]  # the wrist is not rigid
        diodes[s:e, h] = world
        body_diodes.append(d)
    if noise:
        diodes = diodes + noise * rng.standard_normal(diodes.shape)
    if p_hide:
        diodes[rng.random((T, 2, 9)) < p_hide] = np.nan
    rec = Recording(t=t, diodes=diodes, fsr=None, meta={"source": "scene"})
    s0 = grasps[0][1]
    truth = world_T_body @ inverse_pose(world_T_body[s0])
    dobj = [transform_points(world_T_body[s0], d) for d in body_diodes]
    return rec, make_timeline(T, t, grasps), truth, dobj


def test_noise_free_scene_is_exact_everywhere():
    rec, tl, truth, dobj = scene()
    model = estimate_svd(rec, tl, DEFAULT_OFFSETS)
    assert model.method == "svd" and model.covariance is None
    np.testing.assert_array_equal(model.frames, np.arange(20, 380))
    np.testing.assert_array_equal(model.t, rec.t[20:380])
    np.testing.assert_array_equal(model.world_T_object[0], np.eye(4))
    dt, dr = pose_distance(model.world_T_object, truth[model.frames])
    assert dt.max() < 1e-9 and dr.max() < 1e-9
    assert len(model.grasps) == 4
    for g, d, (h, s, e) in zip(model.grasps, dobj, GRASPS):
        assert (g.hand, g.start, g.end) == (h, s, e) and g.fingers == FINGERS4
        assert g.t_start == rec.t[s] and g.t_end == rec.t[e - 1]
        np.testing.assert_allclose(g.diodes_object[list(RIGID_ROLES)], d[list(RIGID_ROLES)], atol=1e-9)
        # the wrist row is its mean over the grasp: within the 1 cm wobble of the true one
        assert np.linalg.norm(g.diodes_object[8] - d[8]) < 0.02
        expected = contact_points(d[:5], np.array([True] * 4 + [False]), DEFAULT_OFFSETS[h])
        np.testing.assert_allclose(g.contacts, expected, atol=1e-9)
        assert np.isnan(g.contacts[4]).all()
    ex = model.solver.extra
    assert ex["carried_frames"] == 0 and ex["anchor_frame"] == 20
    assert all(o.start <= f < o.end for f, o in zip(ex["key_frames"], tl.overlaps))
    assert [len(f) for f in ex["intermediate_frames"]] == [3, 3, 3]
    assert model.solver.final_error < 1e-20 and model.solver.seconds > 0


@pytest.mark.parametrize("k, m", [(1, 0), (3, 1), (8, 6), (50, 200)])
def test_k_and_m_are_used_as_documented_and_stay_exact(k, m):
    rec, tl, truth, _ = scene(seed=1)
    model = estimate_svd(rec, tl, DEFAULT_OFFSETS, SVDParams(k=k, m=m))
    dt, dr = pose_distance(model.world_T_object, truth[model.frames])
    assert dt.max() < 1e-9 and dr.max() < 1e-9
    ex = model.solver.extra
    for key_cfgs, o in zip(ex["key_configurations"], tl.overlaps):
        for frames in key_cfgs.values():
            assert len(frames) == min(k, o.end - o.start)
            assert all(o.start <= f < o.end for f in frames)
    for used, lo, hi in zip(ex["intermediate_frames"], [20] + [o.end for o in tl.overlaps[:-1]],
                            [o.start for o in tl.overlaps]):
        assert len(used) == min(m, hi - lo - (1 if lo == 20 else 0))
        assert all(lo <= f < hi for f in used)


def test_occlusions_exact_where_fittable_and_carried_elsewhere():
    rec, tl, truth, dobj = scene(seed=2, p_hide=0.5)
    model = estimate_svd(rec, tl, DEFAULT_OFFSETS, SVDParams(min_spread=0.0))  # count diodes only
    ex = model.solver.extra
    carried = np.zeros(len(model.frames), bool)
    for a, b in ex["carried_ranges"]:
        carried[a - 20:b - 20] = True
    assert ex["carried_frames"] == carried.sum() > 0  # p_hide=0.5 leaves some frames with < 3 diodes
    dt, dr = pose_distance(model.world_T_object, truth[model.frames])
    assert dt[~carried].max() < 1e-9 and dr[~carried].max() < 1e-9
    # a carried frame has the pose of the frame before it; a frame is carried exactly when its holding hand
    # shares fewer than 3 visible diodes with both key configurations it can be fitted onto (the preceding and
    # the following one)
    vis = np.isfinite(rec.diodes[..., 0])[:, :, list(RIGID_ROLES)]
    bounds = [20] + [o.start for o in tl.overlaps] + [380]
    expect = np.zeros_like(carried)
    for seg in range(len(bounds) - 1):
        hand = ("left", "right")[tl.grasps[seg].hand]
        before = [ex["anchor_frame"]] if seg == 0 else ex["key_configurations"][seg - 1][hand]
        after = ex["key_configurations"][seg][hand] if seg < len(tl.overlaps) else []
        key_vis = [vis[k, tl.grasps[seg].hand].any(axis=0) for k in (before, after) if k]
        for f in range(bounds[seg], bounds[seg + 1]):
            expect[f - 20] = all((vis[f, tl.grasps[seg].hand] & kv).sum() < 3 for kv in key_vis)
    np.testing.assert_array_equal(carried, expect)
    assert ex["frames_fitted_to_following_key"] > 0
    for i in np.flatnonzero(carried):
        if i > 0:
            np.testing.assert_array_equal(model.world_T_object[i], model.world_T_object[i - 1])
    for g, d in zip(model.grasps, dobj):
        seen = np.isfinite(g.diodes_object[:8, 0])
        np.testing.assert_allclose(g.diodes_object[:8][seen], d[:8][seen], atol=1e-9)


def test_anchor_after_hidden_first_frames():
    rec, tl, truth, _ = scene(seed=3)
    d = np.array(rec.diodes)
    d[20:25, 0] = np.nan  # grasp 0's hand unseen in its first 5 frames
    rec = dataclasses.replace(rec, diodes=d)
    model = estimate_svd(rec, tl, DEFAULT_OFFSETS)
    ex = model.solver.extra
    assert ex["anchor_frame"] == 25 and ex["carried_ranges"][0] == [20, 25]
    assert any("anchor at frame 25" in n for n in ex["notes"])
    np.testing.assert_array_equal(model.world_T_object[:5], np.tile(np.eye(4), (5, 1, 1)))
    # the object frame is then the world frame at frame 25: poses relative to it are exact
    rel = model.world_T_object @ inverse_pose(model.world_T_object[5])
    true_rel = truth[model.frames] @ inverse_pose(truth[25])
    dt, dr = pose_distance(rel[5:], true_rel[5:])
    assert dt.max() < 1e-9 and dr.max() < 1e-9


def test_moving_the_world_moves_the_model_with_it():
    """With noise and occlusions: in another world frame G, every pose is G P G^-1 and every object-frame point
    G p (the object frame is the world frame at the first held frame). Nothing depends on the world origin."""
    rec, tl, _, _ = scene(seed=4, noise=1e-3, p_hide=0.2)
    G = make_pose(Rotation.from_rotvec([0.3, -1.1, 2.0]).as_matrix(), [3.0, -2.0, 0.5])
    moved = dataclasses.replace(rec, diodes=transform_points(G, rec.diodes.reshape(-1, 3)).reshape(rec.diodes.shape))
    a = estimate_svd(rec, tl, DEFAULT_OFFSETS)
    b = estimate_svd(moved, tl, DEFAULT_OFFSETS)
    np.testing.assert_allclose(b.world_T_object, G @ a.world_T_object @ inverse_pose(G), atol=1e-9)
    for ga, gb in zip(a.grasps, b.grasps):
        np.testing.assert_allclose(gb.diodes_object, transform_points(G, ga.diodes_object), atol=1e-9)
        np.testing.assert_allclose(gb.contacts, transform_points(G, ga.contacts), atol=1e-9)
    assert a.solver.extra["key_frames"] == b.solver.extra["key_frames"]


def test_noisy_scene_is_close_and_deterministic():
    rec, tl, truth, dobj = scene(seed=5, noise=5e-4, p_hide=0.1)
    a = estimate_svd(rec, tl, DEFAULT_OFFSETS)
    b = estimate_svd(rec, tl, DEFAULT_OFFSETS)
    np.testing.assert_array_equal(a.world_T_object, b.world_T_object)
    c = np.mean([d[:5] for d in dobj], axis=(0, 1))  # the object's contact centroid (the metric's point)
    err = np.linalg.norm(transform_points(a.world_T_object, c[None]) - transform_points(truth[a.frames], c[None]), axis=-1)[:, 0]
    _, dr = pose_distance(a.world_T_object, truth[a.frames])
    # 0.5 mm noise on a hand ~4 cm across, four chained handovers: millimetres and a degree or two
    assert err.max() < 0.01 and np.degrees(dr.max()) < 3.0
    assert err.max() > 1e-5  # it is noisy, not secretly exact
    ka = estimate_svd(rec, tl, DEFAULT_OFFSETS, SVDParams(rotation_mean="karcher"))
    dt, dr = pose_distance(ka.world_T_object, a.world_T_object)
    assert np.degrees(dr.max()) < 0.05


def test_filled_samples_are_ignored_unless_asked():
    rec, tl, truth, _ = scene(seed=6)
    d = np.array(rec.diodes)
    filled = np.zeros((rec.n_frames, 2, 9), bool)
    # corrupt one diode of each hand across a whole two-hand state and mark it as filled in
    o = tl.overlaps[1]
    d[o.start:o.end, :, 2] += 0.05
    filled[o.start:o.end, :, 2] = True
    bad = dataclasses.replace(rec, diodes=d)
    model = estimate_svd(bad, tl, DEFAULT_OFFSETS, filled=filled)
    assert model.solver.extra["filled_samples_ignored"] == filled.sum()
    assert model.meta["uses_filled_samples"] is False
    dt, dr = pose_distance(model.world_T_object, truth[model.frames])
    assert dt.max() < 1e-9 and dr.max() < 1e-9
    used = estimate_svd(bad, tl, DEFAULT_OFFSETS, SVDParams(use_filled=True), filled=filled)
    dt, _ = pose_distance(used.world_T_object, truth[used.frames])
    assert dt.max() > 1e-4


def test_single_grasp_recording():
    rec, _, truth, dobj = scene(seed=7, grasps=((1, 10, 200),))
    tl = make_timeline(rec.n_frames, rec.t, ((1, 10, 200),))
    model = estimate_svd(rec, tl, DEFAULT_OFFSETS)
    dt, dr = pose_distance(model.world_T_object, truth[model.frames])
    assert dt.max() < 1e-9 and dr.max() < 1e-9
    np.testing.assert_allclose(model.grasps[0].diodes_object[:8], dobj[0][:8], atol=1e-9)


def test_hand_hidden_through_a_handover_uses_the_nearest_frame_of_its_grasp():
    """A hand that never shows three diodes in a two-hand state is referenced at the nearest fittable frame of its
    grasp, the other hand at its frame closest to that one, the object taken as still in between (noted): exact
    when the object is still there."""
    rec, tl, truth, _ = scene(seed=8, still=(195, 230))
    d = np.array(rec.diodes)
    o = tl.overlaps[1]  # frames 200..219, grasps 1 (right) and 2 (left)
    d[o.start:o.end, 0, 1:] = np.nan  # the left hand shows only one diode throughout two-hand state 1
    model = estimate_svd(dataclasses.replace(rec, diodes=d), tl, DEFAULT_OFFSETS)
    ex = model.solver.extra
    assert ex["key_reference_frames"][1]["left"] == 220
    assert ex["key_reference_frames"][1]["right"] == 219  # as close as it can be to the left one
    assert any("two-hand state 1" in n and "taken as still" in n for n in ex["notes"])
    dt, dr = pose_distance(model.world_T_object, truth[model.frames])
    visible = ~np.isin(model.frames, np.arange(o.start, o.end))  # the left hand's frames there are carried
    assert dt[visible].max() < 1e-9 and dr[visible].max() < 1e-9
    # while the object moves, the stillness assumption costs accuracy but the chain holds
    rec, tl, truth, _ = scene(seed=8)
    d = np.array(rec.diodes)
    d[o.start:o.end, 0, 1:] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error", SVDWarning)  # references one frame apart: no stillness worth a warning
        model = estimate_svd(dataclasses.replace(rec, diodes=d), tl, DEFAULT_OFFSETS)
    dt, dr = pose_distance(model.world_T_object, truth[model.frames])
    assert 1e-6 < dr[-1] < 0.2
    # hidden 0.2 s beyond the two-hand state: the assumed stillness is warned about, with its length
    d[o.start:o.end + 20, 0, 1:] = np.nan
    with pytest.warns(SVDWarning, match=r"two-hand state 1 .*takes the object as still for 0\.2\d\d s"):
        estimate_svd(dataclasses.replace(rec, diodes=d), tl, DEFAULT_OFFSETS)


def test_hand_hidden_through_its_whole_grasp_is_a_clear_error():
    rec, tl, _, _ = scene(seed=8)
    d = np.array(rec.diodes)
    g = tl.grasps[2]
    d[g.start:g.end, 0, 1:] = np.nan
    with pytest.raises(EstimationError, match=r"two-hand state 1 .*left hand of grasp 2 .*never shows three .*whole grasp"):
        estimate_svd(dataclasses.replace(rec, diodes=d), tl, DEFAULT_OFFSETS)


def _disjoint_key_sets(rec, tl, gap=False):
    """Grasp 1's right hand shows diodes 4-7 in two-hand state 0 and 0-3 in state 1. In between, its visible set
    slides from the one to the other; or, with ``gap``, it shows 4-7 until frame 149, nothing in frames
    150..159 and 0-3 from frame 160: nothing it showed before the gap is seen after it."""
    d = np.array(rec.diodes)
    o0, o1 = tl.overlaps[0], tl.overlaps[1]
    d[o0.start:o0.end, 1, 0:4] = np.nan
    d[o1.start:o1.end, 1, 4:8] = np.nan
    between = np.arange(o0.end, o1.start)
    for j, f in enumerate(between):
        if gap:
            lo = 4 if f < 150 else 0
        else:  # a window of four diodes sliding from 4..7 down to 0..3
            lo = 4 - int(round(4 * j / (len(between) - 1)))
        hide = [r for r in range(8) if not lo <= r < lo + 4]
        d[f, 1, hide] = np.nan
    if gap:
        d[150:160, 1] = np.nan
    return dataclasses.replace(rec, diodes=d)


def test_disjoint_key_configurations_are_relayed_frame_to_frame():
    rec, tl, truth, _ = scene(seed=9)
    bad = _disjoint_key_sets(rec, tl)
    with pytest.raises(EstimationError, match=r"grasp 1 \(right hand.*share 0 visible rigid diodes.*relay=False"):
        estimate_svd(bad, tl, DEFAULT_OFFSETS, SVDParams(relay=False))
    model = estimate_svd(bad, tl, DEFAULT_OFFSETS)
    relays = model.solver.extra["relayed_transitions"]
    assert [r["grasp"] for r in relays] == [1] and relays[0]["frames_carried"] == 0 and relays[0]["frames_fitted"] > 50
    assert any("tracked frame to frame" in n for n in model.solver.extra["notes"])
    key_frames = np.array(model.solver.extra["key_frames"])
    dt, dr = pose_distance(model.world_T_object[key_frames - 20], truth[key_frames])
    assert dt.max() < 1e-9 and dr.max() < 1e-9  # the chain is exact


def test_relay_takes_the_object_as_still_across_a_gap():
    rec, tl, truth, _ = scene(seed=9, still=(145, 165))
    model = estimate_svd(_disjoint_key_sets(rec, tl, gap=True), tl, DEFAULT_OFFSETS)
    relay = model.solver.extra["relayed_transitions"][0]
    assert relay["frames_carried"] == 11  # the 10 hidden frames and the restart frame
    key_frames = np.array(model.solver.extra["key_frames"])
    dt, dr = pose_distance(model.world_T_object[key_frames - 20], truth[key_frames])
    assert dt.max() < 1e-9 and dr.max() < 1e-9  # exact, as the object is still across the gap
    rec, tl, truth, _ = scene(seed=9)  # the object moves across the gap: the chain holds, inexactly
    model = estimate_svd(_disjoint_key_sets(rec, tl, gap=True), tl, DEFAULT_OFFSETS)
    _, dr = pose_distance(model.world_T_object[-1], truth[model.frames[-1]])
    assert 1e-6 < dr < 0.3


def test_bad_inputs_are_clear_errors():
    rec, tl, _, _ = scene()
    with pytest.raises(EstimationError, match=r"offsets must be a finite \[2, 5\]"):
        estimate_svd(rec, tl, np.zeros(5))
    with pytest.raises(EstimationError, match="params must be SVDParams"):
        estimate_svd(rec, tl, DEFAULT_OFFSETS, params={"k": 3})
    with pytest.raises(EstimationError, match="k .* must be an integer >= 1"):
        SVDParams(k=0)
    with pytest.raises(EstimationError, match="m .* must be an integer >= 0"):
        SVDParams(m=-1)
    with pytest.raises(EstimationError, match="min_spread must be >= 0"):
        SVDParams(min_spread=-0.001)
    with pytest.raises(EstimationError, match=r"filled must be \[T, 2, 9\]"):
        estimate_svd(rec, tl, DEFAULT_OFFSETS, filled=np.zeros((3, 2, 9), bool))
    short, _, _, _ = scene(T=300, grasps=((0, 20, 120), (1, 100, 220)))
    with pytest.raises(EstimationError, match="timeline was built for 400 frames but the recording has 300"):
        estimate_svd(short, tl, DEFAULT_OFFSETS)
    same = make_timeline(rec.n_frames, rec.t, ((0, 20, 120), (0, 100, 220)))
    with pytest.raises(EstimationError, match="both by the left hand"):
        estimate_svd(rec, same, DEFAULT_OFFSETS)
    empty = Timeline((), (), tl.contacts, np.zeros(rec.n_frames, bool), rec.t)
    with pytest.raises(EstimationError, match="no grasps"):
        estimate_svd(rec, empty, DEFAULT_OFFSETS)


def test_model_round_trips_through_model_json(tmp_path):
    rec, tl, _, _ = scene(seed=10, noise=1e-3, p_hide=0.3)
    model = estimate_svd(rec, tl, DEFAULT_OFFSETS)
    back = load_model(save_model(model, tmp_path / "m.json"))
    assert back.method == "svd" and back.covariance is None
    np.testing.assert_allclose(back.world_T_object, model.world_T_object, atol=0)
    assert back.solver.extra["carried_frames"] == model.solver.extra["carried_frames"]
    for a, b in zip(model.grasps, back.grasps):
        np.testing.assert_allclose(a.contacts[:4], b.contacts[:4])


def test_pipeline_runs_the_svd_method():
    from dualgrasp_fg.pipeline import reconstruct

    rec, tl, truth, _ = scene(seed=11)
    result = reconstruct(rec, "svd", condition=False, timeline=tl, offsets=DEFAULT_OFFSETS, features=False)
    dt, dr = pose_distance(result.model.world_T_object, truth[result.model.frames])
    assert result.model.method == "svd" and dt.max() < 1e-9 and dr.max() < 1e-9


# -- simulated recordings (the simulator, drivers.sim) -----------------------------------------------------------

OBJECTS = ("bottle", "orange", "book", "hammer", "drill", "phone")


def _simulate(obj, noise, rate=50.0, grasps=6):
    import drivers.sim as sim
    return sim.simulate(obj, seed=0, rate=rate, grasps=grasps, noise=noise)


@pytest.mark.parametrize("obj", OBJECTS)
def test_noise_free_simulation_is_exact(obj):
    """Front-end errors taken out (true timeline, true offsets): every pose, the final pose and every grasp's
    diodes in the object frame are exact; the contact points are exactly what the calibration rule gives on
    the true nails (the rule, not the estimator, decides how far they are from the true surface contacts)."""
    from dualgrasp_fg.timeline import timeline_from_truth

    rec = _simulate(obj, "noise-free")
    tl = timeline_from_truth(rec)
    truth = rec.truth
    model = estimate_svd(rec, tl, truth.diode_offsets)
    s0 = tl.grasps[0].start
    W0 = truth.world_T_object[s0]
    true_poses = truth.world_T_object[model.frames] @ inverse_pose(W0)
    dt, dr = pose_distance(model.world_T_object, true_poses)
    assert dt[-1] < 1e-6 and dr[-1] < 1e-6  # the final pose (Section V-A)
    assert dt.max() < 1e-6 and dr.max() < 1e-6
    assert model.solver.extra["carried_frames"] == 0
    for g, tg in zip(model.grasps, truth.grasps):
        assert (g.hand, g.start, g.end) == (tg.hand, tg.start, tg.end)
        true_diodes = transform_points(W0, tg.diodes_object)
        np.testing.assert_allclose(g.diodes_object[list(RIGID_ROLES)], true_diodes[list(RIGID_ROLES)], atol=1e-6)
        f = np.array(tg.fingers)
        rule = contact_points(true_diodes[:5], f, truth.diode_offsets[tg.hand])
        np.testing.assert_allclose(g.contacts[f], rule[f], atol=1e-6)
        true_contacts = transform_points(W0, tg.contacts_object)
        assert np.linalg.norm(g.contacts[f] - true_contacts[f], axis=1).max() < 0.02


@pytest.mark.parametrize("obj", OBJECTS)
def test_default_noise_runs_on_every_object(obj):
    """The whole pipeline (conditioning, FSR timeline, table-touch calibration, SVD) on the default noise
    profile: a model with a pose for every held frame and metrics that evaluate can compute. The numbers are
    the baseline's, not a target; the bounds only catch a broken chain."""
    from dualgrasp_fg.evaluate import evaluate
    from dualgrasp_fg.pipeline import reconstruct

    rec = _simulate(obj, "default")
    r = reconstruct(rec, "svd")
    m = evaluate(r.model, rec, timeline=r.timeline, calibration_offsets=r.offsets, contacts=r.timeline.contacts)
    model = r.model
    s0 = r.timeline.grasps[0].start
    assert len(model.frames) == r.timeline.grasps[-1].end - s0
    for key in ("final_position_error_m", "final_rotation_error_deg", "trajectory_rmse_position_m", "contact_rmse_m"):
        assert np.isfinite(m[key]), key
    assert m["final_pose_nees"] is None  # the SVD method has no covariance
    # The final pose may be carried for a long time when the last hand shows < 3 diodes (it happens: the phone
    # ends with only the thumb seen), so its error is reported, not bounded. The chained key poses are bounded,
    # to catch a broken chain.
    truth = rec.truth.world_T_object[model.frames] @ inverse_pose(rec.truth.world_T_object[s0])
    keys = np.array(model.solver.extra["key_frames"]) - s0
    _, dr = pose_distance(model.world_T_object[keys], truth[keys])
    assert np.degrees(dr).max() < 15
