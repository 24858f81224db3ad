"""FSR contacts and the grasp timeline (eqs. 1-2, A5): hand-made signals, every reported failure, metrics."""

import dataclasses

import numpy as np
import pytest

from dualgrasp_fg import GroundTruth, Recording, TrueGrasp
from dualgrasp_fg.errors import EvaluationError, TimelineError
from dualgrasp_fg.timeline import (
    ContactParams,
    TimelineParams,
    build_timeline,
    contact_f1,
    contact_thresholds,
    detect_contacts,
    grasp_boundary_error_s,
    match_grasps,
    timeline_from_truth,
)

RATE = 480.0
FOUR = (0, 1, 2, 3)


def contacts_of(T, grasps, rate=RATE):
    """[T, 2, 5] bool from (hand, t_start, t_end, fingers) in seconds."""
    c = np.zeros((T, 2, 5), bool)
    for h, a, b, fingers in grasps:
        for f in fingers:
            c[int(round(a * rate)) : int(round(b * rate)), h, f] = True
    return c


def fsr_from(contacts, seed=0, gain=1.0, offset=0.0, noise=0.01, spikes=0, dropouts=0, rate=RATE):
    """FSR readings for true contacts: baseline + per-channel grip level, a 5 ms rise, white noise, spikes
    (false touches of 2-10 ms) and brief drop-outs (10-40 ms) inside contacts."""
    rng = np.random.default_rng(seed)
    from scipy.ndimage import uniform_filter1d

    T = contacts.shape[0]
    level = rng.uniform(0.5, 1.0, (1, 2, 5))
    x = uniform_filter1d(contacts.astype(float), size=max(1, int(0.005 * rate)), axis=0) * level
    c = contacts.copy()
    for _ in range(dropouts):
        idx = np.argwhere(c)
        if len(idx) == 0:
            break
        k, h, f = idx[rng.integers(len(idx))]
        x[k : k + int(rng.uniform(0.01, 0.04) * rate), h, f] = 0.0
    for _ in range(spikes):
        k, h, f = rng.integers(T), rng.integers(2), rng.integers(5)
        x[k : k + max(1, int(rng.uniform(0.002, 0.01) * rate)), h, f] += 0.8
    x = 0.03 * rng.random((1, 2, 5)) + x + noise * rng.standard_normal(x.shape)
    return offset + gain * x


def rec_with(contacts, fsr=None, rate=RATE, source="hand-made"):
    T = contacts.shape[0]
    return Recording(t=np.arange(T) / rate, diodes=np.full((T, 2, 9, 3), 0.5), fsr=fsr_from(contacts) if fsr is None else fsr,
                     meta={"source": source})


NORMAL = [(0, 1.0, 4.0, FOUR), (1, 3.5, 6.5, FOUR + (4,)), (0, 6.0, 9.0, FOUR)]


# -- contacts ----------------------------------------------------------------------------------------------


def test_contacts_from_noisy_fsr_with_spikes_and_dropouts():
    T = int(10 * RATE)
    truth = contacts_of(T, NORMAL)
    rec = rec_with(truth, fsr_from(truth, seed=1, spikes=30, dropouts=6))
    c = detect_contacts(rec)
    assert c.shape == (T, 2, 5) and c.dtype == bool
    assert contact_f1(c, truth) >= 0.99
    # every spike is gone: no contact run shorter than the minimum duration
    from dualgrasp_fg._arrays import runs as _runs

    for h in range(2):
        for f in range(5):
            s, e = _runs(c[:, h, f])
            assert np.all(e - s >= int(0.04 * RATE))
    # the true touches are each found once (drop-outs bridged, spikes dropped)
    assert sum(_runs(c[:, h, f])[0].size for h in range(2) for f in range(5)) == sum(len(g[3]) for g in NORMAL)


def test_derived_thresholds_do_not_depend_on_units_or_gain():
    T = int(10 * RATE)
    truth = contacts_of(T, NORMAL)
    raw = fsr_from(truth, seed=2, spikes=10)
    a = detect_contacts(rec_with(truth, raw))
    b = detect_contacts(rec_with(truth, 4096.0 * raw + 100.0))  # a 12-bit ADC with an offset
    np.testing.assert_array_equal(a, b)


