"""The kinematic grasp timeline (the diodes alone): on a hand-built two-hand recording whose physics the test
states itself, on a short simulated recording with its FSR channels dropped, bad input, the command line, and
the real recordings."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from dualgrasp_fg import Recording, save_recording
from dualgrasp_fg.cli import main
from dualgrasp_fg.errors import TimelineError
from dualgrasp_fg.geometry import interp_poses, make_pose, so3_exp, transform_points
from dualgrasp_fg.timeline import Timeline, grasp_boundary_error_s, match_grasps
from dualgrasp_fg.timeline_kinematic import KinematicParams, kinematic_signals, kinematic_timeline

# a hand: five nails, three back diodes, the wrist (hand frame, m); the nails open 2 cm off the object
BACK = np.array([[0.02, 0.03, 0.0], [0.02, -0.03, 0.0], [-0.03, 0.0, 0.0]])
CLOSED = np.array([[0.06, -0.04, -0.05], [0.09, 0.025, -0.04], [0.095, 0.005, -0.04], [0.09, -0.015, -0.04],
                   [0.08, -0.03, -0.04]])
OPEN = CLOSED + np.array([[0.0, -0.02, 0.0], [0.0, 0.0, 0.02], [0.0, 0.0, 0.02], [0.0, 0.0, 0.02], [0.0, 0.0, 0.02]])
WRIST = np.array([-0.07, 0.0, 0.01])


def _step(x):
    """A smooth step from 0 (x <= 0) to 1 (x >= 1)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _bump(t, s, e, ramp):
    """1 on [s, e), ramping over ``ramp`` s before s and after e."""
    return _step((t - (s - ramp)) / ramp) * (1 - _step((t - e) / ramp))


def _object(t):
    """The object: still until 1.2 s, then carried along a curve and turned, still again from 5.2 s."""
    u = _step((t - 1.2) / 4.0)
    p = np.stack([0.25 * u, 0.1 * np.sin(np.pi * u), 0.8 + 0.15 * np.sin(np.pi * u)], -1)
    R = so3_exp(np.stack([0.6 * u, 0.3 * u, np.zeros_like(u)], -1))
    return make_pose(R, p)


def synthetic(free_hand=False, tail_slide=False, rate=100.0, noise=0.0003, seed=0) -> Recording:
    """Two hands take turns holding an object (left 1.0-3.5 s, right 3.0-5.5 s, a 0.5 s handover). A holding
    hand is fixed to the object with its nails closed; outside its grasp it opens while it backs 10 cm off
    (0.6 s), then stays still. With ``free_hand`` the right hand also closes while away (1.5-2.4 s) and moves 20 cm with that fixed
    shape, against the holding left hand: a free hand, not a grasp. With ``tail_slide`` the recording lasts 7 s
    and the left hand, away and open, slides 20 cm with that fixed shape from 5.8 to 6.6 s."""
    t = np.arange(0.0, 7.0 if tail_slide else 6.0, 1.0 / rate)
    W = _object(t)
    grips = [make_pose(so3_exp(np.array([np.pi / 2, 0, 0])), [0.0, 0.06, 0.0]),
             make_pose(so3_exp(np.array([-np.pi / 2, 0, 0])), [0.0, -0.06, 0.0])]
    spans = [(1.0, 3.5), (3.0, 5.5)]
    back = make_pose(np.eye(3), [0.0, 0.0, 0.10])
    diodes = np.empty((t.size, 2, 9, 3))
    for h, (s, e) in enumerate(spans):
        attach = _bump(t, s, e, 0.6)
        close = attach  # the fingers close as the hand reaches the object, and open as it backs off
        away = _object(np.clip(t, s - 0.6, e)) @ grips[h] @ back
        pose = interp_poses(away, W @ grips[h], attach)
        if free_hand and h == 1:
            close = np.maximum(close, _bump(t, 1.5, 2.4, 0.2))
            slide = 0.2 * _step((t - 1.5) / 0.9)
            pose = pose.copy()
            pose[:, :3, 3] += slide[:, None] * np.array([1.0, 0.0, 0.0])
        if tail_slide and h == 0:
            pose = pose.copy()
            pose[:, :3, 3] += 0.2 * _step((t - 5.8) / 0.8)[:, None] * np.array([0.0, 1.0, 0.0])
        nails = OPEN[None] + close[:, None, None] * (CLOSED - OPEN)[None]
        local = np.concatenate([nails, np.broadcast_to(BACK, (t.size, 3, 3)),
                                np.broadcast_to(WRIST, (t.size, 1, 3))], axis=1)
        diodes[:, h] = transform_points(pose, local)
    rng = np.random.default_rng(seed)
    diodes = diodes + noise * rng.standard_normal(diodes.shape)
    return Recording(t=t, diodes=diodes, fsr=None, meta={"source": "synthetic", "generator": "tests"})


