"""Lab Streaming Layer: stream descriptions, FSR alignment, replay -> record round trips on loopback, and a
recorder killed with SIGKILL."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from drivers import lsl
from dualgrasp_fg import Recording, load_recording, save_recording
from dualgrasp_fg.errors import StreamError
from dualgrasp_fg.layout import load_layout

REPO = Path(__file__).resolve().parents[1]


def stream_recording(seconds: float, rate: float = 480.0, seed: int = 0) -> Recording:
    """A hand-made recording: random diode positions (10 % unseen) and FSR readings."""
    rng = np.random.default_rng(seed)
    T = int(round(seconds * rate))
    t = np.arange(T) / rate
    diodes = np.array([0.3, 0.0, 1.0]) + 0.05 * rng.standard_normal((T, 2, 9, 3))
    diodes[rng.random((T, 2, 9)) < 0.1] = np.nan
    fsr = rng.random((T, 2, 5))
    return Recording(t=t, diodes=diodes, fsr=fsr, meta={"source": "test_lsl"})


def unique_name() -> str:
    return f"t{uuid.uuid4().hex[:10]}"


def _info(labels, units, n=None, stype="Mocap"):
    pylsl = lsl._lsl()
    info = pylsl.StreamInfo("lab", stype, n or len(labels), 100.0, "double64", "lab-src")
    chans = info.desc().append_child("channels")
    for lab, unit in zip(labels, units):
        ch = chans.append_child("channel")
        ch.append_child_value("label", lab)
        ch.append_child_value("unit", unit)
    return info


# -- descriptions and mapping (no network) ----------------------------------------------------------------

def test_labels_order():
    labels = lsl.mocap_labels()
    assert len(labels) == 54 and labels[:4] == ["L_THUMB_x", "L_THUMB_y", "L_THUMB_z", "L_INDEX_x"]
    assert labels[-1] == "R_WRIST_z"
    assert lsl.fsr_labels() == [f"{h}_FSR_{f}" for h in "LR" for f in ("THUMB", "INDEX", "MIDDLE", "RING", "LITTLE")]


def test_default_description_maps_to_identity():
    info = lsl._mocap_info(480.0, "x", "y")
    index, scale = lsl._mocap_mapping(info, lsl.default_layout())
    assert np.array_equal(index.reshape(-1), np.arange(54))
    assert np.all(scale == 1.0)
    fidx = lsl._fsr_mapping(lsl._fsr_info(480.0, "x", "y"), lsl.default_layout())
    assert np.array_equal(fidx.reshape(-1), np.arange(10))


def test_lab_names_and_millimetres(tmp_path):
    layout_file = tmp_path / "lab.toml"
    layout_file.write_text('[markers.left]\nTHUMB = "LThumbNail"\n[markers.right]\nWRIST = "RWr"\n')
    layout = load_layout(layout_file)
    labels = ["junk", "LThumbNail_x", "LThumbNail_y", "LThumbNail_z", "RWr.x", "RWr.y", "RWr.z"]
    index, scale = lsl._mocap_mapping(_info(labels, ["", "mm", "mm", "mm", "m", "m", "m"]), layout)
    assert list(index[0, 0]) == [1, 2, 3] and np.allclose(scale[0, 0], 1e-3)
    assert list(index[1, 8]) == [4, 5, 6] and np.allclose(scale[1, 8], 1.0)
    assert (index >= 0).sum() == 6  # the other diodes are absent (NaN), not guessed


def test_bad_descriptions_say_what_is_wrong():
    with pytest.raises(StreamError, match="none of the layout's markers"):
        lsl._mocap_mapping(_info(["a_x", "a_y", "a_z"], ["m"] * 3), lsl.default_layout())
    with pytest.raises(StreamError, match="unit 'furlongs'"):
        lsl._mocap_mapping(_info(["L_THUMB_x", "L_THUMB_y", "L_THUMB_z"], ["furlongs"] * 3), lsl.default_layout())
    with pytest.raises(StreamError, match="lacks coordinates"):
        lsl._mocap_mapping(_info(["L_THUMB_x", "L_THUMB_y"], ["m"] * 2), lsl.default_layout())
    with pytest.raises(StreamError, match="FSR channels .*R_FSR_LITTLE"):
        lsl._fsr_mapping(_info(lsl.fsr_labels()[:9], ["a.u."] * 9, stype="FSR"), lsl.default_layout())
    with pytest.raises(StreamError, match="no channel labels"):
        lsl._mocap_mapping(_info([], [], n=12), lsl.default_layout())


def _bare_source(fsr_t, fsr_v, snap=1e-4, wait=0.25):
    src = object.__new__(lsl.LslSource)
    src.fsr_snap, src.fsr_wait, src.fsr_held, src.nudged = snap, wait, 0, 0
    src._ft = np.asarray(fsr_t, float)
    src._fv = np.asarray(fsr_v, float)
    return src


def test_fsr_alignment_interpolates_snaps_and_holds():
    ft = np.array([0.0, 0.01, 0.02])
    fv = np.stack([np.full(10, 0.0), np.full(10, 1.0), np.full(10, 3.0)])
    src = _bare_source(ft, fv)
    out = src._align_fsr(np.array([0.005, 0.01 + 5e-5, 0.015, 0.05]))
    assert out.shape == (4, 2, 5)
    assert np.allclose(out[0], 0.5)          # halfway between 0 and 1
    assert np.all(out[1] == 1.0)             # within the snap tolerance: the sample itself
    assert np.allclose(out[2], 2.0)          # halfway between 1 and 3
    assert np.all(out[3] == 3.0) and src.fsr_held == 1  # past the last FSR sample: held, and counted


def test_no_stream_is_a_clear_error():
    with pytest.raises(StreamError, match="no LSL stream of type 'Mocap' named"):
        lsl.LslSource(name=unique_name(), timeout=0.3)


def test_configure_cannot_switch_modes():
    lsl._lsl()
    with pytest.raises(StreamError, match="already configured for loopback"):
        lsl.configure(network=True)


# -- round trips on loopback --------------------------------------------------------------------------------

def _replay_thread(rec, name, reports, progress=None, **kw):
    def run():
        def on_chunk(i, total):
            if progress is not None:
                progress.append((time.monotonic(), i))

        reports.append(lsl.replay(rec, name=name, wait=20.0, on_chunk=on_chunk, **kw))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


@pytest.mark.lsl
def test_replay_record_round_trip_bit_for_bit(tmp_path):
    rec = stream_recording(4.0)
    name = unique_name()
    reports = []
    th = _replay_thread(rec, name, reports)
    rep = lsl.record(tmp_path / "r.h5", name=name, timeout=10.0, idle=1.5)
    th.join(10)
    back = load_recording(tmp_path / "r.h5")
    assert rep.frames == back.n_frames == rec.n_frames
    assert rep.late_frames == 0 and rep.fsr_held == 0
    assert np.array_equal(back.diodes, rec.diodes, equal_nan=True)
    assert np.array_equal(back.fsr, rec.fsr)
    # LSL's clock synchronisation may move the stamps by its offset estimate (microseconds on one machine)
    assert np.max(np.abs(back.t - rec.t)) < 1e-4
    # pacing is a timing property, loose here: other jobs share the 2 cores (the benchmark reports it tight)
    assert abs(reports[0].end_drift_s) < 0.5 and reports[0].frames == rec.n_frames


@pytest.mark.lsl
def test_record_stops_after_duration(tmp_path):
    rec = stream_recording(3.0)
    name = unique_name()
    reports = []
    th = _replay_thread(rec, name, reports)
    rep = lsl.record(tmp_path / "d.h5", name=name, duration=1.0, timeout=10.0, idle=3.0)
    th.join(10)
    back = load_recording(tmp_path / "d.h5")
    assert back.n_frames == rep.frames == 480  # [0, 1) s at 480 Hz
    assert np.array_equal(back.diodes, rec.diodes[:480], equal_nan=True)


def _record_subprocess(out, name, duration=None, idle=3.0):
    cmd = [sys.executable, "-m", "dualgrasp_fg.cli", "record", "--out", str(out), "--name", name,
           "--idle", str(idle), "--timeout", "20", "--quiet"]
    if duration is not None:
        cmd += ["--duration", str(duration)]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_file(path, proc, timeout=20.0):
    deadline = time.monotonic() + timeout
    while not Path(path).exists():
        if proc.poll() is not None:
            raise AssertionError(f"recorder exited early: {proc.stderr.read()}")
        if time.monotonic() > deadline:
            raise AssertionError("recorder never created its file")
        time.sleep(0.05)


@pytest.mark.lsl
def test_sigkill_leaves_a_readable_file_missing_at_most_one_second(tmp_path):
    rec = stream_recording(8.0)
    name = unique_name()
    out = tmp_path / "killed.h5"
    proc = _record_subprocess(out, name)
    reports, progress = [], []
    th = _replay_thread(rec, name, reports, progress)
    try:
        _wait_for_file(out, proc)
        deadline = time.monotonic() + 30.0
        while (not progress or progress[-1][1] < 4 * 480) and time.monotonic() < deadline:
            time.sleep(0.05)  # until about 4 s of data have been pushed, however loaded the machine is
        assert progress, "the replay never started"
        pushed = progress[-1][1]  # frames pushed at the moment of the kill
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    th.join(15)
    back = load_recording(out)  # a killed SWMR writer: must still read
    lost = pushed - back.n_frames
    assert back.n_frames > 0 and lost <= 480, f"lost {lost} frames (> 1 s at 480 Hz)"
    n = back.n_frames
    assert np.array_equal(back.diodes, rec.diodes[:n], equal_nan=True)
    assert np.array_equal(back.fsr, rec.fsr[:n])


def _long_round_trip(tmp_path, seconds):
    rec = stream_recording(seconds, seed=1)
    src = tmp_path / "src.h5"
    save_recording(rec, src)
    name = unique_name()
    out = tmp_path / "long.h5"
    proc = _record_subprocess(out, name, idle=3.0)
    t0 = time.monotonic()
    rp = subprocess.run([sys.executable, "-m", "dualgrasp_fg.cli", "replay", str(src), "--name", name,
                         "--wait", "30"], cwd=REPO, capture_output=True, text=True, timeout=seconds + 60)
    wall = time.monotonic() - t0
    try:
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rp.returncode == 0, rp.stderr
    assert proc.returncode == 0, proc.stderr.read()
    back = load_recording(out)
    assert back.n_frames == rec.n_frames, f"{rec.n_frames - back.n_frames} frames lost"
    assert np.array_equal(back.diodes, rec.diodes, equal_nan=True)
    assert np.array_equal(back.fsr, rec.fsr)
    assert np.max(np.abs(back.t - rec.t)) < 1e-4
    # no drift: the replay took the recording's duration in wall time (plus start-up)
    assert wall < seconds + 15
    return back


@pytest.mark.lsl
def test_replay_record_cli_10s_no_frame_lost(tmp_path):
    _long_round_trip(tmp_path, 10.0)


@pytest.mark.lsl
@pytest.mark.slow
def test_replay_record_cli_60s_at_480hz_no_frame_lost(tmp_path):
    _long_round_trip(tmp_path, 60.0)


def test_record_cli_bad_duration(tmp_path):
    from dualgrasp_fg.cli import main

    with pytest.raises(SystemExit) as exit_:  # bad usage (exit 2), before any stream is looked for
        main(["record", "--out", str(tmp_path / "x.h5"), "--duration", "-1"])
    assert exit_.value.code == 2