def test_given_thresholds_are_used_and_checked():
    T = int(10 * RATE)
    truth = contacts_of(T, NORMAL)
    rec = rec_with(truth, fsr_from(truth, seed=3, noise=0.0))
    th = contact_thresholds(rec, ContactParams(on_threshold=0.3, off_threshold=0.1))
    assert np.all(th.on == 0.3) and np.all(th.off == 0.1) and np.isnan(th.baseline).all()
    # absurd thresholds give no contact at all
    assert not detect_contacts(rec, ContactParams(on_threshold=5.0, off_threshold=4.0)).any()
    with pytest.raises(TimelineError, match="off_threshold .* is above on_threshold"):
        contact_thresholds(rec, ContactParams(on_threshold=0.1, off_threshold=0.3))
    with pytest.raises(TimelineError, match=r"one number or a \[2, 5\] array"):
        contact_thresholds(rec, ContactParams(on_threshold=np.ones(3)))


def test_a_finger_that_never_touches_has_no_contacts_and_a_note():
    T = int(10 * RATE)
    truth = contacts_of(T, NORMAL)
    rec = rec_with(truth, fsr_from(truth, seed=4))  # left little never touches in NORMAL
    th = contact_thresholds(rec)
    assert not np.isfinite(th.on[0, 4])
    assert any("L_FSR_LITTLE" in n and "no contacts" in n for n in th.notes)
    assert not detect_contacts(rec)[:, 0, 4].any()


def test_no_fsr_is_a_clear_error():
    rec = Recording(t=np.arange(20) / RATE, diodes=np.full((20, 2, 9, 3), 0.5), fsr=None, meta={"source": "a.c3d"})
    with pytest.raises(TimelineError, match="recording a.c3d: has no FSR readings"):
        detect_contacts(rec)


# -- the timeline ------------------------------------------------------------------------------------------


def build(grasps, seconds=10.0, params=None, source="hand-made"):
    T = int(seconds * RATE)
    c = contacts_of(T, grasps)
    return build_timeline(rec_with(c, source=source), c, params)


def test_a_normal_exploration():
    tl = build(NORMAL)
    assert [(g.hand, g.start, g.end) for g in tl.grasps] == [(0, 480, 1920), (1, 1680, 3120), (0, 2880, 4320)]
    assert tl.grasps[1].fingers == ("thumb", "index", "middle", "ring", "little")
    assert [(o.first, o.second, o.start, o.end) for o in tl.overlaps] == [(0, 1, 1680, 1920), (1, 2, 2880, 3120)]
    assert tl.held.sum() == 4320 - 480 and tl.held[480] and not tl.held[479] and not tl.held[4320]
    assert tl.problems == () and tl.dropped == ()


def test_a_finger_lifted_briefly_keeps_one_grasp_and_three_fingers_are_not_a_grasp():
    T = int(10 * RATE)
    c = contacts_of(T, NORMAL)
    c[1000:1010, 0, 2] = False  # 21 ms: the grasp goes on
    c[:, 1, 3] = False  # the right hand's ring lifts for good: thumb + index, middle, little still grasp
    tl = build_timeline(rec_with(c), c)
    assert len(tl.grasps) == 3 and tl.grasps[0].end == 1920
    c[:, 1, 4] = False  # now thumb + 2 fingers: not a grasp (A5), and the chain breaks
    with pytest.raises(TimelineError, match="breaks"):
        build_timeline(rec_with(c), c)


def test_handover_without_overlap_names_grasps_time_and_frame():
    with pytest.raises(TimelineError) as e:
        build([(0, 1.0, 4.0, FOUR), (1, 4.2, 7.0, FOUR)], source="demo.h5")
    msg = str(e.value)
    assert msg.startswith("recording demo.h5: the chain of grasps breaks between grasp 0 (left hand")
    assert "handover without overlap" in msg
    assert "left hand let go at t=4.000 s (frame 1920)" in msg and "0.200 s before the right hand" in msg
    assert "grasp 1 (right hand, from t=4.200 s, frame 2016)" in msg
    assert "on_break='longest'" in msg


