"""Foundation: the Recording, its validation, the layout, the HDF5 format and the command line."""

import dataclasses
import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dualgrasp_fg as dg
from dualgrasp_fg.errors import DualgraspError, FileFormatError, LayoutError, RecordingError
from dualgrasp_fg.io import RecordingFile, RecordingWriter, load_recording, save_recording
from dualgrasp_fg.recording import recordings_equal

from .conftest import tiny_recording


def test_recording_is_immutable():
    rec = tiny_recording()
    with pytest.raises(ValueError):
        rec.diodes[0, 0, 0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        rec.t = rec.t  # type: ignore[misc]
    assert rec.n_frames == 50 and abs(rec.rate - 100.0) < 1e-9


def test_recording_copies_its_input():
    t = np.arange(10) / 10.0
    d = np.full((10, 2, 9, 3), 0.5)
    rec = dg.Recording(t=t, diodes=d, fsr=None)
    d[0] = 7.0
    assert rec.diodes[0, 0, 0, 0] == 0.5


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(diodes=np.zeros((50, 2, 8, 3))), "has 8 diodes per hand"),
        (dict(diodes=np.zeros((49, 2, 9, 3))), "diodes must have shape [50, 2, 9, 3], got [49, 2, 9, 3]"),
        (dict(fsr=np.zeros((50, 2, 4))), "fsr has 4 channels per hand"),
        (dict(t=np.r_[0.0, 0.02, 0.01, np.arange(3, 50) / 100]), "strictly increasing, but frame 2"),
        (dict(t=np.r_[np.nan, np.arange(1, 50) / 100]), "frame 0 is nan"),
    ],
)
def test_validation_errors_name_what_and_where(change, message):
    rec = tiny_recording()
    kw = dict(t=rec.t, diodes=rec.diodes, fsr=rec.fsr)
    kw.update(change)
    with pytest.raises(RecordingError) as e:
        dg.Recording(**kw)
    assert message in str(e.value)


def test_non_finite_fsr_names_the_channel_and_frame():
    rec = tiny_recording()
    fsr = np.array(rec.fsr)
    fsr[17, 1, 2] = np.inf
    with pytest.raises(RecordingError, match=r"R_FSR_MIDDLE .*frame 17"):
        dg.Recording(t=rec.t, diodes=rec.diodes, fsr=fsr)


def test_millimetres_are_caught():
    rec = tiny_recording()
    with pytest.raises(RecordingError, match="look like millimetres"):
        dg.Recording(t=rec.t, diodes=np.asarray(rec.diodes) * 1000.0, fsr=rec.fsr)


def test_partial_nan_and_inf_are_caught():
    rec = tiny_recording()
    d = np.array(rec.diodes)
    d[3, 0, 5] = [0.1, np.nan, 0.2]
    with pytest.raises(RecordingError, match="frame 3, hand 0, diode BACK1 has some but not all"):
        dg.Recording(t=rec.t, diodes=d, fsr=rec.fsr)
    d[3, 0, 5] = [0.1, np.inf, 0.2]
    with pytest.raises(RecordingError, match="infinite"):
        dg.Recording(t=rec.t, diodes=d, fsr=rec.fsr)


def test_exception_hierarchy():
    for cls in (LayoutError, RecordingError, FileFormatError, dg.TimelineError, dg.EstimationError, dg.ReaderError):
        assert issubclass(cls, DualgraspError)


def test_default_layout_names():
    lay = dg.default_layout()
    assert lay.marker_names(0, 0) == ("L_THUMB",)
    assert lay.marker_names(1, 8) == ("R_WRIST",)
    assert lay.fsr_names(1, 4) == ("R_FSR_LITTLE",)
    found = lay.find_markers(["R_BACK1", "subject:L_THUMB", "junk"])
    assert found == {(1, 5): 0, (0, 0): 1}


def test_layout_toml(tmp_path):
    p = tmp_path / "LAYOUT.toml"
    p.write_text(
        """
name = "lab A"
[markers.left]
THUMB = "LThumbNail"
WRIST = ""
[markers.right]
index = ["RIdx", "RightIndex"]
[fsr.right]
thumb = "Analog 1"
[axes]
up = "Y"
"""
    )
    lay = dg.load_layout(p)
    assert lay.name == "lab A" and lay.up_axis == "y"
    assert lay.marker_names(0, 0) == ("LThumbNail",)
    assert lay.marker_names(0, 8) == ()
    assert lay.marker_names(1, 1) == ("RIdx", "RightIndex")
    assert lay.fsr_names(1, 0) == ("Analog 1",)
    assert lay.find_markers(["RightIndex"]) == {(1, 1): 0}
    # round trip through the stored form
    assert dg.GloveLayout.from_dict(json.loads(lay.to_json())) == lay


