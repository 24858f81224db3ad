"""The simulator (drivers/sim, issue 3): geometry, self-consistency of the truth, noise, determinism, CLI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from drivers.sim import FSR_THRESHOLD, NOISE_PROFILES, OBJECTS, SimulationError, simulate
from drivers.sim._se3 import apply, exp_so3, inv_pose, log_so3
from dualgrasp_fg import DualgraspError, load_recording, save_recording
from dualgrasp_fg.calibration import contact_points
from dualgrasp_fg.layout import RIGID_ROLES, WRIST
from dualgrasp_fg.recording import recordings_equal

OBJECT_NAMES = ("bottle", "orange", "book", "hammer", "drill", "phone")
RATE = 120.0


@pytest.fixture(scope="module")
def clean():
    """Noise-free recordings of every object (5 grasps at 120 Hz)."""
    return {o: simulate(o, seed=3, rate=RATE, grasps=5, noise="noise-free") for o in OBJECT_NAMES}


@pytest.fixture(scope="module")
def noisy_drill():
    return simulate("drill", seed=3, rate=RATE, grasps=5, noise="default")


def a5(contact):
    return contact[..., 0] & (contact[..., 1:].sum(axis=-1) >= 3)


# -- objects ----------------------------------------------------------------------------------------------
def test_object_set_and_parts():
    assert set(OBJECT_NAMES) <= set(OBJECTS)
    assert set(OBJECTS["drill"].grasped_parts) == {"handle", "core"}
    assert set(OBJECTS["hammer"].grasped_parts) == {"shaft", "head"}
    assert set(OBJECTS["phone"].grasped_parts) == {"earpiece", "handle", "mouthpiece"}


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_surface_samples_lie_on_the_surface_with_outward_normals(name):
    obj = OBJECTS[name]
    P, N, parts = obj.sample_surface(2000, np.random.default_rng(1))
    assert P.shape == (2000, 3) and N.shape == (2000, 3)
    assert np.max(np.abs(obj.sdf(P))) < 1e-12
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
    # outward: a step along the normal leaves the object by that step (away from edges)
    eps = 1e-4
    out = obj.sdf(P + eps * N)
    assert np.median(out) == pytest.approx(eps, rel=1e-3)
    assert np.all(out > 0)
    assert np.allclose(obj.normal(P)[out > 0.99 * eps], N[out > 0.99 * eps], atol=1e-9)
    # every part shows up on the surface, labels are valid
    assert set(np.unique(parts)) == set(range(len(obj.part_names)))


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_raycast_and_occlusion(name):
    obj = OBJECTS[name]
    rng = np.random.default_rng(2)
    P, N, _ = obj.sample_surface(500, rng)
    d = rng.standard_normal((500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(np.sum(d * N, axis=1, keepdims=True) < 0, -d, d)  # leaving the surface at P
    o = P + 0.6 * d
    t = obj.raycast(o, -d)  # each ray passes through P: it hits there or earlier
    assert np.all(t <= 0.6 + 1e-9)
    hit = o - t[:, None] * d
    assert np.max(np.abs(obj.sdf(hit))) < 1e-9
    o = obj.primitives[0].centre + 0.6 * d
    # a line of sight through the centroid is blocked; one that passes far away is not
    far = obj.centroid + np.array([0.0, 0.0, 2.0]) + 0.0 * d
    assert obj.blocks(o, obj.primitives[0].centre - 0.6 * d).all()
    assert not obj.blocks(o, o + 0.3 * d).any()
    assert not obj.blocks(far, far + np.array([1.0, 0, 0])).any()


# -- truth is self-consistent -----------------------------------------------------------------------------
@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_noise_free_sightings_are_the_truth(clean, name):
    rec = clean[name]
    tr = rec.truth
    assert rec.visible.all()  # no occlusion, no dropouts
    world = np.einsum("thij,thkj->thki", tr.world_T_hand[..., :3, :3], tr.hand_diodes) + tr.world_T_hand[:, :, None, :3, 3]
    assert np.max(np.abs(world - rec.diodes)) < 1e-12
    rigid = list(RIGID_ROLES)
    for g in tr.grasps:
        W = tr.world_T_object[g.start : g.end]
        pred = np.einsum("tij,kj->tki", W[:, :3, :3], g.diodes_object[rigid]) + W[:, None, :3, 3]
        err = np.max(np.abs(pred - rec.diodes[g.start : g.end, g.hand][:, rigid]))
        assert err < 1e-9, f"{name}: grasp on {g.part} is not rigid in the object frame ({err:.2e} m)"


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_contacts_on_surface_and_nail_model(clean, name):
    rec = clean[name]
    tr = rec.truth
    obj = OBJECTS[name]
    for g in tr.grasps:
        f = np.array(g.fingers)
        assert f[0] and f[1:].sum() >= 3, "A5: thumb and at least three fingers"
        c = g.contacts_object[f]
        assert np.all(np.isnan(g.contacts_object[~f]))
        assert np.max(np.abs(obj.sdf(c))) < 1e-9
        # every contact on one region of the object, and that region on the grasp's true part
        regions = set(obj.part_names[i] for i in obj.part_of(c))
        assert len(regions) == 1 and {obj.true_part(r) for r in regions} == {g.part}
        # the nail diode sits at contact + d_f * n_out (the model calibration.contact_points inverts)
        nails = g.diodes_object[:5][f]
        expected = c + tr.diode_offsets[g.hand][f][:, None] * obj.normal(c)
        assert np.max(np.abs(nails - expected)) < 1e-9
        # the library's contact estimate from these nails is in the right neighbourhood
        est = contact_points(g.diodes_object[:5], f, tr.diode_offsets[g.hand])
        assert np.nanmax(np.linalg.norm(est[f] - c, axis=1)) < 0.012
        # thumb opposes the fingers across the part
        u = c[1:].mean(axis=0) - c[0]
        assert 0.008 < np.linalg.norm(u) < 0.12
        # back-of-hand diodes 6-10 cm behind the fingertips (a plausible hand), wrist further back
        back = np.linalg.norm(g.diodes_object[5:8] - c.mean(axis=0), axis=1)
        assert np.all((back > 0.04) & (back < 0.14)), back
    assert np.all((tr.diode_offsets >= 0.008) & (tr.diode_offsets <= 0.014))


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_grasps_alternate_and_overlap(clean, name):
    rec = clean[name]
    tr = rec.truth
    gs = tr.grasps
    assert len(gs) == 5
    dt = 1.0 / RATE
    for a, b in zip(gs, gs[1:]):
        assert a.hand != b.hand
        overlap = (a.end - b.start) * dt
        assert 0.2 - 2 * dt <= overlap <= 1.5 + 0.1, f"handover of {overlap:.3f} s"
    # the true grasp periods are exactly where A5 holds for that hand
    held_by = a5(tr.contact)
    for g in gs:
        run = held_by[:, g.hand]
        assert run[g.start : g.end].all()
        assert not run[g.start - 1] and (g.end >= rec.n_frames or not run[g.end])
    # held in every frame between the first grasp's start and the last one's end
    held = held_by.any(axis=1)
    assert held[gs[0].start : gs[-1].end].all()
    # no contact outside the grasps
    inside = np.zeros((rec.n_frames, 2), bool)
    for g in gs:
        lo, hi = max(0, g.start - int(0.1 * RATE)), g.end + int(0.1 * RATE)
        inside[lo:hi, g.hand] = True
    assert not tr.contact[~inside].any()


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_noise_free_fsr_contacts_match_true_contacts(clean, name):
    rec = clean[name]
    on = rec.fsr > FSR_THRESHOLD
    assert np.array_equal(on, rec.truth.contact)
    assert np.all(rec.fsr[~on] == 0.0)
    assert np.all(rec.fsr[on] >= 1.6 * FSR_THRESHOLD)


def test_object_rests_lifts_and_is_put_back(clean):
    for name, rec in clean.items():
        obj = OBJECTS[name]
        tr = rec.truth
        table = json.loads(rec.meta["table_plane"])
        P, _, _ = obj.sample_surface(800, np.random.default_rng(0))
        frames = np.r_[0 : rec.n_frames : 7, rec.n_frames - 1]
        W = tr.world_T_object[frames]
        z = np.einsum("tj,kj->tk", W[:, 2, :3], P) + W[:, 2, 3][:, None]
        low = z.min(axis=1) + table[3]  # height of the lowest point above the table
        for k in (0, -1):  # resting on the table at the start and at the end
            Wk = tr.world_T_object[k]
            assert Wk[2, 3] + table[3] == pytest.approx(obj.rest_offset(Wk[:3, :3]), abs=1e-9), name
            assert -1e-9 < low[k] < 3e-3
        assert low.min() > -1e-3, f"{name} goes through the table"
        assert low.max() > 0.10, f"{name} is never lifted"
        # lifted by the first grasp, put down during the last
        first, last = tr.grasps[0], tr.grasps[-1]
        moving = np.flatnonzero(np.any(np.abs(np.diff(tr.world_T_object, axis=0)) > 0, axis=(1, 2)))
        assert first.start <= moving[0] and moving[-1] < last.end


def test_motion_is_large_smooth_and_human(clean):
    rec = simulate("bottle", seed=11, rate=RATE, grasps=10, noise="noise-free", calibration=False)
    tr = rec.truth
    W = tr.world_T_object
    R0 = W[0, :3, :3]
    ang = np.linalg.norm(log_so3(np.einsum("ji,tjk->tik", R0, W[:, :3, :3])), axis=1)
    assert np.deg2rad(40) < ang.max() < np.deg2rad(120)
    c = apply(W, OBJECTS["bottle"].centroid)
    span = c.max(axis=0) - c.min(axis=0)
    assert span.max() > 0.15 and span.max() < 0.8  # tens of centimetres
    v = np.linalg.norm(np.diff(c, axis=0), axis=1) * RATE
    assert 0.1 < v.max() < 1.5  # m/s
    w = np.linalg.norm(log_so3(np.einsum("tji,tjk->tik", W[:-1, :3, :3], W[1:, :3, :3])), axis=1) * RATE
    assert w.max() < 6.0  # rad/s
    acc = np.linalg.norm(np.diff(c, 2, axis=0), axis=1) * RATE**2
    assert acc.max() < 15.0  # m/s^2: smooth, no jumps


def test_wrist_moves_back_of_hand_does_not(clean):
    tr = clean["drill"].truth
    hd = tr.hand_diodes
    assert np.ptp(hd[:, :, 5:8], axis=0).max() == 0.0  # the same glove all along
    for g in tr.grasps:
        w = hd[g.start : g.end, g.hand, WRIST]
        assert np.linalg.norm(np.ptp(w, axis=0)) > 0.002  # several millimetres within one grasp
    allw = hd[:, :, WRIST] - hd[:, :, WRIST].mean(axis=0)
    assert 0.003 < np.linalg.norm(allw, axis=-1).max() < 0.03


def test_truth_does_not_depend_on_the_noise_profile(clean, noisy_drill):
    a, b = clean["drill"].truth, noisy_drill.truth
    assert np.array_equal(a.world_T_object, b.world_T_object)
    assert np.array_equal(a.contact, b.contact)
    assert np.array_equal(a.diode_offsets, b.diode_offsets)
    for ga, gb in zip(a.grasps, b.grasps):
        assert (ga.hand, ga.start, ga.end, ga.part, ga.fingers) == (gb.hand, gb.start, gb.end, gb.part, gb.fingers)
        assert np.array_equal(ga.contacts_object, gb.contacts_object, equal_nan=True)
        assert np.allclose(ga.diodes_object, gb.diodes_object, atol=1e-12)  # drift is zero at the grasp start


def test_drift_inside_a_grasp(noisy_drill):
    """The hand drifts slowly relative to the object: the back more than the fingertips, sub-mm to mm."""
    tr = noisy_drill.truth
    world = np.einsum("thij,thkj->thki", tr.world_T_hand[..., :3, :3], tr.hand_diodes) + tr.world_T_hand[:, :, None, :3, 3]
    back, nails = [], []
    for g in tr.grasps:
        Winv = inv_pose(tr.world_T_object[g.end - 1])
        d = apply(Winv, world[g.end - 1, g.hand]) - g.diodes_object
        back.append(np.linalg.norm(d[5:8], axis=1).mean())
        nails.append(np.linalg.norm(d[:5], axis=1).mean())
    back, nails = np.array(back), np.array(nails)
    assert 1e-4 < np.median(back) < 5e-3
    assert np.median(back) > 1.5 * np.median(nails)
    # noise-free: no drift at all (checked exactly in test_noise_free_sightings_are_the_truth)


def test_ou_drift_is_bounded_and_brownian_is_not():
    """The OU wobble: zero at the anchor, stationary std = amplitude / lever after a few tau; the Brownian
    walk's spread keeps growing as sqrt(t)."""
    from drivers.sim.scenario import drift_angle

    amp, tau, lever = 0.0008, 0.5, 0.1
    tt = np.array([-3.0, -0.05, 0.0, 0.05, 0.5, 3.0, 6.0])
    ou = np.array([drift_angle(s, 0.0, -3.5, 6.5, amp, tau, "ou", lever)(tt) for s in range(600)])
    bm = np.array([drift_angle(s, 0.0, -3.5, 6.5, amp, tau, "brownian", lever)(tt) for s in range(600)])
    assert np.all(ou[:, 2] == 0) and np.all(bm[:, 2] == 0)
    sd = ou.std(axis=0) * lever
    assert sd[[0, 5, 6]] == pytest.approx([amp] * 3, rel=0.15)  # stationary, both ways in time
    assert sd[3] < 0.5 * amp and sd[1] < 0.5 * amp  # still near the start configuration
    assert sd[4] == pytest.approx(amp * np.sqrt(1 - np.exp(-2.0)), rel=0.2)
    sb = bm.std(axis=0) * lever
    assert sb[6] == pytest.approx(amp * np.sqrt(6.0), rel=0.15) and sb[6] > 1.3 * sb[5]
    # a wobble of the hand is smooth: no jumps between frames
    f = drift_angle(1, 0.0, -1.0, 2.0, amp, tau, "ou", lever)
    t = np.arange(0, 2, 1 / 480)
    assert np.max(np.abs(np.diff(f(t)))) * lever < 2e-5
    assert np.all(drift_angle(1, 0.0, -1.0, 2.0, 0.0, tau, "ou", lever)(t) == 0)