def test_handover_with_too_short_an_overlap():
    with pytest.raises(TimelineError, match=r"too short an overlap: both hands hold for only 9 frame\(s\) \(0.019 s"):
        build([(0, 1.0, 4.0, FOUR), (1, 3.98125, 7.0, FOUR)])


def test_object_put_down_and_picked_up_again():
    with pytest.raises(TimelineError, match=r"object put down and picked up again: no hand holds it from t=4.000 s "
                                            r"\(frame 1920\) to t=6.500 s \(frame 3120\), 2.50 s"):
        build([(0, 1.0, 4.0, FOUR), (1, 6.5, 9.0, FOUR)])


def test_both_hands_let_go():
    grasps = [(0, 1.0, 3.0, FOUR), (1, 2.5, 5.0, FOUR), (1, 5.4, 8.0, FOUR)]
    with pytest.raises(TimelineError, match=r"both hands let go: no hand holds the object from t=5.000 s \(frame 2400\) "
                                            r"until the right hand grasps again at t=5.400 s"):
        build(grasps)


def test_a_grasp_too_short_to_use():
    # alone: dropped with a note
    tl = build(NORMAL + [(1, 9.3, 9.35, FOUR)])
    assert len(tl.grasps) == 3 and len(tl.dropped) == 1
    assert any("lasts 0.050 s, shorter than min_grasp_s=0.1 s: too short to use, dropped" in p for p in tl.problems)
    # when it was the only link, the chain break says so
    with pytest.raises(TimelineError, match=r"in between, a grasp \(right hand, t=3.900-3.950 s, frames 1872-1896\) "
                                            "was too short to use"):
        build([(0, 1.0, 4.0, FOUR), (1, 3.9, 3.95, FOUR), (0, 4.2, 7.0, FOUR)], params=TimelineParams(put_down_s=5.0))
    # nothing usable at all
    with pytest.raises(TimelineError, match="no usable grasp: the longest, .* too short to use"):
        build([(0, 1.0, 1.05, FOUR)])


def test_no_grasp_at_all():
    with pytest.raises(TimelineError, match=r"no grasp found: in no frame do a hand's thumb and at least 3 other fingers touch"):
        build([(0, 1.0, 4.0, (0, 1, 2))])


def test_same_hand_regrasp_while_the_other_hand_holds():
    grasps = [(0, 1.0, 8.0, FOUR), (1, 2.0, 3.0, FOUR), (1, 4.0, 6.0, FOUR), (0, 8.5, 9.5, FOUR)]
    tl = build(grasps, params=TimelineParams(on_break="longest"))
    assert [(g.hand, g.start) for g in tl.grasps] == [(0, 480), (1, 1920)]
    assert tl.dropped[0].start == 960
    assert any("right hand let go and grasped again at t=4.000 s (frame 1920) while the left hand held throughout" in p
               for p in tl.problems)
    # and without the later break, the whole chain is valid
    tl = build(grasps[:3])
    assert len(tl.grasps) == 2 and len(tl.overlaps) == 1 and tl.overlaps[0].start == 1920


def test_on_break_longest_keeps_the_longest_part_and_says_so():
    grasps = [(0, 0.5, 1.5, FOUR), (1, 1.2, 2.0, FOUR), (0, 4.0, 5.0, FOUR), (1, 4.8, 6.0, FOUR), (0, 5.5, 7.0, FOUR)]
    tl = build(grasps, params=TimelineParams(on_break="longest"))
    assert [g.start for g in tl.grasps] == [1920, 2304, 2640] and [g.index for g in tl.grasps] == [0, 1, 2]
    assert any("object put down and picked up again" in p for p in tl.problems)
    assert any("2 grasp(s) from t=0.500 s to t=2.000 s" in p and "not used" in p for p in tl.problems)
    assert tl.held[1920] and not tl.held[1000]


def test_grasps_cut_by_the_recording_are_noted():
    tl = build([(0, 0.0, 4.0, FOUR), (1, 3.5, 10.0, FOUR)])
    assert any("starts at the first frame" in p for p in tl.problems)
    assert any("ends at the last frame" in p for p in tl.problems)


