"""Glove calibration (Section III-B.3): nail-diode-to-contact offsets from table touches."""

import numpy as np
import pytest

from dualgrasp_fg import CalibrationSession
from dualgrasp_fg.calibration import DEFAULT_OFFSETS, RECOMMENDED_PRESSES, GloveCalibration, calibrate, offset_error_m
from dualgrasp_fg.errors import CalibrationError, EvaluationError

RATE = 200.0


def touch_session(offsets, plane=(0.1, -0.05, 1.0, -0.8), touches=3, noise=2e-4, skip=(), seed=0, with_plane=True):
    """Each finger of each hand presses ``touches`` times on a tilted plane; its nail sits ``offsets`` above it
    along the normal while pressing (0.4 s), 3 cm above in between. ``skip``: (hand, finger) that never touch."""
    rng = np.random.default_rng(seed)
    pl = np.asarray(plane, float)
    n = pl[:3] / np.linalg.norm(pl[:3])
    d = pl[3] / np.linalg.norm(pl[:3])
    T = int(RATE * (0.3 + 5 * touches * 0.8))
    t = np.arange(T) / RATE
    diodes = np.full((T, 2, 9, 3), np.nan)
    fsr = 0.02 + 0.01 * rng.standard_normal((T, 2, 5))
    base = -d * n  # a point on the plane
    u = np.cross(n, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    for h in range(2):
        for f in range(5):
            # fingers hover 3 cm above the plane unless pressing
            spot = base + (0.1 * h + 0.02 * f) * u
            diodes[:, h, f] = spot + 0.03 * n
        for r in range(5, 9):
            diodes[:, h, r] = base + 0.1 * h * u + (0.05 + 0.01 * r) * n
        k = int(0.3 * RATE)
        for f in range(5):
            for j in range(touches):
                a, b = k, k + int(0.4 * RATE)
                k = b + int(0.4 * RATE)
                if (h, f) in skip:
                    continue
                spot = base + (0.1 * h + 0.02 * f) * u + 0.01 * j * w
                diodes[a:b, h, f] = spot + offsets[h, f] * n
                fsr[a:b, h, f] += 0.8
    diodes = diodes + noise * rng.standard_normal(diodes.shape)
    diodes[rng.random((T, 2, 9)) < 0.05] = np.nan  # occlusions
    return CalibrationSession(t=t, diodes=diodes, fsr=fsr, plane=pl if with_plane else None)


def true_offsets(seed=1):
    return np.random.default_rng(seed).uniform(0.008, 0.014, (2, 5))


def test_offsets_are_recovered_on_a_tilted_plane():
    truth = true_offsets()
    cal = calibrate(touch_session(truth))
    assert isinstance(cal, GloveCalibration)
    assert offset_error_m(cal, truth) < 1e-4
    assert np.all(cal.n_touches == 3)
    # three touches is a short session: one note says so, with the standard errors and what to do
    assert len(cal.notes) == 1 and cal.notes[0].startswith(
        f"10 of 10 calibrated fingers have fewer than the recommended {RECOMMENDED_PRESSES} touches (3-3)")
    assert "standard errors are" in cal.notes[0] and "rounds of thumb-to-little presses" in cal.notes[0]
    full = calibrate(touch_session(truth, touches=RECOMMENDED_PRESSES))
    assert full.notes == () and np.all(full.n_touches == RECOMMENDED_PRESSES)
    # std is the touches' scatter: each touch's median of many frames of 0.2 mm noise varies by far less
    assert np.all(cal.std > 0) and np.all(cal.std < 1e-4)
    assert np.all(np.abs(cal.offsets - truth) < 5 * cal.stderr)
    np.testing.assert_allclose(np.linalg.norm(cal.plane[:3]), 1.0)


def test_a_false_touch_in_the_air_is_not_a_press():
    truth = true_offsets(4)
    s = touch_session(truth)
    fsr = np.array(s.fsr)
    # the right index's FSR reads a touch for 0.1 s between two presses, the finger 3 cm above the table
    k = int(0.3 * RATE) + 3 * int(0.8 * RATE) + int(0.5 * RATE)  # 0.1 s after the first index press ends
    fsr[k:k + int(0.1 * RATE), 1, 1] += 0.8
    pl = np.asarray(s.plane) / np.linalg.norm(np.asarray(s.plane)[:3])
    z = np.asarray(s.diodes)[k:k + 20, 1, 1]
    assert np.all(np.isnan(z[:, 0]) | (z @ pl[:3] + pl[3] > 0.02))  # the nail is in the air meanwhile
    cal = calibrate(CalibrationSession(t=s.t, diodes=s.diodes, fsr=fsr, plane=s.plane))
    assert abs(cal.offsets[1, 1] - truth[1, 1]) < 1e-4
    assert cal.n_touches[1, 1] == 3 and cal.std[1, 1] < 1e-4
    # a false touch half as long as a press (0.2 s against 0.4 s) is left out by its value, 3 cm off the others
    fsr[k:k + int(0.2 * RATE), 1, 1] += 0.8
    cal = calibrate(CalibrationSession(t=s.t, diodes=s.diodes, fsr=fsr, plane=s.plane))
    assert abs(cal.offsets[1, 1] - truth[1, 1]) < 1e-4


def test_a_plane_given_separately_and_a_flipped_normal():
    truth = true_offsets(2)
    s = touch_session(truth, with_plane=False)
    with pytest.raises(CalibrationError, match="no table plane; give its equation a,b,c,d"):
        calibrate(s)
    a = calibrate(s, plane=(0.1, -0.05, 1.0, -0.8))
    b = calibrate(s, plane=(-0.2, 0.1, -2.0, 1.6))  # the same plane, scaled and flipped
    np.testing.assert_allclose(a.offsets, b.offsets, atol=1e-12)
    assert offset_error_m(a, truth) < 1e-4
    with pytest.raises(CalibrationError, match="plane normal"):
        calibrate(s, plane=(0, 0, 0, 1))


def test_a_finger_that_never_touches_falls_back_to_the_default():
    truth = true_offsets(3)
    cal = calibrate(touch_session(truth, skip={(1, 4), (0, 2)}))
    assert cal.offsets[1, 4] == DEFAULT_OFFSETS[1, 4] and cal.offsets[0, 2] == DEFAULT_OFFSETS[0, 2]
    assert cal.n_touches[1, 4] == 0 and np.isnan(cal.std[1, 4]) and np.isnan(cal.stderr[1, 4])
    assert any(n.startswith("right little: never touches") and "11.0 mm is used" in n for n in cal.notes)
    assert any(n.startswith("left middle: never touches") for n in cal.notes)
    ok = np.ones((2, 5), bool)
    ok[1, 4] = ok[0, 2] = False
    assert np.max(np.abs(cal.offsets - truth)[ok]) < 1e-4


def test_wrong_plane_or_units_are_caught():
    truth = true_offsets(4)
    s = touch_session(truth)
    with pytest.raises(CalibrationError, match=r"the left thumb nail diode is .* mm from the table plane .* check the plane"):
        calibrate(s, plane=(0.1, -0.05, 1.0, -0.7))  # 10 cm off


def test_contacts_can_be_given_and_fsr_is_needed_otherwise():
    truth = true_offsets(5)
    s = touch_session(truth)
    from dualgrasp_fg.timeline import detect_contacts

    contacts = detect_contacts(s)
    nofsr = CalibrationSession(t=s.t, diodes=s.diodes, fsr=None, plane=s.plane)
    with pytest.raises(CalibrationError, match="has no FSR readings, so the touches cannot be found"):
        calibrate(nofsr)
    cal = calibrate(nofsr, contacts=contacts)
    assert offset_error_m(cal, truth) < 1e-4
    with pytest.raises(CalibrationError, match=r"contacts must have shape"):
        calibrate(nofsr, contacts=contacts[:10])


def test_offset_error_is_the_max_over_fingers():
    truth = np.full((2, 5), 0.01)
    est = truth.copy()
    est[0, 1] += 0.002
    est[1, 3] -= 0.0005
    assert offset_error_m(est, truth) == pytest.approx(0.002)
    with pytest.raises(EvaluationError, match="shape"):
        offset_error_m(est[:1], truth)
    with pytest.raises(EvaluationError, match="no ground truth"):
        offset_error_m(est, object())


@pytest.mark.parametrize("obj, seed", [("bottle", 1), ("book", 3), ("drill", 5)])
def test_on_simulated_sessions(obj, seed):
    import drivers.sim as sim
    free = sim.simulate(obj, seed=seed, grasps=2, noise="noise-free")
    assert offset_error_m(calibrate(free.calibration), free) < 1e-6
    low = sim.simulate(obj, seed=seed, grasps=2, noise="low")
    assert offset_error_m(calibrate(low.calibration), low) < 0.0005
    rec = sim.simulate(obj, seed=seed, grasps=2, noise="default")
    cal = calibrate(rec.calibration)
    err = np.abs(cal.offsets - rec.truth.diode_offsets)
    # the default profile changes the pad by 0.3 mm press to press and carries a slow 0.4 mm diode error;
    # the recommended 12 rounds of presses average them to about 0.15 mm rms per finger
    assert np.all(cal.n_touches == RECOMMENDED_PRESSES) and cal.notes == ()
    assert err.mean() < 0.0003
    assert err.max() < 0.0005
    assert np.all(err < 4 * cal.stderr)


def test_the_simulated_session_presses_in_rounds():
    """The recommended protocol (and the simulator's default): rounds of thumb-to-little presses, so that a
    finger's presses are a round apart; ``calibration_interleaved=False`` gives the finger-by-finger order."""
    import drivers.sim as sim
    from dualgrasp_fg._arrays import runs as _runs
    from dualgrasp_fg.timeline import detect_contacts

    def order(rec):
        c = detect_contacts(rec.calibration)
        starts = sorted((int(_runs(c[:, 0, f])[0][k]), f) for f in range(5) for k in range(len(_runs(c[:, 0, f])[0])))
        return [f for _, f in starts]

    rounds = sim.simulate("bottle", seed=2, rate=60, grasps=1, noise="noise-free")
    assert order(rounds) == list(range(5)) * RECOMMENDED_PRESSES
    blocks = sim.simulate("bottle", seed=2, rate=60, grasps=1, noise="noise-free", calibration_presses=3,
                          calibration_interleaved=False)
    assert order(blocks) == [f for f in range(5) for _ in range(3)]