def test_drift_model_choice_and_validation():
    a = simulate("orange", seed=2, rate=60, grasps=3, calibration=False)
    b = simulate("orange", seed=2, rate=60, grasps=3, calibration=False, hand_drift_model="brownian")
    assert not np.array_equal(a.truth.world_T_hand, b.truth.world_T_hand)
    assert np.array_equal(a.truth.world_T_object, b.truth.world_T_object)
    for ga, gb in zip(a.truth.grasps, b.truth.grasps):
        assert np.allclose(ga.diodes_object, gb.diodes_object, atol=1e-12)
    with pytest.raises(SimulationError, match="hand_drift_model"):
        simulate("orange", seed=2, rate=60, grasps=3, hand_drift_model="random")
    with pytest.raises(SimulationError, match="hand_drift_tau"):
        simulate("orange", seed=2, rate=60, grasps=3, hand_drift_tau=0.0)


# -- noise --------------------------------------------------------------------------------------------------
def test_default_noise_is_realistic(clean, noisy_drill):
    rec, ref = noisy_drill, clean["drill"]
    tr = rec.truth
    world = np.einsum("thij,thkj->thki", tr.world_T_hand[..., :3, :3], tr.hand_diodes) + tr.world_T_hand[:, :, None, :3, 3]
    vis = rec.visible
    # occlusion and dropouts: some but not most samples lost; nails more than the back of the hand
    lost_nails = 1 - vis[..., :5].mean()
    lost_back = 1 - vis[..., 5:8].mean()
    assert 0.03 < lost_nails < 0.5 and 0.01 < lost_back < 0.4
    err = np.linalg.norm(rec.diodes - world, axis=-1)[vis]
    good = err[err < 0.01]
    per_axis = np.sqrt(np.mean(good**2) / 3)
    assert 0.0003 < per_axis < 0.001, f"sub-millimetre noise expected, got {per_axis * 1e3:.2f} mm"
    outliers = np.mean(err > 0.015)
    assert 1e-5 < outliers < 1e-2
    # FSR: noisy, with a baseline, but thresholding still finds nearly every true contact
    on = rec.fsr > 2 * FSR_THRESHOLD
    tp = np.sum(on & tr.contact)
    f1 = 2 * tp / (on.sum() + tr.contact.sum())
    assert 0.95 < f1 < 1.0
    assert not np.array_equal(rec.fsr, ref.fsr)