def test_bad_inputs():
    T = int(2 * RATE)
    c = contacts_of(T, NORMAL[:1])
    rec = rec_with(c)
    with pytest.raises(TimelineError, match=r"contacts must have shape \[960, 2, 5\]"):
        build_timeline(rec, c[:, :, :4])
    with pytest.raises(TimelineError, match="on_break must be"):
        build_timeline(rec, c, TimelineParams(on_break="ignore"))


# -- metrics -----------------------------------------------------------------------------------------------


def truth_for(T, grasps, rate=RATE):
    contact = contacts_of(T, grasps, rate)
    tg = []
    for h, a, b, fingers in grasps:
        tg.append(TrueGrasp(h, int(round(a * rate)), int(round(b * rate)), tuple(f in fingers for f in range(5)), "body",
                            np.zeros((5, 3)), np.zeros((9, 3))))
    eye = np.broadcast_to(np.eye(4), (T, 4, 4))
    return GroundTruth(eye, np.broadcast_to(np.eye(4), (T, 2, 4, 4)), np.zeros((T, 2, 9, 3)), contact, tuple(tg),
                       np.full((2, 5), 0.011), "box", ("body",))


def test_contact_f1_counts():
    truth = np.zeros((10, 2, 5), bool)
    truth[:4, 0, 0] = True
    det = np.zeros_like(truth)
    det[2:6, 0, 0] = True  # TP 2, FP 2, FN 2
    assert contact_f1(det, truth) == pytest.approx(0.5)
    assert contact_f1(truth, truth) == 1.0
    assert contact_f1(np.zeros_like(truth), np.zeros_like(truth)) == 1.0
    with pytest.raises(EvaluationError, match="shape"):
        contact_f1(det[:5], truth)


def test_boundary_error_and_matching():
    T = int(10 * RATE)
    truth = truth_for(T, NORMAL)
    rec = dataclasses.replace(rec_with(truth.contact), truth=truth)
    shifted = [(0, 1.0 + 2 / RATE, 4.0, FOUR), (1, 3.5, 6.5 - 4 / RATE, FOUR + (4,)), (0, 6.0, 9.0, FOUR)]
    tl = build(shifted)
    m = match_grasps(tl, rec)
    assert m.pairs == ((0, 0), (1, 1), (2, 2)) and m.missed == () and m.spurious == ()
    np.testing.assert_allclose(m.start_error_s * RATE, [2, 0, 0], atol=1e-6)
    np.testing.assert_allclose(m.end_error_s * RATE, [0, -4, 0], atol=1e-6)
    assert grasp_boundary_error_s(tl, rec) == pytest.approx(6 / RATE / 6)
    # a perfect front end: the truth's own timeline
    assert grasp_boundary_error_s(timeline_from_truth(rec), rec) == 0.0
    # a missed grasp is reported, not averaged
    tl2 = build(NORMAL[:2] + [(0, 6.0, 6.5, FOUR)], params=TimelineParams())
    m2 = match_grasps(tl2, rec)
    assert m2.missed == () and len(m2.pairs) == 3
    tl3 = dataclasses.replace(tl, grasps=tl.grasps[:2], overlaps=tl.overlaps[:1])
    m3 = match_grasps(tl3, rec)
    assert m3.missed == (2,) and len(m3.pairs) == 2


# -- on simulated recordings (default noise profile: FSR noise, 2 ms edge jitter, false touches, drop-outs) --


@pytest.fixture(scope="module")
def simulated():
    import drivers.sim as sim
    return [sim.simulate(obj, seed=seed, rate=480.0, grasps=8, noise="default", calibration=False)
            for obj, seed in (("orange", 2), ("book", 3), ("phone", 6), ("drill", 7))]


