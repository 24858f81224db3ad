"""A grasps file (GRASPS.csv) as the timeline: the round trip of a true timeline, every bad file, the CLI."""

import dataclasses
import json

import numpy as np
import pytest

from dualgrasp_fg import Recording, save_recording
from dualgrasp_fg.cli import main
from dualgrasp_fg.errors import TimelineError
from dualgrasp_fg.pipeline import reconstruct
from dualgrasp_fg.timeline import TimelineParams, timeline_from_truth
from dualgrasp_fg.timeline_file import read_grasps, timeline_from_grasps, write_grasps

RATE = 100.0
GOOD = ("hand,start_s,end_s,fingers\n"
        "right,4.0,8.0,thumb;index;middle;ring;little\n"
        "left,1.0,4.5,thumb+index+middle+ring\n")


@pytest.fixture(scope="module")
def sim():
    from drivers.sim import simulate

    return simulate("bottle", seed=0, rate=120.0, grasps=4)


def clock(T=1000, t0=0.0):
    """A recording that only gives a clock: ``T`` frames at 100 Hz from ``t0`` s."""
    t = t0 + np.arange(T) / RATE
    return Recording(t=t, diodes=np.full((T, 2, 9, 3), 0.5), fsr=None, meta={"source": "clock"})


def write(tmp_path, text, name="grasps.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def key(tl):
    return [(g.hand, g.start, g.end, g.fingers) for g in tl.grasps], tl.overlaps


@pytest.mark.parametrize("method", ["svd", "graph"])
def test_a_true_timeline_written_and_read_back_gives_the_same_model(sim, tmp_path, method):
    truth = timeline_from_truth(sim)
    path = write_grasps(truth, tmp_path / "GRASPS.csv")
    assert key(timeline_from_grasps(sim, path)) == key(truth)
    a = reconstruct(sim, method, timeline=truth).model
    b = reconstruct(sim, method, grasps=path).model
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_allclose(b.world_T_object, a.world_T_object, rtol=0, atol=1e-12)
    assert [g.fingers for g in a.grasps] == [g.fingers for g in b.grasps]
    np.testing.assert_allclose(np.array([g.contacts for g in b.grasps]), np.array([g.contacts for g in a.grasps]),
                               rtol=0, atol=1e-12)


def test_rows_in_any_order_and_either_separator(tmp_path):
    rec = clock()
    tl = timeline_from_grasps(rec, write(tmp_path, GOOD))
    assert [(g.hand_name, g.start, g.end) for g in tl.grasps] == [("left", 100, 450), ("right", 400, 800)]
    assert tl.grasps[0].fingers == ("thumb", "index", "middle", "ring")
    assert len(tl.grasps[1].fingers) == 5
    assert [(o.first, o.second, o.start, o.end) for o in tl.overlaps] == [(0, 1, 400, 450)]
    assert tl.held[100:800].all() and not tl.held[:100].any() and not tl.held[800:].any()
    assert tl.contacts[100:450, 0, :4].all() and not tl.contacts[100:450, 0, 4].any()
    rows = [{"hand": "left", "start_s": 1.0, "end_s": 4.5, "fingers": "thumb+index+middle+ring"},
            {"hand": "right", "start_s": 4.0, "end_s": 8.0, "fingers": "thumb;index;middle;ring;little"}]
    assert key(timeline_from_grasps(rec, rows)) == key(tl)
    assert key(timeline_from_grasps(rec, read_grasps(write(tmp_path, GOOD)))) == key(tl)


def test_times_are_on_the_recordings_own_clock(tmp_path):
    rec = clock(t0=100.0)
    text = "hand,start_s,end_s,fingers\nleft,101,104.5,thumb+index+middle+ring\nright,104,108,thumb+index+middle+ring\n"
    tl = timeline_from_grasps(rec, write(tmp_path, text))
    assert [(g.start, g.end) for g in tl.grasps] == [(100, 450), (400, 800)]


BAD = [
    ("hand,start_s,end_s,fingers\nleft,1,4.5,thumb+index\nmiddle,4,8,thumb+index\n", "row 2", "unknown hand 'middle'"),
    ("hand,start_s,end_s,fingers\nleft,1,4.5,thumb+index+pinky\n", "row 1", "unknown finger 'pinky'"),
    ("hand,start_s,end_s,fingers\nleft,1,4.5,thumb\nright,4,4,thumb\n", "row 2", "is not after start_s"),
    ("hand,start_s,end_s,fingers\nleft,1,4.5,thumb\nright,6,3,thumb\n", "row 2", "is not after start_s"),
    ("hand,start_s,end_s,fingers\nleft,1,4.5,thumb\nright,4,12,thumb\n", "row 2", "end_s=12 s is outside"),
    ("hand,start_s,end_s,fingers\nleft,-1,4.5,thumb\n", "row 1", "start_s=-1 s is outside"),
    ("hand,start_s,end_s,fingers\nleft,1,4.5,thumb\nright,4,8,thumb\nleft,4,6,thumb\n", "row 3", "overlaps the left grasp of row 1"),
    ("hand,start_s,fingers\nleft,1,thumb\n", "header row", "no column 'end_s'"),
    ("hand,start_s,end_s,fingers\nleft,1,4.5,thumb\nright,four,8,thumb\n", "row 2", "start_s 'four' is not a number"),
    ("hand,start_s,end_s,fingers\nleft,1,nan,thumb\n", "row 1", "not a finite number"),
    ("hand,start_s,end_s,fingers\nleft,1,4.5,thumb\nright,4,8\n", "row 2", "no value in column 'fingers'"),
    ("hand,start_s,end_s,fingers\nleft,1,4.5,+\n", "row 1", "no fingers given"),
    ("hand,start_s,end_s,fingers\n", "grasps.csv", "no grasp rows"),
]


@pytest.mark.parametrize("text, where, what", BAD, ids=[b[2] for b in BAD])
def test_every_bad_file_gets_one_line_naming_the_row(tmp_path, text, where, what):
    path = write(tmp_path, text)
    with pytest.raises(TimelineError) as e:
        timeline_from_grasps(clock(), path)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1 and str(path) in msg and where in msg and what in msg, msg


def test_a_missing_file_and_a_chain_break(tmp_path):
    with pytest.raises(TimelineError, match="nope.csv: no such grasps file"):
        read_grasps(tmp_path / "nope.csv")
    text = "hand,start_s,end_s,fingers\nleft,1,3,thumb\nright,3.5,8,thumb\n"
    with pytest.raises(TimelineError, match=r"grasps.csv \(recording clock\): the chain of grasps breaks .* "
                       "handover without overlap"):
        timeline_from_grasps(clock(), write(tmp_path, text))
    tl = timeline_from_grasps(clock(), write(tmp_path, text), TimelineParams(on_break="longest"))
    assert [g.hand_name for g in tl.grasps] == ["right"] and any("handover without overlap" in p for p in tl.problems)


def test_reconstruct_from_a_grasps_file(sim, tmp_path, capsys):
    rec = dataclasses.replace(sim, fsr=None)
    path = save_recording(rec, tmp_path / "nofsr.h5")
    out = tmp_path / "m.json"
    rc = main(["reconstruct", str(path), "--method", "svd", "--out", str(out), "--quiet", "--timeline", "fsr"])
    err = capsys.readouterr().err
    assert rc == 1 and "has no FSR channels" in err and "--timeline file --grasps" in err
    assert len(err.strip().splitlines()) == 1
    grasps = write_grasps(timeline_from_truth(sim), tmp_path / "GRASPS.csv")
    rc = main(["reconstruct", str(path), "--method", "svd", "--out", str(out), "--quiet", "--timeline", "file",
               "--grasps", str(grasps)])
    assert rc == 0, capsys.readouterr().err
    model = json.loads(out.read_text())
    assert len(model["grasps"]) == len(sim.truth.grasps)
    rc = main(["reconstruct", str(path), "--method", "svd", "--out", str(out), "--quiet", "--grasps", str(grasps), "--force"])
    assert rc == 0 and json.loads(out.read_text())["final"] == model["final"]


@pytest.mark.parametrize("argv, why", [(["--timeline", "file"], "--timeline file needs --grasps"),
                                       (["--timeline", "fsr", "--grasps", "g.csv"], "leave out --timeline fsr"),
                                       (["--timeline", "kinematic", "--grasps", "g.csv"],
                                        "leave out --timeline kinematic")])
def test_timeline_usage_errors(tmp_path, capsys, argv, why):
    argv = ["reconstruct", "rec.h5", "--method", "svd", "--out", str(tmp_path / "m.json"), *argv]
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    assert rc == 2 and why in capsys.readouterr().err


def test_info_shows_the_file_timeline_next_to_the_fsr_one(sim, tmp_path, capsys):
    path = save_recording(sim, tmp_path / "rec.h5")
    grasps = write_grasps(timeline_from_truth(sim), tmp_path / "GRASPS.csv")
    assert main(["info", str(path)]) == 0
    plain = capsys.readouterr().out
    assert "timeline from" not in plain
    assert main(["info", str(path), "--grasps", str(grasps)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(plain.rstrip("\n"))
    assert f"timeline from {grasps}: {len(sim.truth.grasps)} grasps, {len(sim.truth.grasps) - 1} two-hand states" in out
    n = len(sim.truth.grasps)
    assert f"against the FSR timeline: {n} of its {n} grasps match one of the file's" in out
    assert main(["info", str(path), "--json", "--grasps", str(tmp_path / "nope.csv")]) == 0
    s = json.loads(capsys.readouterr().out)
    assert "no such grasps file" in s["timeline_file"]["error"] and "grasps" in s["timeline"]


def test_rows_given_in_code_are_checked_alike():
    from dualgrasp_fg.timeline_file import GraspRow

    rows = [GraspRow(0, 1.0, 4.5, ("thumb",), "mine: row 1"), GraspRow(0, 4.0, 6.0, ("thumb",), "mine: row 2")]
    with pytest.raises(TimelineError, match="mine: row 2: this left grasp .* overlaps the left grasp of row 1"):
        timeline_from_grasps(clock(), rows)
    with pytest.raises(TimelineError, match="grasps: row 1: unknown hand 'up'"):
        timeline_from_grasps(clock(), [{"hand": "up", "start_s": 1, "end_s": 2, "fingers": "thumb"}])
    with pytest.raises(TimelineError, match="have no rows"):
        timeline_from_grasps(clock(), [])