def test_profiles_order_and_override():
    assert {"default", "low", "high", "noise-free"} <= set(NOISE_PROFILES)
    lo, de, hi = NOISE_PROFILES["low"], NOISE_PROFILES["default"], NOISE_PROFILES["high"]
    assert lo.diode_sigma < de.diode_sigma < hi.diode_sigma
    assert lo.dropout_rate < de.dropout_rate < hi.dropout_rate
    rec = simulate("orange", seed=1, rate=50, grasps=3, noise="noise-free", diode_sigma=0.002, calibration=False)
    assert rec.meta["noise"] == "noise-free+custom"
    params = json.loads(rec.meta["params"])
    assert params["noise"]["diode_sigma"] == 0.002
    tr = rec.truth
    world = np.einsum("thij,thkj->thki", tr.world_T_hand[..., :3, :3], tr.hand_diodes) + tr.world_T_hand[:, :, None, :3, 3]
    assert np.std(rec.diodes - world) == pytest.approx(0.002, rel=0.1)
    custom = dataclasses.replace(NOISE_PROFILES["default"], name="mine", outlier_rate=0.0)
    assert simulate("orange", seed=1, rate=50, grasps=3, noise=custom, calibration=False).meta["noise"] == "mine"


def test_gaussian_profile_is_white_diode_noise_only(clean):
    """The NEES campaign's profile: white Gaussian diode noise of the default sigma as the only sensor error;
    occlusion, dropouts and the hand's wobble inside a grasp as default (they are the world, not noise); no bias,
    outliers, FSR noise, pad compression."""
    g, de = NOISE_PROFILES["gaussian"], NOISE_PROFILES["default"]
    assert g.diode_sigma == de.diode_sigma > 0 and g.diode_bias_sigma == 0 and g.outlier_rate == 0
    assert (g.hand_drift, g.hand_drift_tau, g.hand_drift_model) == (de.hand_drift, de.hand_drift_tau, de.hand_drift_model)
    assert g.calib_press_sigma == 0
    assert (g.cameras, g.dropout_rate, g.led_half_angle_deg) == (de.cameras, de.dropout_rate, de.led_half_angle_deg)
    rec = simulate("drill", seed=3, rate=RATE, grasps=5, noise="gaussian", calibration=False)
    tr = rec.truth
    assert not np.array_equal(tr.world_T_hand, clean["drill"].truth.world_T_hand)  # the hand wobbles as by default
    assert np.array_equal(rec.fsr > FSR_THRESHOLD, tr.contact)  # FSR exact: the timeline is the truth's
    world = np.einsum("thij,thkj->thki", tr.world_T_hand[..., :3, :3], tr.hand_diodes) + tr.world_T_hand[:, :, None, :3, 3]
    e = (rec.diodes - world)[rec.visible]
    assert 0.02 < 1 - rec.visible.mean() < 0.5  # occlusion and dropouts stay
    assert e.std() == pytest.approx(de.diode_sigma, rel=0.03)
    assert np.abs(e).max() < 6 * de.diode_sigma  # no outliers
    # white: no correlation from frame to frame
    x = (rec.diodes[1:] - world[1:]) * (rec.diodes[:-1] - world[:-1])
    assert abs(np.nanmean(x)) / de.diode_sigma**2 < 0.02


