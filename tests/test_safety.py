"""Nothing lost, nothing silently wrong: safe writes, option checks, signals, units and provenance, FSR causes.

Each class of fault is tried by its mechanism (issue 20): an output is written whole or not at all and never
over an input; every option value is a usage error (exit 2) before work starts; SIGINT/SIGTERM stop a wait
for streams at once; readers refuse times in the wrong unit and infinite cells; ``evaluate`` refuses another
recording's truth; stuck FSR channels are named as such.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import drivers.csv as csv_driver
import drivers.sim as sim
from dualgrasp_fg._output import OutputError, atomic_write, check_output, write_text
from dualgrasp_fg.cli import main
from dualgrasp_fg.errors import DualgraspError, ReaderError, TimelineError
from dualgrasp_fg.io import load_recording, save_recording
from dualgrasp_fg.model import load_model, save_model

REPO = Path(__file__).resolve().parents[1]


def _cli(*args, timeout=120, **kw):
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "dualgrasp_fg.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, **kw)


@pytest.fixture(scope="module")
def sim_rec():
    return sim.simulate("bottle", seed=3, rate=60.0, grasps=4)


@pytest.fixture(scope="module")
def rec_file(tmp_path_factory, sim_rec):
    path = tmp_path_factory.mktemp("rec") / "rec.h5"
    save_recording(sim_rec, path)
    return path


# -- 1. one way to write an output -----------------------------------------------------------------------
def test_check_output_refusals(tmp_path):
    (tmp_path / "old.json").write_text("{}")
    with pytest.raises(OutputError, match="folder .*nodir does not exist"):
        check_output(tmp_path / "nodir" / "m.json")
    with pytest.raises(OutputError, match="already exists; .*--force"):
        check_output(tmp_path / "old.json")
    assert check_output(tmp_path / "old.json", force=True) == tmp_path / "old.json"
    with pytest.raises(OutputError, match=r"must end in \.json"):
        check_output(tmp_path / "m.txt", exts=(".json",))
    # an input is never an output, --force or not: by resolved path and by inode (a link, a relative name)
    src = tmp_path / "rec.json"
    src.write_text("input")
    (tmp_path / "link.json").symlink_to(src)
    for other in (src, tmp_path / "link.json", tmp_path / "." / "rec.json"):
        with pytest.raises(OutputError, match="is an input of this command"):
            check_output(other, force=True, inputs=[src])
    assert src.read_text() == "input"


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
def test_check_output_refuses_a_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(OutputError, match="not writable"):
            check_output(ro / "m.json")
    finally:
        ro.chmod(0o700)


class _FullDisk:
    """A file object whose writes fail as on a full disk."""

    def __init__(self, *a, **k):
        pass

    def write(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    def flush(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_full_disk_keeps_the_previous_model(tmp_path, sim_rec, monkeypatch):
    import dualgrasp_fg as dg
    import dualgrasp_fg._output as output

    model = dg.reconstruct(sim_rec, method="svd").model
    path = save_model(model, tmp_path / "m.json")
    before = path.read_bytes()
    monkeypatch.setattr(output, "open", _FullDisk, raising=False)  # the module's own open(): every write fails
    with pytest.raises(OutputError, match=r"m\.json: cannot write the model \(No space left on device\); free some"):
        save_model(model, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]  # no temporary file left behind


def test_full_disk_in_hdf5_is_one_error_naming_the_file(tmp_path, sim_rec, monkeypatch):
    import h5py

    import dualgrasp_fg.io as io

    path = save_recording(sim_rec, tmp_path / "r.h5")
    before = path.read_bytes()

    class FullFile(h5py.File):
        def __exit__(self, *exc):
            super().__exit__(*exc)
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(io.h5py, "File", FullFile)
    with pytest.raises(OutputError, match=r"r\.h5: cannot write the recording \(No space left on device\)"):
        save_recording(sim_rec, path)
    monkeypatch.undo()
    assert path.read_bytes() == before and load_recording(path).n_frames == sim_rec.n_frames
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]


def test_an_interrupted_write_leaves_the_previous_file(tmp_path, monkeypatch):
    path = write_text(tmp_path / "a.json", "old")
    real_replace = os.replace

    def interrupted(*a):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_text(path, "new")
    monkeypatch.setattr(os, "replace", real_replace)
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
    with pytest.raises(ValueError):
        with atomic_write(path) as tmp:
            tmp.write_text("half")
            raise ValueError("a bug in the writer")
    assert path.read_text() == "old"


def test_sigkill_during_reconstruct_keeps_the_previous_model(tmp_path, rec_file):
    out = tmp_path / "m.json"
    r = _cli("reconstruct", str(rec_file), "--method", "svd", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    t0 = time.monotonic()
    r = _cli("reconstruct", str(rec_file), "--method", "svd", "--out", str(out), "--quiet", "--force")
    run_seconds = time.monotonic() - t0
    rng = random.Random(20)
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(REPO)}
    for _ in range(4):  # killed at a random point of its run (the write is the last ~ms of it)
        proc = subprocess.Popen([sys.executable, "-m", "dualgrasp_fg.cli", "reconstruct", str(rec_file), "--method",
                                 "svd", "--out", str(out), "--quiet", "--force"], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.6, 1.05) * run_seconds)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        model = load_model(out)  # the previous model or the new one, whole: never empty or truncated
        assert model.method == "svd" and len(model.grasps) > 0


@pytest.mark.parametrize("command", ["simulate", "reconstruct", "demo", "live", "record"])
def test_every_command_refuses_an_existing_output(tmp_path, rec_file, command):
    existing = {"simulate": "x.h5", "reconstruct": "m.json", "demo": "d/MODEL_svd.json", "live": "m.json",
                "record": "x.h5"}[command]
    target = tmp_path / existing
    target.parent.mkdir(exist_ok=True)
    target.write_text("precious")
    argv = {
        "simulate": ["simulate", "--object", "bottle", "--seed", "1", "--out", str(target)],
        "reconstruct": ["reconstruct", str(rec_file), "--method", "svd", "--out", str(target)],
        "demo": ["demo", "--out", str(target.parent)],
        "live": ["live", "--out", str(target), "--timeout", "0.1"],
        "record": ["record", "--out", str(target), "--timeout", "0.1"],
    }[command]
    r = _cli(*argv, "--quiet")
    assert r.returncode == 1 and "already exists" in r.stderr and "--force" in r.stderr, r.stderr
    assert r.stderr.strip().count("\n") == 0
    assert target.read_text() == "precious"


def test_force_replaces_but_never_an_input(tmp_path, rec_file):
    out = tmp_path / "x.h5"
    out.write_text("old")
    r = _cli("simulate", "--object", "bottle", "--seed", "1", "--grasps", "2", "--rate", "30", "--out", str(out),
             "--force", "--quiet")
    assert r.returncode == 0, r.stderr
    assert load_recording(out).n_frames > 0
    link = tmp_path / "same.json"
    link.symlink_to(rec_file)  # the recording under another name
    before = Path(rec_file).read_bytes()
    r = _cli("reconstruct", str(rec_file), "--method", "svd", "--out", str(link), "--force", "--quiet")
    assert r.returncode == 1 and "is an input of this command" in r.stderr
    assert Path(rec_file).read_bytes() == before


def test_outputs_are_checked_before_the_work(tmp_path, rec_file):
    t0 = time.monotonic()
    r = _cli("reconstruct", str(rec_file), "--method", "graph", "--out", str(tmp_path / "m.json"),
             "--figure", str(tmp_path / "f.gif"))
    assert r.returncode == 2 and "--figure" in r.stderr and ".png" in r.stderr
    assert not (tmp_path / "m.json").exists()
    r = _cli("live", "--out", str(tmp_path / "nodir" / "m.json"), "--timeout", "30")
    assert r.returncode == 1 and "nodir does not exist" in r.stderr
    assert time.monotonic() - t0 < 20  # refused at once, not after a session or a solve


# -- 2. every option value checked before work starts ----------------------------------------------------
BAD_OPTIONS = [
    (["simulate", "--object", "drill", "--seed", "1", "--rate", "0", "--out", "x.h5"], "--rate"),
    (["simulate", "--object", "drill", "--seed", "1", "--rate", "nan", "--out", "x.h5"], "--rate"),
    (["simulate", "--object", "drill", "--seed", "1", "--grasps", "0", "--out", "x.h5"], "--grasps"),
    (["simulate", "--object", "unicorn", "--seed", "1", "--out", "x.h5"], "--object"),
    (["simulate", "--object", "drill", "--seed", "1", "--duration", "-5", "--out", "x.h5"], "--duration"),
    (["simulate", "--object", "drill", "--seed", "1", "--noise", "bogus", "--out", "x.h5"], "--noise"),
    (["simulate", "--object", "drill", "--seed", "-1", "--out", "x.h5"], "--seed"),
    (["simulate", "--object", "drill", "--seed", "1", "--out", "x.json"], "--out"),
    (["reconstruct", "r.h5", "--method", "svd", "--drift", "--out", "m.json"], "--drift"),
    (["reconstruct", "r.h5", "--method", "svd", "--out", "m.h5"], "--out"),
    (["compare", "r.h5", "--methods", "svd,foo"], "--methods"),
    (["record", "--out", "x.h5", "--duration", "-1"], "--duration"),
    (["record", "--out", "x.h5", "--timeout", "-5"], "--timeout"),
    (["record", "--out", "x.h5", "--idle", "inf"], "--idle"),
    (["replay", "r.h5", "--speed", "0"], "--speed"),
    (["replay", "r.h5", "--chunk", "0"], "--chunk"),
    (["replay", "r.h5", "--wait", "-1"], "--wait"),
    (["live", "--fsr-on", "0.1", "--fsr-off", "0.5"], "--fsr-on"),
    (["live", "--batch", "0"], "--batch"),
    (["live", "--png-every", "-1"], "--png-every"),
    (["live", "--timeout", "-5"], "--timeout"),
    (["live", "--out", "m.txt"], "--out"),
    (["bench", "--workers", "0"], "--workers"),
    (["bench", "--scheduler-timeout", "0"], "--scheduler-timeout"),
    (["demo", "--object", "unicorn"], "--object"),
    (["demo", "--seed", "-2"], "--seed"),
]


@pytest.mark.parametrize("argv, option", BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_a_bad_option_value_is_a_usage_error(tmp_path, capsys, monkeypatch, argv, option):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and option in err, err
    assert err.strip().count("\n") == 0  # one line
    assert not any(tmp_path.iterdir())  # nothing was written


# -- 3. signals ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["record", "live"])
@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_a_wait_for_streams_at_once(tmp_path, command, sig, code):
    pytest.importorskip("pylsl")
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "dualgrasp_fg.cli", command, "--out",
                             str(tmp_path / ("x.h5" if command == "record" else "m.json")), "--name", "nobody-here",
                             "--timeout", "60"], env=env, stderr=subprocess.PIPE, text=True)
    time.sleep(5.0)  # imports done (a loaded machine is slow), waiting for the streams
    t0 = time.monotonic()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == code, err
    assert time.monotonic() - t0 < 3 and err.strip().count("\n") == 0
    assert not any(tmp_path.iterdir())


# -- 4. units and provenance -----------------------------------------------------------------------------
def _csv_table(tmp_path, sim_rec):
    path = csv_driver.write(sim_rec, tmp_path / "r.csv")
    lines = path.read_text().splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("t,"))
    return path, lines, head


def test_csv_time_in_milliseconds_is_refused(tmp_path, sim_rec):
    path, lines, head = _csv_table(tmp_path, sim_rec)
    rows = [ln.split(",") for ln in lines[head + 1:]]
    for r in rows:
        r[0] = repr(float(r[0]) * 1000.0)
    path.write_text("\n".join(lines[:head + 1] + [",".join(r) for r in rows]) + "\n")
    with pytest.raises(ReaderError, match=r"r\.csv: column 't': .*0\.06 Hz.*looks like milliseconds"):
        csv_driver.read(path)


def test_an_infinite_cell_is_refused_by_frame_and_column(tmp_path, sim_rec):
    path, lines, head = _csv_table(tmp_path, sim_rec)
    cols = lines[head].split(",")
    row = lines[head + 8].split(",")
    row[cols.index("L_INDEX_y")] = "inf"
    lines[head + 8] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ReaderError, match=r"r\.csv: frame 7 \(data row 8\), marker L_INDEX_y: the value is inf"):
        csv_driver.read(path)
    row[cols.index("L_INDEX_y")] = ""  # an empty cell stays an unseen sample
    lines[head + 8] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")
    assert np.isnan(csv_driver.read(path).diodes[7, 0, 1]).all()


def test_check_times_suggests_the_unit():
    from dualgrasp_fg.readers import check_times

    check_times(Path("a.csv"), np.arange(10) / 480.0, "column 't'")
    for scale, unit in ((1e3, "milliseconds"), (1e6, "microseconds"), (1 / 60, "minutes")):
        with pytest.raises(ReaderError, match=unit):
            check_times(Path("a.csv"), np.arange(10) / 480.0 * scale, "column 't'")


def test_evaluate_refuses_another_recordings_truth(tmp_path, rec_file, capsys):
    other = save_recording(sim.simulate("bottle", seed=4, rate=60.0, grasps=4), tmp_path / "other.h5")
    model = tmp_path / "m.json"
    assert main(["reconstruct", str(rec_file), "--method", "svd", "--out", str(model), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(model), "--truth", str(other)]) == 1
    err = capsys.readouterr().err
    assert "--truth" in err and "other.h5" in err and "not the model's recording" in err and "--any-truth" in err
    assert main(["evaluate", str(model), "--truth", str(other), "--any-truth", "--json"]) == 0
    captured = capsys.readouterr()
    assert "warning" in captured.err and json.loads(captured.out)["method"] == "svd"
    copy = tmp_path / "copy.h5"  # the same data under another name: its own truth
    copy.write_bytes(Path(rec_file).read_bytes())
    assert main(["evaluate", str(model), "--truth", str(copy), "--json"]) == 0


def test_evaluate_checks_the_source_of_a_model_without_fingerprint(tmp_path, sim_rec):
    import dualgrasp_fg as dg
    from dualgrasp_fg.cli.evaluate import provenance_problem

    model = dg.reconstruct(sim_rec, method="svd").model  # meta source "sim:bottle:seed3"
    rec = load_recording(save_recording(sim_rec, tmp_path / "r.h5"))
    from dualgrasp_fg.readers import read_recording

    assert provenance_problem(model, read_recording(tmp_path / "r.h5"), str(tmp_path / "r.h5")) is None
    other = sim.simulate("bottle", seed=5, rate=60.0, grasps=4)
    save_recording(other, tmp_path / "o.h5")
    problem = provenance_problem(model, read_recording(tmp_path / "o.h5"), str(tmp_path / "o.h5"))
    assert problem is not None and "sim:bottle:seed3" in problem
    assert rec.n_frames == sim_rec.n_frames


# -- 5. messages that say what the data show -------------------------------------------------------------
@pytest.mark.parametrize("level, cause", [("max", "stuck high"), ("zero", "stuck low")])
def test_stuck_fsr_is_named_as_such(tmp_path, sim_rec, capsys, level, cause):
    import dualgrasp_fg as dg

    value = sim_rec.fsr.max() if level == "max" else 0.0
    rec = dataclasses.replace(sim_rec, fsr=np.full_like(sim_rec.fsr, value))
    with pytest.raises(TimelineError, match=f"no grasp found: every FSR channel is {cause}"):
        dg.reconstruct(rec, method="svd")
    path = save_recording(rec, tmp_path / "stuck.h5")
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.count(cause) >= 10 and "never reads high" not in out


def test_errors_are_dualgrasp_errors():
    assert issubclass(OutputError, DualgraspError)


def test_a_written_file_has_the_usual_permissions(tmp_path):
    umask = os.umask(0o022)
    try:
        assert write_text(tmp_path / "new.json", "{}").stat().st_mode & 0o777 == 0o644
        old = tmp_path / "old.json"
        old.write_text("{}")
        old.chmod(0o640)
        assert write_text(old, "[]").stat().st_mode & 0o777 == 0o640  # a replaced file keeps its mode
    finally:
        os.umask(umask)


def test_an_infinite_value_in_hdf5_names_the_file_and_frame(tmp_path, sim_rec):
    import h5py

    from dualgrasp_fg.errors import RecordingError
    from dualgrasp_fg.readers import read_recording

    path = save_recording(sim_rec, tmp_path / "r.h5")
    with h5py.File(path, "r+") as f:
        frame = f["diodes"][5]
        frame[0, 1, 1] = np.inf
        f["diodes"][5] = frame
    with pytest.raises(RecordingError, match=r"r\.h5: .*frame 5, hand 0, diode INDEX is infinite"):
        read_recording(path)