@pytest.mark.parametrize(
    "text, message",
    [
        ("[markers.left]\nPINKY = 'x'\n", "'PINKY' is not a role"),
        ("[markers.middle]\nTHUMB = 'x'\n", "is not a hand"),
        ("[axes]\nup = 'w'\n", "must be one of x, y, z"),
        ("[markers.left]\nTHUMB = 'A'\nINDEX = 'A'\n", "given to both"),
        ("[colours]\n", "unknown section"),
        ("[markers.left\n", "not valid TOML"),
        ("[index_order]\nmarkers = ['L_THUMB', 'L_TOE']\n", "'L_TOE' is not a role name"),
    ],
)
def test_layout_toml_errors(tmp_path, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(LayoutError) as e:
        dg.load_layout(p)
    assert message in str(e.value) and str(p) in str(e.value)


def _truth_for(rec):
    T = rec.n_frames
    eye = np.broadcast_to(np.eye(4), (T, 4, 4))
    g = dg.TrueGrasp(hand=1, start=2, end=30, fingers=(True, True, True, True, False), part="body",
                     contacts_object=np.r_[np.zeros((4, 3)), np.full((1, 3), np.nan)], diodes_object=np.ones((9, 3)) * 0.01)
    return dg.GroundTruth(world_T_object=eye, world_T_hand=np.broadcast_to(np.eye(4), (T, 2, 4, 4)),
                          hand_diodes=np.zeros((T, 2, 9, 3)), contact=np.zeros((T, 2, 5), bool), grasps=(g,),
                          diode_offsets=np.full((2, 5), 0.01), object_name="thing", part_names=("body",))


def test_hdf5_round_trip_with_truth_and_calibration(tmp_path):
    rec = tiny_recording(T=60)
    cal = dg.CalibrationSession(t=np.arange(5) / 10, diodes=np.full((5, 2, 9, 3), 0.2), fsr=np.ones((5, 2, 5)),
                                plane=[0, 0, 2.0, -0.0])
    rec = dataclasses.replace(rec, calibration=cal, truth=_truth_for(rec))
    path = save_recording(rec, tmp_path / "r.h5")
    back = load_recording(path)
    assert recordings_equal(rec, back) and rec == back
    assert np.isnan(back.diodes).sum() == np.isnan(rec.diodes).sum() > 0
    np.testing.assert_array_equal(back.calibration.plane, [0, 0, 1, 0])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    T=st.integers(2, 40),
    seed=st.integers(0, 2**31 - 1),
    nan_rate=st.floats(0, 1),
    with_fsr=st.booleans(),
    meta=st.dictionaries(st.text(min_size=1, max_size=8), st.text(max_size=12), max_size=3),
)
def test_hdf5_round_trip_property(tmp_path_factory, T, seed, nan_rate, with_fsr, meta):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(1e-4, 0.1, T))
    d = rng.uniform(-2, 2, (T, 2, 9, 3))
    d[rng.random((T, 2, 9)) < nan_rate] = np.nan
    rec = dg.Recording(t=t, diodes=d, fsr=rng.normal(size=(T, 2, 5)) if with_fsr else None, meta=meta)
    path = tmp_path_factory.mktemp("rt") / "r.h5"
    back = load_recording(save_recording(rec, path))
    assert back == rec


def test_chunked_reading(tmp_path):
    rec = tiny_recording(T=1000)
    path = save_recording(rec, tmp_path / "r.h5")
    with RecordingFile(path) as f:
        parts = list(f.iter_chunks(300))
        assert [p[0] for p in parts] == [0, 300, 600, 900]
        np.testing.assert_array_equal(np.concatenate([p[2] for p in parts]), rec.diodes)
        np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), rec.t)