# -- calibration session ------------------------------------------------------------------------------------
def test_calibration_session_noise_free(clean):
    rec = clean["hammer"]
    cal = rec.calibration
    assert cal is not None and cal.fsr is not None
    plane = cal.plane
    assert np.allclose(plane, [0, 0, 1, -0.75])
    on = cal.fsr > FSR_THRESHOLD
    for h in range(2):
        for f in range(5):
            m = on[:, h, f]
            # a few separate presses per finger
            presses = np.sum(np.diff(m.astype(int)) == 1)
            assert presses == 12  # the recommended protocol (ScenarioParams.calibration_presses)
            dist = cal.diodes[m, h, f] @ plane[:3] + plane[3]
            assert np.max(np.abs(dist - rec.truth.diode_offsets[h, f])) < 1e-9
            # the other fingers are well clear of the table during the press (their pads 5 mm or more above it,
            # with the hand tilted by up to 10 degrees)
            others = [k for k in range(5) if k != f]
            clear = cal.diodes[m, h][:, others] @ plane[:3] + plane[3]
            assert clear.min() > rec.truth.diode_offsets[h].max() + 0.005


def test_calibration_session_default_noise(noisy_drill):
    cal = noisy_drill.calibration
    on = cal.fsr > 2 * FSR_THRESHOLD
    d = cal.diodes[..., :5, :] @ cal.plane[:3] + cal.plane[3]
    for h in range(2):
        for f in range(5):
            x = d[on[:, h, f], h, f]
            x = x[np.isfinite(x)]
            assert abs(np.median(x) - noisy_drill.truth.diode_offsets[h, f]) < 0.001