def test_simulated_contacts_and_grasp_boundaries(simulated):
    errors = []
    for rec in simulated:
        c = detect_contacts(rec)
        assert contact_f1(c, rec) >= 0.98
        tl = build_timeline(rec, c)
        m = match_grasps(tl, rec)
        assert len(tl.grasps) == len(rec.truth.grasps) and m.missed == () and m.spurious == ()
        assert grasp_boundary_error_s(tl, rec) <= 2.0 / rec.rate
        errors.append(np.abs(np.r_[m.start_error_s, m.end_error_s]) * rec.rate)
    frames = np.round(np.concatenate(errors))
    # the simulator shifts each FSR edge by N(0, 2 ms), about a frame: the latest of four fingers' touch-downs
    # starts a grasp, so a few boundaries land 3 frames off
    assert np.mean(frames <= 2) >= 0.9 and frames.max() <= 4


# -- properties --------------------------------------------------------------------------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), gain=st.floats(0.01, 1000.0), offset=st.floats(-10.0, 10.0))
def test_contacts_are_symmetric_in_time_and_blind_to_gain_and_offset(seed, gain, offset):
    T = int(4 * RATE)
    truth = contacts_of(T, [(0, 0.5, 2.0, FOUR), (1, 1.5, 3.5, FOUR + (4,))])
    fsr = fsr_from(truth, seed=seed, spikes=5, dropouts=2)
    a = detect_contacts(fsr, rate=RATE)
    b = detect_contacts(fsr[::-1].copy(), rate=RATE)[::-1]
    c = detect_contacts(gain * fsr + offset, rate=RATE)
    np.testing.assert_array_equal(a, b)
    assert np.mean(a != c) < 1e-3  # the same up to rounding at a threshold
    assert contact_f1(a, truth) > 0.97


def test_a_timeline_checks_its_own_structure():
    """Grasps inside the recording in time order, two-hand states joining consecutive grasps inside both; a chain
    that breaks is left to the estimators' ``require_chain``, which names it (and, for the SVD chain, same-hand
    neighbours)."""
    from dualgrasp_fg.errors import EstimationError, TimelineError
    from dualgrasp_fg.estimate._common import require_chain
    from dualgrasp_fg.timeline import HandGrasp, Timeline, TwoHandState

    rec = Recording(t=np.arange(100) / 100.0, diodes=np.zeros((100, 2, 9, 3)), fsr=None, meta={"source": "rec"})

    T = 100
    t = np.arange(T) / 100.0
    held = np.ones(T, bool)
    g0, g1 = HandGrasp(0, 0, 0, 60, ("thumb",)), HandGrasp(1, 1, 50, 100, ("thumb",))
    ok = Timeline((g0, g1), (TwoHandState(0, 0, 1, 50, 60),), np.zeros((T, 2, 5), bool), held, t)
    require_chain(rec, ok, states=True)
    with pytest.raises(TimelineError, match="outside the recording's 100 frames"):
        Timeline((g0, dataclasses.replace(g1, end=120)), (), None, held, t)
    with pytest.raises(TimelineError, match="not in time order"):
        Timeline((g1, g0), (), None, held, t)
    with pytest.raises(TimelineError, match="not inside both grasps 0 and 1"):
        Timeline((g0, g1), (TwoHandState(0, 0, 1, 40, 60),), None, held, t)
    with pytest.raises(TimelineError, match="joins grasps 0 and 2"):
        Timeline((g0, g1), (TwoHandState(0, 0, 2, 50, 60),), None, held, t)
    with pytest.raises(TimelineError, match=r"contacts must be \[T, 2, 5\]"):
        Timeline((g0, g1), (), np.zeros((T, 2, 4), bool), held, t)
    with pytest.raises(TimelineError, match="one length"):
        Timeline((g0,), (), None, held[:50], t)
    broken = Timeline((g0, dataclasses.replace(g1, start=70)), (), None, held, t)
    with pytest.raises(EstimationError, match="rec: chain break: grasp 0"):
        require_chain(rec, broken)
    same = Timeline((g0, dataclasses.replace(g1, hand=0)), (TwoHandState(0, 0, 1, 50, 60),), None, held, t)
    require_chain(rec, same)
    with pytest.raises(EstimationError, match="both by the left hand"):
        require_chain(rec, same, states=True)
    with pytest.raises(EstimationError, match="1 two-hand states"):
        require_chain(rec, Timeline((g0, g1, dataclasses.replace(g0, index=2, start=90, end=100)),
                                    (TwoHandState(0, 0, 1, 50, 60),), None, held, t), states=True)