def test_two_hands_taking_turns():
    rec = synthetic()
    tl = kinematic_timeline(rec)
    assert isinstance(tl, Timeline)
    assert [(g.hand_name, round(rec.t[g.start], 1), round(rec.t[g.end - 1], 1)) for g in tl.grasps] == \
        [("left", 1.0, 3.5), ("right", 3.0, 5.5)]
    for g, (s, e) in zip(tl.grasps, [(1.0, 3.5), (3.0, 5.5)]):
        assert abs(rec.t[g.start] - s) <= 0.05 and abs(rec.t[g.end - 1] - e) <= 0.05
        assert 0.9 <= g.confidence <= 1.0
        assert g.fingers == ("thumb", "index", "middle", "ring", "little")
    assert len(tl.overlaps) == 1 and 0.4 <= (tl.overlaps[0].end - tl.overlaps[0].start) / rec.rate <= 0.65
    assert tl.contacts[tl.grasps[0].start + 10, 0].all() and not tl.contacts[tl.grasps[0].start - 10, 0].any()


def test_a_free_hand_with_a_fixed_shape_is_not_a_grasp():
    """The right hand closed and moving while the left one holds: still and carried, but not rigid with it."""
    rec = synthetic(free_hand=True)
    tl = kinematic_timeline(rec)
    assert [(g.hand_name, round(rec.t[g.start], 1)) for g in tl.grasps] == [("left", 1.0), ("right", 3.0)]
    assert any("right hand" in p and "free hand" in p for p in tl.problems)
    sig = kinematic_signals(rec)
    free = (rec.t > 1.6) & (rec.t < 2.3)
    assert np.nanmax(sig.shape_speed[1, free]) < 2 * sig.noise_floor[1]  # its shape holds ...
    assert np.nanmedian(sig.cross_speed[free]) > 10 * np.nanmean(sig.noise_floor)  # ... but not with the other hand


def test_hands_that_never_carry_anything_hold_nothing():
    rec = synthetic()
    still = np.broadcast_to(rec.diodes[:1], rec.diodes.shape) + 0.0003 * np.random.default_rng(1).standard_normal(
        rec.diodes.shape)
    with pytest.raises(TimelineError, match=r"synthetic: no grasp found from the diodes: .* keep its shape .* while "
                       r"it moves by 3 cm"):
        kinematic_timeline(rec.with_diodes(still))


@pytest.fixture(scope="module")
def sim_nofsr():
    from drivers.sim import simulate
    from dualgrasp_fg.condition import condition_recording

    rec = simulate("bottle", seed=20, rate=120.0, grasps=4)
    cond, _ = condition_recording(dataclasses.replace(rec, fsr=None))
    return rec, cond


def test_simulated_recording_without_fsr(sim_nofsr):
    rec, cond = sim_nofsr
    tl = kinematic_timeline(cond)
    m = match_grasps(tl, rec)
    f1 = 2 * len(m.pairs) / (len(tl.grasps) + len(rec.truth.grasps))
    assert f1 >= 0.95 and len(m.pairs) == len(rec.truth.grasps) == 4
    errors = np.abs(np.r_[m.start_error_s, m.end_error_s])
    assert np.median(errors) <= 0.05 and errors.max() <= 0.1
    assert grasp_boundary_error_s(tl, rec) <= 0.05
    assert all(0.8 <= g.confidence <= 1.0 for g in tl.grasps)
    for i, j in m.pairs:  # fingers: the thumb always, the little finger as measured
        assert tl.grasps[i].finger_mask.tolist() == list(rec.truth.grasps[j].fingers)