# -- lengths, determinism, errors, files ----------------------------------------------------------------------
def test_duration_sets_the_length():
    rec = simulate("phone", seed=2, rate=100.0, duration=30.0, calibration=False)
    assert rec.n_frames == 3000
    assert 5 <= len(rec.truth.grasps) <= 15
    rec2 = simulate("phone", seed=2, rate=100.0, duration=30.0, grasps=4, calibration=False)
    assert rec2.n_frames == 3000 and len(rec2.truth.grasps) == 4
    with pytest.raises(SimulationError, match="do not fit"):
        simulate("phone", seed=2, rate=100.0, duration=10.0, grasps=20)


def test_low_rate_and_meta():
    rec = simulate("bottle", seed=4, rate=25.0, grasps=10)
    assert rec.rate == pytest.approx(25.0)
    assert len(rec.truth.grasps) == 10
    assert rec.meta["source"] == "sim:bottle:seed4"
    assert rec.meta["generator"].startswith("drivers.sim")
    assert rec.meta["noise"] == "default"
    params = json.loads(rec.meta["params"])
    assert params["rate"] == 25.0 and params["grasps"] == 10 and params["scenario"]["table_height"] == 0.75
    for a, b in zip(rec.truth.grasps, rec.truth.grasps[1:]):
        assert a.end > b.start  # the handovers survive the low rate