def test_bad_files(tmp_path):
    rec = tiny_recording()
    path = save_recording(rec, tmp_path / "r.h5")
    # truncated
    data = path.read_bytes()
    (tmp_path / "trunc.h5").write_bytes(data[: len(data) // 3])
    with pytest.raises(FileFormatError, match="trunc.h5: not a readable HDF5 file"):
        load_recording(tmp_path / "trunc.h5")
    # newer version
    import shutil

    shutil.copy(path, tmp_path / "new.h5")
    with h5py.File(tmp_path / "new.h5", "a") as f:
        f.attrs["version"] = 99
    with pytest.raises(FileFormatError, match="newer dualgrasp_fg .*upgrade"):
        load_recording(tmp_path / "new.h5")
    # missing dataset
    shutil.copy(path, tmp_path / "miss.h5")
    with h5py.File(tmp_path / "miss.h5", "a") as f:
        del f["diodes"]
    with pytest.raises(FileFormatError, match=r"/diodes is missing"):
        load_recording(tmp_path / "miss.h5")
    # not ours
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = 1
    with pytest.raises(FileFormatError, match="not a dualgrasp recording"):
        load_recording(tmp_path / "other.h5")
    with pytest.raises(FileFormatError, match="no such file"):
        load_recording(tmp_path / "absent.h5")


def test_writer_appends_and_file_reads_mid_write(tmp_path):
    rec = tiny_recording(T=200)
    path = tmp_path / "stream.h5"
    w = RecordingWriter(path, rate=100.0, flush_seconds=0.1)
    for s in range(0, 200, 37):
        w.append(rec.t[s : s + 37], rec.diodes[s : s + 37], rec.fsr[s : s + 37])
    w.close()
    back = load_recording(path)
    np.testing.assert_array_equal(back.diodes, rec.diodes)
    np.testing.assert_array_equal(back.fsr, rec.fsr)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "dualgrasp_fg.cli", *args], capture_output=True, text=True)


def test_cli_help_and_version():
    r = _cli("--help")
    assert r.returncode == 0 and "demo" in r.stdout
    r = _cli("--version")
    assert r.returncode == 0 and dg.__version__ in r.stdout
    r = _cli("no-such-command")
    assert r.returncode == 2


def test_drivers_import():
    import drivers  # noqa: F401


def test_writer_refuses_to_overwrite(tmp_path):
    path = tmp_path / "exists.h5"
    path.write_bytes(b"precious")
    with pytest.raises(FileFormatError, match="already exists"):
        RecordingWriter(path)
    assert path.read_bytes() == b"precious"
    w = RecordingWriter(path, overwrite=True)
    w.append(np.arange(3) / 100.0, np.full((3, 2, 9, 3), 0.5), np.zeros((3, 2, 5)))
    w.close()
    assert load_recording(path).n_frames == 3


def test_runs_are_the_maximal_true_ranges():
    from dualgrasp_fg._arrays import runs

    s, e = runs(np.array([1, 1, 0, 1, 0, 0, 1], bool))
    assert s.tolist() == [0, 3, 6] and e.tolist() == [2, 4, 7]
    s, e = runs(np.zeros(4, bool))
    assert s.size == 0 and e.size == 0


def test_the_library_core_does_not_import_the_drivers():
    """The layer rule: drivers build Recordings, the command line (and the bench, which is not core) wires
    them; no other module of dualgrasp_fg imports ``drivers``, and ``import dualgrasp_fg`` loads none."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "dualgrasp_fg"
    offenders = []
    for f in root.rglob("*.py"):
        if f.relative_to(root).parts[0] in ("cli", "bench"):
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            offenders += [f"{f.relative_to(root)}: {n}" for n in names if n == "drivers" or n.startswith("drivers.")]
    assert not offenders, offenders
    code = "import sys, dualgrasp_fg; print(sorted(m for m in sys.modules if m.split('.')[0] == 'drivers'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_layout_object_markers_round_trip_and_match(tmp_path):
    from dualgrasp_fg.layout import GloveLayout, load_layout

    p = tmp_path / "LAYOUT.toml"
    p.write_text('[object]\nmarkers = ["Obj1", ["Obj2", "Bottle2"]]\n')
    lay = load_layout(p)
    assert lay.object_markers == (("Obj1",), ("Obj2", "Bottle2"))
    assert lay.object_marker_names() == ("Obj1", "Obj2")
    assert lay.find_object_markers(["x", "subject:bottle2", "OBJ1"]) == {0: 2, 1: 1}
    assert GloveLayout.from_dict(lay.to_dict()) == lay
    p.write_text('[object]\nmarkers = ["L_THUMB"]\n')
    with pytest.raises(LayoutError, match="L_THUMB"):
        load_layout(p)
    p.write_text('[object]\nnames = ["Obj1"]\n')
    with pytest.raises(LayoutError, match=r"\[object\]"):
        load_layout(p)


def test_recording_object_markers_checked_against_layout():
    rec = tiny_recording()
    lay = dataclasses.replace(rec.layout, object_markers=(("O1",), ("O2",)))
    m = np.zeros((rec.n_frames, 2, 3))
    m[3, 1] = np.nan
    ok = dataclasses.replace(rec, layout=lay, object_markers=m)
    assert ok.object_markers.shape == (rec.n_frames, 2, 3) and not ok.object_markers.flags.writeable
    with pytest.raises(RecordingError, match="names 0"):
        dataclasses.replace(rec, object_markers=m)
    m[4, 0, 1] = np.nan
    with pytest.raises(RecordingError, match="O1 at frame 4"):
        dataclasses.replace(rec, layout=lay, object_markers=m)