@pytest.mark.parametrize("field, value, why", [
    ("still_k", 0.5, "still_k must be a finite number > 1"),
    ("window_s", 0.0, "window_s must be a finite number > 0"),
    ("carry_m", float("nan"), "carry_m must be a finite number > 0"),
    ("reach_fraction", 1.5, "reach_fraction must be a fraction"),
    ("min_pairs", 0, "min_pairs must be an integer 1..25"),
    ("on_break", "ignore", "on_break must be 'error' or 'longest'"),
])
def test_bad_parameters(field, value, why):
    with pytest.raises(TimelineError, match=f"KinematicParams.{why}"):
        KinematicParams(**{field: value})


def test_bad_input():
    rec = synthetic()
    with pytest.raises(TimelineError, match="params must be KinematicParams"):
        kinematic_timeline(rec, {"still_k": 3})
    with pytest.raises(TimelineError, match="expected a Recording"):
        kinematic_timeline(np.zeros((10, 2, 9, 3)))
    no_nails = rec.diodes.copy()
    no_nails[:, :, :5] = np.nan  # back clusters only (as the wheelchair recording's gloves)
    with pytest.raises(TimelineError, match=r"needs a glove's back diodes \(BACK1-3\) and at least two nail diodes "
                       r".* left hand never shows THUMB, INDEX, MIDDLE, RING, LITTLE"):
        kinematic_timeline(rec.with_diodes(no_nails))


def test_hands_at_rest_together_are_not_a_handover():
    """The left hand, let go and open, rests (its still run overlaps the right hand's grasp while both are at
    rest, 5.2-5.5 s) and then slides 20 cm with that fixed shape: not a grasp."""
    rec = synthetic(tail_slide=True)
    tl = kinematic_timeline(rec)
    assert [(g.hand_name, round(rec.t[g.start], 1)) for g in tl.grasps] == [("left", 1.0), ("right", 3.0)]
    assert any("left hand" in p and "free hand" in p for p in tl.problems)


def test_a_chain_break_names_the_kinematic_parameters():
    rec = synthetic()
    cut = rec.diodes.copy()
    cut[(rec.t > 2.9) & (rec.t < 3.6), 1] = np.nan  # the right hand unseen through the handover
    with pytest.raises(TimelineError, match=r"synthetic \(kinematic timeline\): the chain of grasps breaks .*"
                       r"handover without overlap.*KinematicParams\(on_break='longest'\)"):
        kinematic_timeline(rec.with_diodes(cut))
    tl = kinematic_timeline(rec.with_diodes(cut), KinematicParams(on_break="longest"))
    assert len(tl.grasps) == 1 and any("chain of grasps breaks" in p for p in tl.problems)


