"""Track conditioning: the Kalman gate and the RTS gap filling, against filterpy and against known truth."""

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise

from dualgrasp_fg import Recording
from dualgrasp_fg.condition import (
    ConditionParams,
    _q,
    condition_recording,
    estimate_motion,
    estimate_noise,
    gap_runs,
    shape_residuals,
)
from dualgrasp_fg.errors import ConditioningError


def hand_motion(T, rate, seed, amp=0.15, freq=1.5, diodes=((0, 0), (0, 5), (1, 2))):
    """Tracks [T, 2, 9, 3] of two rigid hands moving smoothly (sums of sinusoids in translation and rotation:
    peak diode accelerations of ~20-30 m/s^2 at the defaults); NaN for the diodes not listed. The diodes sit
    at fixed points of their hand (the wrist wobbles by a few millimetres)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    t = np.arange(T) / rate
    truth = np.full((T, 2, 9, 3), np.nan)
    keep = set(map(tuple, diodes))
    for h in range(2):
        trans = np.zeros((T, 3))
        rotv = np.zeros((T, 3))
        for a in range(3):
            ph = rng.uniform(0, 2 * np.pi, 6)
            f = freq * rng.uniform(0.5, 1.5, 6)
            trans[:, a] = 0.4 * h + sum(amp / 3 * np.sin(2 * np.pi * f[i] * t + ph[i]) for i in range(3))
            rotv[:, a] = sum(0.3 * np.sin(2 * np.pi * f[i] * t + ph[i]) for i in range(3, 6))
        R = Rotation.from_rotvec(rotv).as_matrix()
        local = rng.uniform(-0.08, 0.08, (9, 3))
        for d in range(9):
            if (h, d) in keep:
                p = local[d] + (0.004 * np.sin(2 * np.pi * 0.7 * t)[:, None] if d == 8 else 0.0)
                truth[:, h, d] = trans + np.einsum("tij,tj->ti", R, np.broadcast_to(p, (T, 3)))
    return t, truth


def corrupt(truth, rate, seed, noise=3e-4, outlier_rate=2e-3, n_gaps=12, max_gap_s=0.12):
    """Noisy sightings with gaps and outliers (5-50 mm off) -> (measured, outlier mask, visible mask)."""
    rng = np.random.default_rng(seed + 1000)
    T = truth.shape[0]
    exists = ~np.isnan(truth[..., 0])
    meas = truth + noise * rng.standard_normal(truth.shape)
    vis = exists.copy()
    tracks = np.argwhere(exists.any(axis=0))
    for _ in range(n_gaps):
        h, d = tracks[rng.integers(len(tracks))]
        s = rng.integers(1, T - 1)
        vis[s : s + rng.integers(1, max(2, int(max_gap_s * rate))), h, d] = False
    out = (rng.random(vis.shape) < outlier_rate) & vis
    u = rng.standard_normal(truth.shape)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    meas = np.where(out[..., None], meas + u * rng.uniform(0.005, 0.05, vis.shape + (1,)), meas)
    meas[~vis] = np.nan
    return meas, out, vis


def test_process_noise_is_filterpys():
    for dt in (1 / 480, 1 / 25, 0.013):
        q00, q01, q11 = _q(np.array(dt), 7.0**2)
        Q = Q_discrete_white_noise(dim=2, dt=dt, var=49.0)
        np.testing.assert_allclose([[q00, q01], [q01, q11]], Q, rtol=1e-12)


@pytest.mark.parametrize("model", ["ca", "cv"])
def test_batched_equals_filterpy_reference_with_chunks(model):
    """The batched numpy filter (chunked, one covariance shared by the axes) gives filterpy's KalmanFilter +
    rts_smoother."""
    rate, T = 480.0, 1500
    t, truth = hand_motion(T, rate, seed=3)
    meas, out, vis = corrupt(truth, rate, seed=3, outlier_rate=4e-3, n_gaps=10)
    # an outlier right at a re-acquisition after a long gap, and a jittered clock
    meas[400:600, 0, 0] = np.nan
    meas[600, 0, 0] += [0.03, 0.0, 0.0]
    t = t + np.random.default_rng(0).uniform(-2e-4, 2e-4, T) * (np.arange(T) > 0)
    rec = Recording(t=t, diodes=meas, fsr=None)
    kw = dict(model=model, noise_m=3e-4, jerk_std_m_s3=600.0, accel_std_m_s2=25.0, velocity_std_m_s=2.0)
    fast, rf = condition_recording(rec, ConditionParams(chunk_frames=256, chunk_overlap_frames=160, **kw))
    ref, rr = condition_recording(rec, ConditionParams(backend="filterpy", **kw))
    assert rr.n_rejected >= 3 and rr.n_filled > 20  # the comparison is not empty
    np.testing.assert_array_equal(rf.rejected, rr.rejected)
    np.testing.assert_array_equal(rf.filled, rr.filled)
    np.testing.assert_allclose(fast.diodes, ref.diodes, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(rf.fill_std_m, rr.fill_std_m, rtol=1e-6, equal_nan=True)
    assert rf.rejected[600, 0, 0]


@pytest.mark.parametrize("rate, seed", [(480.0, 0), (480.0, 1), (100.0, 2), (25.0, 3)])
def test_gate_rejects_outliers_not_good_sightings(rate, seed):
    T = int(20 * rate) if rate > 50 else int(100 * rate)
    t, truth = hand_motion(T, rate, seed, diodes=[(h, d) for h in range(2) for d in range(9)])
    acc = np.nanmax(np.abs(np.diff(truth, 2, axis=0))) * rate**2
    assert acc > 15.0  # the motion is fast: the gate must stay open during it
    meas, out, vis = corrupt(truth, rate, seed, n_gaps=60)
    if rate < 50:
        # at 25 Hz a hand moves centimetres in a frame in ways no smooth model predicts, so only gross outliers
        # (reflections far from the glove) can be told from motion: make them so
        off = np.linalg.norm(meas - truth, axis=-1)
        meas = np.where(out[..., None], truth + (meas - truth) * (0.15 / np.where(out, off, 1.0))[..., None], meas)
    _, rep = condition_recording(Recording(t=t, diodes=meas, fsr=None))
    caught = (rep.rejected & out).sum() / out.sum()
    false = (rep.rejected & vis & ~out).sum() / (vis & ~out).sum()
    assert out.sum() > 20
    assert caught >= 0.95, caught
    assert false < 0.01, false


def test_fills_are_within_three_sigma_and_never_cross_long_gaps():
    rate = 480.0
    T = 9600
    t, truth = hand_motion(T, rate, seed=5, diodes=[(h, d) for h in range(2) for d in range(9)])
    meas, out, vis = corrupt(truth, rate, seed=5, n_gaps=150, max_gap_s=0.1)
    p = ConditionParams(max_gap_s=0.04)
    cond, rep = condition_recording(Recording(t=t, diodes=meas, fsr=None), p)
    f = rep.filled
    assert f.sum() > 300
    z = np.abs(cond.diodes[f] - truth[f]) / rep.fill_std_m[f][:, None]
    assert np.mean(z <= 3.0) >= 0.99, np.mean(z <= 3.0)
    limit = int(np.floor(0.04 * rate))
    assert rep.max_gap_frames == limit
    clean = vis & ~rep.rejected
    for h in range(2):
        for d in range(9):
            s, e, inner = gap_runs(clean[:, h, d])
            for a, b, i in zip(s, e, inner):
                filled = rep.filled[a:b, h, d]
                if i and b - a <= limit:
                    assert filled.all()
                else:
                    assert not filled.any(), (h, d, a, b)
    # seen and kept sightings are returned untouched; rejected ones are NaN unless filled
    keep = vis & ~rep.rejected
    np.testing.assert_array_equal(cond.diodes[keep], meas[keep])
    assert np.isnan(cond.diodes[rep.rejected & ~rep.filled]).all()
    assert not (rep.filled & keep).any()
    assert np.isnan(rep.fill_std_m[~f]).all()


def test_leading_and_trailing_gaps_are_not_filled():
    rate, T = 480.0, 800
    t, truth = hand_motion(T, rate, seed=2)
    meas = truth.copy()
    meas[:5, 0, 0] = np.nan
    meas[-5:, 0, 0] = np.nan
    cond, rep = condition_recording(Recording(t=t, diodes=meas, fsr=None))
    assert not rep.filled[:5, 0, 0].any() and not rep.filled[-5:, 0, 0].any()
    assert np.isnan(cond.diodes[:5, 0, 0]).all()


def test_outlier_at_track_start_and_after_reacquisition():
    rate, T = 480.0, 2000
    t, truth = hand_motion(T, rate, seed=8)
    rng = np.random.default_rng(8)
    meas = truth + 3e-4 * rng.standard_normal(truth.shape)
    meas[0, 0, 0] += [0.0, 0.04, 0.0]  # the very first sighting is a reflection
    meas[700:1200, 0, 0] = np.nan  # a long occlusion ...
    meas[1200, 0, 0] += [0.02, 0.02, 0.0]  # ... and the first sighting after it is bad
    cond, rep = condition_recording(Recording(t=t, diodes=meas, fsr=None))
    assert rep.rejected[0, 0, 0] and rep.rejected[1200, 0, 0]
    # a filter that started on the reflection restarts at the next sighting instead of rejecting the good ones
    assert rep.rejected[:, 0, 0].sum() == 2
    # the other tracks: the fused two-sided gate's own false-alarm rate (1e-4 per sighting at p = 0.9999; the
    # hand's fastest moves are where the model is tightest), nothing more
    assert rep.rejected.sum() - 2 <= max(1, 5e-4 * rep.n_seen)


def test_rigid_motion_of_the_world_changes_nothing():
    rate, T = 480.0, 3000
    t, truth = hand_motion(T, rate, seed=4)
    meas, out, vis = corrupt(truth, rate, seed=4, outlier_rate=5e-3)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    moved = meas @ R.T + np.array([1.5, -0.2, 0.8])
    p = ConditionParams(noise_m=3e-4, accel_std_m_s2=25.0, velocity_std_m_s=2.0)
    a, ra = condition_recording(Recording(t=t, diodes=meas, fsr=None), p)
    b, rb = condition_recording(Recording(t=t, diodes=moved, fsr=None), p)
    np.testing.assert_array_equal(ra.rejected, rb.rejected)
    np.testing.assert_array_equal(ra.filled, rb.filled)
    np.testing.assert_allclose(a.diodes @ R.T + np.array([1.5, -0.2, 0.8]), b.diodes, atol=1e-9, equal_nan=True)


def test_noise_and_motion_are_estimated():
    rate, T = 480.0, 4800
    t, truth = hand_motion(T, rate, seed=6, diodes=[(h, d) for h in range(2) for d in range(9)])
    for sigma in (2e-4, 6e-4):
        meas, _, _ = corrupt(truth, rate, seed=6, noise=sigma)
        est = estimate_noise(Recording(t=t, diodes=meas, fsr=None))
        assert abs(est - sigma) / sigma < 0.15, (est, sigma)
    jerk, acc, vel = estimate_motion(Recording(t=t, diodes=truth, fsr=None))
    true_acc = np.linalg.norm(np.diff(truth, 2, axis=0), axis=-1) * rate**2
    assert 0.5 < acc / np.nanpercentile(true_acc, 99) < 1.5
    assert vel >= 2.0 and jerk >= 200.0


def test_report_and_provenance():
    rate, T = 480.0, 1000
    t, truth = hand_motion(T, rate, seed=1)
    meas, out, vis = corrupt(truth, rate, seed=1)
    rec = Recording(t=t, diodes=meas, fsr=None, meta={"source": "x"})
    cond, rep = condition_recording(rec)
    assert rep.rejected.shape == rep.filled.shape == rep.fill_std_m.shape == (T, 2, 9)
    assert rep.rejected.dtype == bool and rep.n_rejected == rep.rejected.sum() and rep.n_filled == rep.filled.sum()
    assert rep.n_seen == vis.sum()
    assert "rejected" in cond.meta["conditioning"] and cond.meta["source"] == "x"
    assert "sightings rejected" in rep.summary()
    with pytest.raises(ValueError):
        rep.filled[0, 0, 0] = True


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(max_gap_s=0.5, reset_gap_s=0.25), "must be shorter than reset_gap_s"),
        (dict(noise_m=-1.0), "noise_m must be a positive"),
        (dict(gate_probability=1.0), "gate_probability"),
        (dict(backend="cuda"), "backend"),
    ],
)
def test_bad_parameters_are_clear(kw, msg):
    with pytest.raises(ConditioningError, match=msg):
        ConditionParams(**kw)


def test_a_recording_with_unseen_diodes_only():
    t = np.arange(50) / 100.0
    rec = Recording(t=t, diodes=np.full((50, 2, 9, 3), np.nan), fsr=None)
    cond, rep = condition_recording(rec)
    assert rep.n_seen == 0 and rep.n_filled == 0 and np.isnan(cond.diodes).all()


# -- on simulated recordings (default noise profile: bursts of 2-6 cm outliers, occlusions, drop-outs, slow drift) --

SIMS = [("drill", 0), ("bottle", 1), ("hammer", 4)]


@pytest.fixture(scope="module")
def simulated():
    import drivers.sim as sim
    out = []
    for obj, seed in SIMS:
        rec = sim.simulate(obj, seed=seed, rate=480.0, grasps=6, noise="default")
        tr = rec.truth
        world = np.einsum("thij,thdj->thdi", tr.world_T_hand[..., :3, :3], tr.hand_diodes) + tr.world_T_hand[:, :, None, :3, 3]
        cond, rep = condition_recording(rec)
        out.append((obj, rec, world, cond, rep))
    return out


def test_simulated_gate(simulated):
    for obj, rec, world, _cond, rep in simulated:
        vis = rec.visible
        off = np.linalg.norm(rec.diodes - world, axis=-1)
        out = vis & (off > 0.01)  # the simulator's outliers are 2-6 cm off; good sightings within ~3 mm
        assert out.sum() > 20, obj
        caught = (rep.rejected & out).sum() / out.sum()
        false = (rep.rejected & vis & ~out).sum() / (vis & ~out).sum()
        assert caught >= 0.95, (obj, caught)
        assert false < 0.01, (obj, false)


def test_simulated_fills(simulated):
    within = []
    for obj, rec, world, cond, rep in simulated:
        f = rep.filled
        assert f.sum() > 50, obj
        z = np.abs(cond.diodes[f] - world[f]) / rep.fill_std_m[f][:, None]
        within.append(np.all(z <= 3.0, axis=1))
        # the simulator's slow 0.4 mm drift of each diode is shared by the frames of a gap and by the sightings
        # around it, so misses come in clumps (one gap of 16 frames where the drift stands at 4 sigma): per
        # recording the fraction varies, seen sightings miss their 3 sigma as often (about 1 %)
        assert within[-1].mean() >= 0.9, obj
        clean = rec.visible & ~rep.rejected
        for h in range(2):
            for d in range(9):
                s, e, inner = gap_runs(clean[:, h, d])
                long_or_open = (e - s > rep.max_gap_frames) | ~inner
                for a, b in zip(s[long_or_open], e[long_or_open]):
                    assert not f[a:b, h, d].any(), (obj, h, d, a, b)
    assert np.concatenate(within).mean() >= 0.97


def test_an_outlier_next_to_a_gap_is_judged_by_the_side_that_knows():
    """Right before a long gap, the backward filter has only just started (its prediction is centimetres
    wide) and the forward filter alone knows where the diode should be: the fused two-sided prediction lets
    it decide. (The earlier rule, 'rejected only if every informed filter flags it', kept such outliers.)"""
    rate, T = 120.0, 1200
    t, truth = hand_motion(T, rate, seed=11, amp=0.05)
    rng = np.random.default_rng(11)
    meas = truth + 3e-4 * rng.standard_normal(truth.shape)
    ks = [200, 500, 800]
    for k in ks:
        meas[k + 1 : k + 45, 0, 0] = np.nan  # a 0.37 s occlusion right after the outlier ...
        meas[k, 0, 0] += [0.0, 0.0, 0.02]  # ... which is 2 cm off
        meas[k + 100 : k + 145, 1, 2] = np.nan  # and the mirror case: an outlier right after a gap
        meas[k + 145, 1, 2] += [0.02, 0.0, 0.0]
    _, rep = condition_recording(Recording(t=t, diodes=meas, fsr=None))
    for k in ks:
        assert rep.rejected[k, 0, 0] and rep.rejected[k + 145, 1, 2]
    assert rep.rejected.sum() - 2 * len(ks) <= max(1, 5e-4 * rep.n_seen)


# -- the hand-shape check (step 0) -------------------------------------------------------------------------


def test_the_shape_check_catches_at_25_hz_what_the_kalman_gate_cannot():
    """At 25 Hz a hand moves centimetres between frames and the per-diode Kalman gate must stay wide; the
    other diodes of the same hand share that motion, so a 5-50 mm outlier still breaks the hand's shape. The
    check catches every outlier twice its threshold (set from the recording's own residuals) that it can judge,
    and none is lost by it that the Kalman gate alone caught."""
    rate = 25.0
    T = int(100 * rate)
    for seed in (3, 4):
        t, truth = hand_motion(T, rate, seed, freq=0.5, diodes=[(h, d) for h in range(2) for d in range(9)])
        meas, out, vis = corrupt(truth, rate, seed, n_gaps=60)
        rec = Recording(t=t, diodes=meas, fsr=None)
        _, alone = condition_recording(rec, ConditionParams(shape_gate=0.0))
        _, rep = condition_recording(rec)
        off = np.linalg.norm(meas - truth, axis=-1)
        big = out & (off > 2 * rep.shape_threshold_m)
        assert 0.003 < rep.shape_threshold_m < 0.01 and big.sum() > 50
        judged = np.isfinite(shape_residuals(meas, t))  # not next to gaps or at the ends
        assert (rep.shape_rejected & big & judged).sum() == (big & judged).sum()
        assert (big & ~judged).sum() <= 0.05 * big.sum()
        caught, caught_alone = ((r.rejected & out).sum() / out.sum() for r in (rep, alone))
        assert caught >= 0.9 and caught_alone < 0.7, (caught, caught_alone)
        assert not (alone.rejected & out & ~rep.rejected).any()
        assert (rep.rejected & vis & ~out).sum() / (vis & ~out).sum() < 0.001
        assert not alone.shape_rejected.any() and np.isinf(alone.shape_threshold_m)
        assert np.all(rep.rejected[rep.shape_rejected])  # part of rejected, so NaN or filled in the output


def test_shape_residuals_judge_only_hands_with_four_diodes():
    rate, T = 100.0, 400
    t, truth = hand_motion(T, rate, seed=2, amp=0.05, diodes=[(0, d) for d in range(4)] + [(1, 0), (1, 1), (1, 2)])
    meas = truth + 2e-4 * np.random.default_rng(2).standard_normal(truth.shape)
    meas[200, 0, 1] += [0.02, 0.0, 0.0]
    r = shape_residuals(meas, t)
    assert np.isnan(r[:, 1]).all()  # three diodes: no verdict
    assert r[200, 0, 1] > 0.015 and np.nanmax(np.delete(r[:, 0], 200, axis=0)) < 0.005
    # two predictions that share no frame are needed: none at the first two and last two frames
    assert np.isnan(r[[0, 1, -2, -1], 0, :4]).all() and np.isfinite(r[[2, -3], 0, :4]).all()


def test_a_good_sighting_next_to_a_gap_and_an_outlier_is_kept():
    """Right after a gap, a sighting's only predictions come from the frames after it; when the next frame is
    an outlier, every one of them is spoiled. The outlier is rejected, the good sighting kept."""
    rate, T = 25.0, 500
    t, truth = hand_motion(T, rate, seed=5, freq=0.5, diodes=[(0, d) for d in range(9)])
    meas = truth + 2e-4 * np.random.default_rng(5).standard_normal(truth.shape)
    meas[[200, 201], 0, 3] = np.nan  # a gap, then a good sighting at 202, an outlier at 203
    meas[203, 0, 3] += [0.0, 0.03, 0.0]
    _, rep = condition_recording(Recording(t=t, diodes=meas, fsr=None))
    assert rep.shape_rejected[203, 0, 3] and not rep.rejected[202, 0, 3]
    assert rep.shape_rejected.sum() == 1


def test_a_quick_turn_of_the_hand_is_not_an_outlier():
    """A wrist turn of 150 degrees in 0.3 s (16 rad/s at its peak), three times in a minute of slow motion: at
    25 Hz every diode's residual grows with its distance from the hand's middle, for a few frames only — too
    few to raise the recording's threshold. The hand's own median residual in those frames keeps them."""
    from scipy.spatial.transform import Rotation

    rate = 25.0
    t = np.arange(int(60 * rate)) / rate
    rng = np.random.default_rng(0)
    local = np.concatenate([rng.uniform(-0.09, 0.09, (5, 3)), rng.uniform(-0.03, 0.03, (4, 3))])  # nails far out
    truth = np.zeros((t.size, 2, 9, 3))
    for h in range(2):
        ang = np.zeros(t.size)
        for start, sign in ((10.0 + 5 * h, 1), (30.0, -1), (45.0, 1)):
            x = np.clip((t - start) / 0.3, 0, 1)
            ang += sign * np.deg2rad(150) * (10 * x**3 - 15 * x**4 + 6 * x**5)
        R = Rotation.from_rotvec(ang[:, None] * np.array([1.0, 0, 0])).as_matrix()
        move = 0.4 * h + 0.05 * np.sin(2 * np.pi * 0.2 * t)[:, None] * np.array([1, 0.5, 0.2])
        truth[:, h] = move[:, None, :] + np.einsum("tij,dj->tdi", R, local)
    meas = truth + 2e-4 * np.random.default_rng(2).standard_normal(truth.shape)
    rec = Recording(t=t, diodes=meas, fsr=None)
    r = shape_residuals(meas, t)
    _, rep = condition_recording(rec)
    assert np.nanmax(r) > 2 * rep.shape_threshold_m  # the turn does break the straight-line prediction ...
    assert rep.shape_rejected.sum() == 0  # ... for the whole hand at once
    meas[int(31 * rate), 0, 2] += [0.0, 0.0, 0.03]  # an outlier in slow motion is still caught
    _, rep = condition_recording(Recording(t=t, diodes=meas, fsr=None))
    assert rep.shape_rejected[int(31 * rate), 0, 2] and rep.shape_rejected.sum() == 1


@pytest.fixture(scope="module")
def simulated_25hz():
    import drivers.sim as sim
    out = []
    for obj, seed in SIMS[:2]:
        rec = sim.simulate(obj, seed=seed, rate=25.0, duration=60, noise="default")
        tr = rec.truth
        world = np.einsum("thij,thdj->thdi", tr.world_T_hand[..., :3, :3], tr.hand_diodes) + tr.world_T_hand[:, :, None, :3, 3]
        out.append((obj, rec, world, condition_recording(rec)[1], condition_recording(rec, ConditionParams(shape_gate=0))[1]))
    return out


def test_simulated_gate_at_the_papers_25_hz(simulated_25hz):
    """The paper's system ran at 25 Hz; the simulator's reflections (2-6 cm) are caught there too."""
    for obj, rec, world, rep, alone in simulated_25hz:
        vis = rec.visible
        out = vis & (np.linalg.norm(rec.diodes - world, axis=-1) > 0.01)
        assert out.sum() > 20, obj
        caught = (rep.rejected & out).sum() / out.sum()
        false = (rep.rejected & vis & ~out).sum() / (vis & ~out).sum()
        assert caught >= 0.95, (obj, caught)
        assert false < 0.01, (obj, false)
        assert (alone.rejected & out).sum() / out.sum() < 0.8, obj  # the Kalman gate alone does not