def test_same_seed_same_data_other_seed_other_data():
    a = simulate("orange", seed=5, rate=60, grasps=4)
    b = simulate("orange", seed=5, rate=60, grasps=4)
    c = simulate("orange", seed=6, rate=60, grasps=4)
    assert recordings_equal(a, b)
    assert not np.array_equal(a.truth.world_T_object, c.truth.world_T_object)


def test_bad_requests_are_clear_errors():
    with pytest.raises(DualgraspError, match="unknown object 'cup'"):
        simulate("cup")
    with pytest.raises(DualgraspError, match="unknown noise profile"):
        simulate("drill", noise="loud")
    with pytest.raises(DualgraspError, match="unknown simulator parameter 'tabel_height'"):
        simulate("drill", tabel_height=0.7)
    with pytest.raises(DualgraspError, match="seed"):
        simulate("drill", seed=-1)
    with pytest.raises(DualgraspError, match="rate"):
        simulate("drill", rate=0)
    with pytest.raises(DualgraspError, match="grasps"):
        simulate("drill", grasps=0)


def test_round_trip_through_hdf5(tmp_path, noisy_drill):
    p = save_recording(noisy_drill, tmp_path / "d.h5")
    assert recordings_equal(load_recording(p), noisy_drill)


def test_cli_simulate_is_deterministic(tmp_path, capsys):
    from dualgrasp_fg.cli import main

    args = ["simulate", "--object", "hammer", "--seed", "7", "--rate", "60", "--grasps", "4", "--noise", "default"]
    assert main(args + ["--out", str(tmp_path / "a.h5")]) == 0
    assert main(args + ["--out", str(tmp_path / "b.h5"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "4 grasps" in out
    a, b = load_recording(tmp_path / "a.h5"), load_recording(tmp_path / "b.h5")
    assert np.array_equal(a.diodes, b.diodes, equal_nan=True) and np.array_equal(a.fsr, b.fsr)
    assert recordings_equal(a, b)
    assert a.truth.object_name == "hammer" and a.calibration is not None
    with pytest.raises(SystemExit) as exit_:  # bad usage: exit 2, before anything is simulated
        main(["simulate", "--object", "cup", "--seed", "1", "--out", str(tmp_path / "c.h5")])
    assert exit_.value.code == 2 and "unknown object 'cup'" in capsys.readouterr().err


# -- exploration like a person's ------------------------------------------------------------------------------
def test_drill_approach_vectors_handle_consistent_core_spread():
    """eq. 13's approach vectors, from the true diodes: the handle is always grasped the same way, the core
    from many directions (what the features engineer relies on)."""
    dirs = {"handle": [], "core": []}
    for seed in range(3):
        tr = simulate("drill", seed=seed, rate=30, grasps=12, noise="noise-free", calibration=False).truth
        for g in tr.grasps:
            d = g.diodes_object
            a = ((d[5] + d[6]) / 2 + d[8]) / 2
            f = np.array(g.fingers)
            mids = (d[0] + d[1:5][f[1:]]) / 2
            v = mids.mean(axis=0) - a
            dirs[g.part].append(v / np.linalg.norm(v))
    h, c = np.array(dirs["handle"]), np.array(dirs["core"])
    assert len(h) >= 4 and len(c) >= 4
    r_handle = np.linalg.norm(h.mean(axis=0))
    r_core = np.linalg.norm(c.mean(axis=0))
    assert r_handle > 0.85 and r_core < r_handle - 0.15, (r_handle, r_core)


def test_parts_are_explored():
    for name in ("hammer", "phone", "bottle"):
        tr = simulate(name, seed=0, rate=30, grasps=10, noise="noise-free", calibration=False).truth
        parts = [g.part for g in tr.grasps]
        assert len(set(parts)) >= 2, (name, parts)
    tr = simulate("hammer", seed=1, rate=30, grasps=12, noise="noise-free", calibration=False).truth
    parts = [g.part for g in tr.grasps]
    assert parts.count("shaft") > parts.count("head")  # the paper's Fig. 8(f): mostly the shaft


def test_every_part_is_grasped_at_least_twice():
    """Exploration coverage: with K >= 2 x (number of parts) every part gets at least 2 grasps (the feature
    stage needs two grasps of a part to form a body); the drill's handle included."""
    from drivers.sim.scenario import _part_sequence

    for name in ("drill", "hammer", "bottle"):
        for seed in range(4):
            tr = simulate(name, seed=seed, rate=25, grasps=10, noise="noise-free", calibration=False).truth
            parts = [g.part for g in tr.grasps]
            assert min(parts.count(p) for p in OBJECTS[name].grasped_parts) >= 2, (name, seed, parts)
    # the planned sequence itself, for every object: random, but constrained
    rng = np.random.default_rng(0)
    for name, obj in OBJECTS.items():
        P = len(obj.grasped_parts)
        for K in (P, 2 * P, 2 * P + 3):
            seqs = [_part_sequence(obj, K, rng) for _ in range(20)]
            need = 2 if K >= 2 * P else 1
            assert all(min(q.count(p) for p in obj.grasped_parts) >= need for q in seqs), name
            if P > 1:
                assert len({tuple(q) for q in seqs}) > 1, name  # still random


def test_se3_helpers():
    rng = np.random.default_rng(0)
    rv = rng.standard_normal((100, 3))
    rv *= (np.pi * 0.95 * rng.random(100) / np.linalg.norm(rv, axis=1))[:, None]
    R = exp_so3(rv)
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(log_so3(R), rv, atol=1e-9)
    assert np.array_equal(exp_so3(np.zeros((1, 3)))[0], np.eye(3))


@pytest.mark.parametrize("name", ["drill", "book"])
def test_hands_move_continuously(clean, name):
    """No jumps anywhere (rest, transits, approaches, grasps, retreats join up): at 120 Hz a diode moves
    less than 2.5 cm per frame (3 m/s)."""
    rec = clean[name]
    step = np.linalg.norm(np.diff(rec.diodes, axis=0), axis=-1)
    assert step.max() < 0.025, f"a diode jumps by {step.max() * 100:.1f} cm"
    # the hands rest on the table at the start and at the end, away from the object
    tr = rec.truth
    for k in (0, -1):
        assert np.all(tr.world_T_hand[k, :, 2, 3] < 0.75 + 0.05)


def test_visibility_led_cone_and_object_occlusion():
    """A hand-made scene: one camera above, a sphere between it and a diode; LED facing up or down."""
    from drivers.sim.noise import visibility

    orange = OBJECTS["orange"]
    W = np.eye(4)[None].repeat(4, 0)  # the orange's body frame = world; its centre at (0, 0, 0.04)
    cam = np.array([[0.0, 0.0, 2.0], [0.05, 0.0, 2.0]])
    prof = dataclasses.replace(NOISE_PROFILES["default"], cameras=2, min_cameras=2, led_half_angle_deg=80.0)
    p = np.array([[0.0, 0.0, -0.05], [0.3, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.0, 0.2]])[:, None, :]
    n = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])[:, None, :]
    seen = visibility(p, n, cam, prof, W, orange)[:, 0]
    # under the orange: hidden by it; beside it facing up: seen; facing down: not; above it: seen
    assert seen.tolist() == [False, True, False, True]
    no_occl = dataclasses.replace(prof, object_occludes=False)
    assert visibility(p, n, cam, no_occl, W, orange)[:, 0].tolist() == [True, True, False, True]


def test_fingers_touch_at_slightly_different_times(noisy_drill):
    tr = noisy_drill.truth
    spreads = []
    for g in tr.grasps:
        f = np.flatnonzero(g.fingers)
        lo = max(0, g.start - int(0.2 * RATE))
        first = [lo + int(np.argmax(tr.contact[lo : g.end, g.hand, k])) for k in f]
        spreads.append((max(first) - min(first)) / RATE)
    assert max(spreads) < 0.06 and np.mean(spreads) > 0.005  # tens of milliseconds, not all at once


def test_default_fsr_has_false_touches_and_dropouts():
    rec = simulate("bottle", seed=8, rate=RATE, grasps=10, calibration=False)
    tr = rec.truth
    on = rec.fsr > FSR_THRESHOLD
    assert np.any(on & ~tr.contact), "no false touch in a 30 s recording"
    assert np.any(~on & tr.contact), "no lost touch"
    base = rec.fsr[~tr.contact]
    assert 0.0 < np.median(base) < 0.05  # unloaded baseline + noise, clipped at 0


def test_two_cli_processes_give_identical_files(tmp_path):
    """Bit-identical across processes too (different hash seeds)."""
    import os
    import subprocess
    import sys

    paths = []
    for k in (1, 2):
        out = tmp_path / f"r{k}.h5"
        env = {**os.environ, "PYTHONHASHSEED": str(k)}
        subprocess.run([sys.executable, "-m", "dualgrasp_fg.cli", "simulate", "--object", "book", "--seed", "9",
                        "--rate", "50", "--grasps", "3", "--quiet", "--out", str(out)], check=True, env=env)
        paths.append(out)
    assert recordings_equal(load_recording(paths[0]), load_recording(paths[1]))