def test_cli_reconstruct_and_info_without_fsr(sim_nofsr, tmp_path, capsys):
    rec, _ = sim_nofsr
    path = save_recording(dataclasses.replace(rec, fsr=None), tmp_path / "nofsr.h5")
    out = tmp_path / "m.json"
    assert main(["reconstruct", str(path), "--method", "svd", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "has no FSR channels: the grasps are found from the markers' motion" in cap.err
    assert "timeline: kinematic (from the markers' motion), 4 grasps, confidence" in cap.out
    model = json.loads(out.read_text())
    assert len(model["grasps"]) == 4 and model["meta"]["timeline"]["source"] == "kinematic"
    assert all(0.8 <= c <= 1.0 for c in model["meta"]["timeline"]["confidence"])
    out2 = tmp_path / "m2.json"
    assert main(["reconstruct", str(path), "--method", "svd", "--out", str(out2), "--timeline", "kinematic",
                 "--quiet"]) == 0
    assert json.loads(out2.read_text())["final"] == model["final"] and capsys.readouterr().err == ""
    assert main(["reconstruct", str(path), "--method", "svd", "--out", str(out2), "--timeline", "fsr", "--force"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no FSR channels" in err[0] and "--timeline kinematic" in err[0]
    # info: the kinematic timeline, and against the FSR one where the recording has FSR channels
    with_fsr = save_recording(rec, tmp_path / "fsr.h5")
    assert main(["info", str(with_fsr), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    kin = s["timeline_kinematic"]
    assert len(kin["grasps"]) == 4 and all(0.8 <= g["confidence"] <= 1 for g in kin["grasps"])
    assert kin["against_fsr"]["f1"] == 1.0 and kin["against_fsr"]["boundary_error_s"] < 0.06
    assert main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "kinematic timeline (from the markers' motion: the gloves', and the object's where present): 4 grasps" in text and "confidence G0=" in text


def test_cli_usage(tmp_path, capsys):
    try:
        rc = main(["reconstruct", "rec.h5", "--method", "svd", "--out", str(tmp_path / "m.json"),
                   "--timeline", "kinematic", "--grasps", "g.csv"])
    except SystemExit as e:
        rc = e.code
    assert rc == 2 and "leave out --timeline kinematic" in capsys.readouterr().err


def test_real_recordings(real_data, capsys):
    """What the diodes alone give on the two public recordings (docs/limits.md says what it means)."""
    from pathlib import Path

    layouts = Path(__file__).resolve().parents[1] / "examples" / "layouts"
    assert main(["info", str(real_data / "ktk_kinematics_racing_propulsion.c3d"), "--layout",
                 str(layouts / "kineticstoolkit_wheelchair_c3d.toml"), "--json"]) == 0
    kin = json.loads(capsys.readouterr().out)["timeline_kinematic"]
    assert "never shows THUMB, INDEX, MIDDLE, RING, LITTLE" in kin["error"]
    import dualgrasp_fg as dg
    from dualgrasp_fg.condition import condition_recording

    rec = dg.read_recording(real_data / "hand_embodiment_recording.tsv",
                            layout=layouts / "hand_embodiment_qualisys.toml")
    cond, _ = condition_recording(rec)
    with pytest.raises(TimelineError, match="object put down and picked up again.*KinematicParams"):
        kinematic_timeline(cond)  # one hand: every grasp it finds stands alone
    tl = kinematic_timeline(cond, KinematicParams(on_break="longest"))
    assert len(tl.grasps) == 1 and tl.grasps[0].hand_name == "right"
    assert sum("chain of grasps breaks" in p for p in tl.problems) >= 10


# ---------------------------------------------------------------------------------------------------------
# object markers decide it (dualgrasp_fg.timeline_objects)

#: three markers on the synthetic object (its frame, m)
MARKERS = np.array([[0.04, 0.0, 0.05], [-0.03, 0.04, 0.0], [0.0, -0.05, -0.04]])


def with_markers(rec: Recording, still=False, noise=0.0003, seed=5) -> Recording:
    """``rec`` (a :func:`synthetic` one) with three markers on its object; ``still``: the object never moves (it
    rests where it starts, whatever the hands do)."""
    from dualgrasp_fg.layout import default_layout

    W = _object(np.zeros_like(rec.t) if still else rec.t)
    om = transform_points(W, np.broadcast_to(MARKERS, (rec.t.size, 3, 3)))
    om = om + noise * np.random.default_rng(seed).standard_normal(om.shape)
    layout = dataclasses.replace(default_layout(), object_markers=(("OBJ1",), ("OBJ2",), ("OBJ3",)))
    return dataclasses.replace(rec, layout=layout, object_markers=om)


def test_object_markers_decide_the_synthetic_recording():
    rec = with_markers(synthetic())
    tl = kinematic_timeline(rec)
    assert [g.hand_name for g in tl.grasps] == ["left", "right"] and len(tl.overlaps) == 1
    for g, (s, e) in zip(tl.grasps, [(1.0, 3.5), (3.0, 5.5)]):
        assert abs(rec.t[g.start] - s) <= 0.05 and abs(rec.t[g.end - 1] - e) <= 0.05
        assert 0.9 <= g.confidence <= 1.0
    # the free hand (closed, moving 20 cm while the other one holds) moves in the object's frame: no grasp then
    # (synthetic() leaves that hand 20 cm off its grip afterwards, so during its grasp it creeps slowly in the
    # object's frame as the object turns: its grasp is found from about 3 s, not from the free stretch)
    tl = kinematic_timeline(with_markers(synthetic(free_hand=True)))
    assert [g.hand_name for g in tl.grasps] == ["left", "right"]
    assert round(rec.t[tl.grasps[0].start], 1) == 1.0 and rec.t[tl.grasps[1].start] >= 2.9


def test_hands_carrying_nothing_the_markers_see_are_not_grasps():
    """Both hands move with a fixed shape as if they carried it, but the object rests: the diodes alone take
    them for grasps, the object markers do not; the switch brings the diode-only rule back, bit for bit."""
    rec = synthetic()
    moved = with_markers(rec)
    resting = with_markers(rec, still=True)
    assert len(kinematic_timeline(rec).grasps) == 2  # diodes alone: two grasps
    with pytest.raises(TimelineError, match=r"synthetic: no grasp found from the object markers: .* fixed in the "
                       r"object's frame while the object moves by 3 cm .*KinematicParams\(object_markers=False\)"):
        kinematic_timeline(resting)
    off = KinematicParams(object_markers=False)
    base = kinematic_timeline(rec)
    for r in (moved, resting):
        tl = kinematic_timeline(r, off)
        assert tl.grasps == base.grasps and np.array_equal(tl.contacts, base.contacts) and tl.problems == base.problems
    with pytest.raises(TimelineError, match="KinematicParams.object_markers must be True or False"):
        KinematicParams(object_markers=1)


def test_too_few_object_markers_leave_it_to_the_diodes():
    rec = with_markers(synthetic())
    hidden = rec.object_markers.copy()
    hidden[rec.t > 1.0, 2] = np.nan  # two of three seen in 5/6 of the frames: no object frame there
    tl = kinematic_timeline(dataclasses.replace(rec, object_markers=hidden))
    assert tl.grasps == kinematic_timeline(synthetic()).grasps


@pytest.fixture(scope="module")
def sim_markers():
    from drivers.sim import simulate
    from dualgrasp_fg.condition import condition_recording

    rec = simulate("bottle", seed=20, rate=120.0, grasps=4, object_markers=3)
    cond, _ = condition_recording(dataclasses.replace(rec, fsr=None))
    return rec, cond


def test_simulated_recording_with_object_markers(sim_markers):
    from dualgrasp_fg.timeline_objects import object_signals

    rec, cond = sim_markers
    tl = kinematic_timeline(cond)
    m = match_grasps(tl, rec)
    f1 = 2 * len(m.pairs) / (len(tl.grasps) + len(rec.truth.grasps))
    assert f1 >= 0.95 and len(m.pairs) == 4
    errors = np.abs(np.r_[m.start_error_s, m.end_error_s])
    assert np.median(errors) <= 0.05 and errors.max() <= 0.1
    assert all(0.8 <= g.confidence <= 1.0 for g in tl.grasps)
    for i, j in m.pairs:
        assert tl.grasps[i].finger_mask.tolist() == list(rec.truth.grasps[j].fingers)
    assert any("while the object rests" in p for p in tl.problems)  # the hands at rest by the resting object
    sig = object_signals(cond, KinematicParams())
    g = tl.grasps[0]
    inside = slice(g.start + 20, g.end - 20)
    assert np.nanmedian(sig.relative_speed[g.hand, inside]) < 2 * sig.noise_floor[g.hand]
    before = slice(max(0, g.start - 40), g.start - 15)  # reaching for the object: moving in its frame
    assert np.nanmedian(sig.relative_speed[g.hand, before]) > 5 * sig.noise_floor[g.hand]


def test_real_recording_with_the_pillows_markers(real_data, tmp_path):
    """The Qualisys recording with the pillow's three markers as object markers: the pillow never moves (it is
    not rigid, but nobody squeezes it: the fit's residual stays below 1 mm), so the 21 still, carried runs the
    diodes alone find are a hand moving in the pillow's frame, and nobody holds it."""
    from pathlib import Path

    import dualgrasp_fg as dg
    from dualgrasp_fg.condition import condition_recording
    from dualgrasp_fg.evaluate_markers import marker_reference

    layouts = Path(__file__).resolve().parents[1] / "examples" / "layouts"
    layout = tmp_path / "pillow.toml"
    layout.write_text((layouts / "hand_embodiment_qualisys.toml").read_text()
                      + '\n[object]\nmarkers = ["pillow_top", "pillow_left", "pillow_right"]\n')
    rec = dg.read_recording(real_data / "hand_embodiment_recording.tsv", layout=layout)
    cond, _ = condition_recording(rec)
    ref = marker_reference(cond)
    assert ref.ok.mean() > 0.99 and ref.fit_rms_m < 0.001
    with pytest.raises(TimelineError, match="no grasp found from the object markers"):
        kinematic_timeline(cond, KinematicParams(on_break="longest"))
    tl = kinematic_timeline(cond, KinematicParams(on_break="longest", object_markers=False))
    assert len(tl.grasps) == 1  # the diodes alone: a grasp (the longest of the chain's broken parts)


def test_cli_no_object_markers_leaves_them_out_of_the_timeline(tmp_path, capsys):
    """``reconstruct --no-object-markers`` with a kinematic timeline: the diode-only rule decides (the grasps
    differ from the markers' ones only in their boundaries here)."""
    rec = with_markers(synthetic())
    path = save_recording(rec, tmp_path / "markers.h5")
    ranges = {}
    for flag in ([], ["--no-object-markers"]):
        out = tmp_path / f"m{len(flag)}.json"
        assert main(["reconstruct", str(path), "--method", "svd", "--out", str(out), "--quiet", *flag]) == 0
        ranges[bool(flag)] = [(g["frame_start"], g["frame_end"]) for g in json.loads(out.read_text())["grasps"]]
    capsys.readouterr()
    with_m = [(g.start, g.end) for g in kinematic_timeline(rec).grasps]
    without = [(g.start, g.end) for g in kinematic_timeline(rec, KinematicParams(object_markers=False)).grasps]
    assert with_m != without and len(with_m) == len(without) == 2
    assert with_m == ranges[False] and without == ranges[True]  # the model keeps the timeline's [start, end)


def test_a_handovers_loose_ends_are_cut_to_where_the_hands_move_as_one():
    """Where a run ends inside the other hand's run, the hand that lets go holds only while the two hands are rigid
    together: 0.3 s of measured high cross speed at the overlap's end ends it at the last rigid frame (a hand that
    has let go but keeps its shape, e.g. with only three nails in view); 0.1 s does not, nor does a cross speed not
    measured. A run that begins inside the other's starts at its first rigid frame likewise."""
    from types import SimpleNamespace

    from dualgrasp_fg.timeline_kinematic import _Run, _trimmed_to_rigid

    rate, p = 100.0, KinematicParams()                  # min_rigid_s 0.15 s: 15 frames
    a, b = _Run(0, 0, 200, 1.0, 0.1), _Run(1, 150, 400, 1.0, 0.1)

    moving = np.zeros((400, 2, 8, 3))
    moving[:, :, :, 0] = np.linspace(0.0, 1.0, 400)[:, None, None]      # both hands carried 1 m together

    def cut(cross, positions=moving):
        sig = SimpleNamespace(cross_speed=np.asarray(cross, float), noise_floor=np.array([0.005, 0.005]),
                              positions=positions, shape_speed=np.zeros((2, 400)))
        runs_, notes = _trimmed_to_rigid([a, b], sig, p, rate)
        assert len(notes) == sum((r.start, r.end) != (q.start, q.end) for r, q in zip(runs_, [a, b]))
        return [(r.start, r.end) for r in runs_]

    low, high = 0.005, 0.1
    x = np.full(400, low)
    x[170:200] = high                                   # the left hand lets go at frame 170
    assert cut(x) == [(0, 170), (150, 400)]
    x = np.full(400, low)
    x[190:200] = high                                   # 0.1 s: within what the boundaries err by anyway
    assert cut(x) == [(0, 200), (150, 400)]
    x[170:200] = np.nan                                 # not measured: no evidence against holding
    assert cut(x) == [(0, 200), (150, 400)]
    x = np.full(400, low)
    x[150:175] = high                                   # the right hand closes on the object at frame 175
    assert cut(x) == [(0, 200), (175, 400)]
    x[150:200] = high                                   # never rigid: left for the handover test to judge
    assert cut(x) == [(0, 200), (150, 400)]
    x = np.full(400, low)
    x[170:200] = high
    x[160:170:3] = np.nan                               # dropouts inside the rigid stretch do not break it
    assert cut(x) == [(0, 169), (150, 400)]
    assert cut(x, positions=np.zeros_like(moving)) == [(0, 200), (150, 400)]   # rigid at rest proves nothing
