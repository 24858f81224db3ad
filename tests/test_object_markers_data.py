"""Markers fixed on the object, the data side: the simulator places and sees them, every reader and writer
keeps them, ``evaluate --truth-markers`` scores a model against them, ``info`` lists them."""

import dataclasses
import hashlib
import subprocess
import sys

import numpy as np
import pytest

import dualgrasp_fg as dg
from drivers import c3d, csv, tsv
from drivers.sim import OBJECTS, simulate
from drivers.sim.markers import MARKER_STANDOFF
from dualgrasp_fg.io import RecordingWriter, load_recording, recording_fingerprint, save_recording
from dualgrasp_fg.layout import default_layout

SIM = dict(seed=2, rate=60.0, grasps=2)


@pytest.fixture(scope="module")
def plain():
    return simulate("bottle", **SIM)


@pytest.fixture(scope="module")
def marked():
    return simulate("bottle", object_markers=3, **SIM)


def _layout(*names):
    return dataclasses.replace(default_layout(), object_markers=tuple((n,) for n in names))


def _world(truth):
    W = truth.world_T_object
    return np.einsum("tij,mj->tmi", W[:, :3, :3], truth.object_markers) + W[:, None, :3, 3]


# -- simulator ----------------------------------------------------------------------------------------------
def test_markers_leave_the_gloves_data_bit_identical(plain, marked):
    # golden values of this seed before object markers existed: the same recording, bit for bit
    assert recording_fingerprint(plain) == "ce3c3677ab6821b0"
    assert hashlib.sha256(np.ascontiguousarray(plain.fsr).tobytes()).hexdigest()[:16] == "144b77dd18708bb2"
    assert plain.object_markers is None and plain.truth.object_markers is None and plain.layout == default_layout()
    assert recording_fingerprint(marked) == recording_fingerprint(plain)
    assert np.array_equal(marked.fsr, plain.fsr)
    assert np.array_equal(marked.calibration.diodes, plain.calibration.diodes, equal_nan=True)
    assert np.array_equal(marked.truth.world_T_object, plain.truth.world_T_object)
    assert {k: v for k, v in marked.meta.items() if k != "params"} == {k: v for k, v in plain.meta.items() if k != "params"}


def test_markers_sit_spread_on_the_surface_named_in_the_layout(marked):
    m = marked.truth.object_markers
    assert m.shape == (3, 3) and marked.object_markers.shape == (marked.n_frames, 3, 3)
    assert marked.layout.object_marker_names() == ("OBJ1", "OBJ2", "OBJ3")
    obj = OBJECTS["bottle"]
    d = obj.sdf(m)
    assert np.all(d > 0.6 * MARKER_STANDOFF) and np.all(d < MARKER_STANDOFF + 1e-9)
    gaps = [np.linalg.norm(m[i] - m[j]) for i in range(3) for j in range(i)]
    assert min(gaps) > 0.5 * obj.bounding_radius  # farthest-point: never bunched up


def test_noise_free_sightings_are_the_rigid_truth(marked):
    rec = simulate("bottle", noise="noise-free", object_markers=3, **SIM)
    assert np.array_equal(rec.truth.object_markers, marked.truth.object_markers)  # placement: not the noise's
    assert np.isfinite(rec.object_markers).all()
    assert np.max(np.abs(rec.object_markers - _world(rec.truth))) < 1e-12


def test_default_noise_sightings_are_noisy_and_sometimes_hidden(marked):
    e = marked.object_markers - _world(marked.truth)
    seen = np.isfinite(e[..., 0])
    assert 0.5 < seen.mean() < 1.0  # occlusion by the object and dropouts hide some
    good = np.abs(e[seen]).max(axis=-1) < 0.01  # the outliers are 2-6 cm off
    rms = np.sqrt(np.mean(e[seen][good] ** 2))
    assert 0.3e-3 < rms < 0.9e-3  # white 0.4 mm + slow 0.4 mm per axis: 0.57 mm


def test_markers_are_hidden_by_the_object_itself():
    # no dropouts: an unseen sample faces away from the cameras or is behind a part of the object (the drill's
    # handle hides markers on its core); without the object's occlusion only the facing-away ones stay hidden
    kw = dict(noise="default", object_markers=6, dropout_rate=0.0, **SIM)
    seen = np.isfinite(simulate("drill", **kw).object_markers[..., 0])
    assert (~seen).any() and seen.any(axis=0).all()
    seen_through = np.isfinite(simulate("drill", object_occludes=False, **kw).object_markers[..., 0])
    assert seen_through.mean() > seen.mean() and not (seen & ~seen_through).any()


def test_simulate_rejects_a_bad_marker_count():
    with pytest.raises(dg.DualgraspError, match="object_markers"):
        simulate("bottle", object_markers=-1, **SIM)
    with pytest.raises(dg.DualgraspError, match="0..32"):
        simulate("bottle", object_markers=33, **SIM)


# -- readers and writers --------------------------------------------------------------------------------------
def _write_tsv(rec, path):
    """A QTM-style TSV export (mm, Frame/Time columns) of the diodes and the object markers."""
    names = [n for h in default_layout().markers for (n, *_) in h] + list(rec.layout.object_marker_names())
    T = rec.n_frames
    xyz = np.concatenate([rec.diodes.reshape(T, -1, 3), rec.object_markers], axis=1) * 1000.0
    head = [f"NO_OF_FRAMES\t{T}", f"FREQUENCY\t{rec.rate:g}", f"NO_OF_MARKERS\t{len(names)}",
            "MARKER_NAMES\t" + "\t".join(names),
            "Frame\tTime\t" + "\t".join(f"{n} {a}" for n in names for a in "XYZ")]
    rows = [f"{i + 1}\t{float(rec.t[i])!r}\t" + "\t".join("" if v != v else repr(v) for v in xyz[i].ravel().tolist())
            for i in range(T)]
    path.write_text("\n".join(head + rows) + "\n")


@pytest.mark.parametrize("fmt", ["h5", "c3d", "csv", "tsv"])
def test_round_trip_keeps_the_object_markers(marked, tmp_path, fmt):
    p = tmp_path / f"r.{fmt}"
    lay = _layout("OBJ1", "OBJ2", "OBJ3")
    if fmt == "h5":
        save_recording(marked, p)
        back = load_recording(p)
        assert np.array_equal(back.truth.object_markers, marked.truth.object_markers)
        assert back.layout == marked.layout
    elif fmt == "tsv":
        _write_tsv(marked, p)
        back = tsv.read(p, layout=lay)
    else:
        {"c3d": c3d, "csv": csv}[fmt].write(marked, p)
        back = {"c3d": c3d, "csv": csv}[fmt].read(p, layout=lay)
    assert np.array_equal(np.isnan(back.object_markers), np.isnan(marked.object_markers))
    tol = 0.0 if fmt in ("h5", "csv") else 1e-12  # C3D: float32 + residual channels; TSV: via mm
    assert np.nanmax(np.abs(back.object_markers - marked.object_markers)) <= tol
    assert np.nanmax(np.abs(back.diodes - marked.diodes)) <= tol
    if fmt != "h5":
        assert back.meta["object_markers_found"] == "OBJ1=OBJ1,OBJ2=OBJ2,OBJ3=OBJ3"
        assert dg.read_recording(p).object_markers is None  # a layout naming no object markers ignores them
        part = dg.read_recording(p, layout=_layout("obj3", "OBJX"))  # case-insensitive; a missing one is NaN
        assert np.array_equal(part.object_markers[:, 0], back.object_markers[:, 2], equal_nan=True)
        assert np.isnan(part.object_markers[:, 1]).all() and part.meta["object_markers_missing"] == "OBJX"


def test_hdf5_read_with_another_layout_reorders_the_markers(marked, tmp_path):
    p = tmp_path / "r.h5"
    save_recording(marked, p)
    back = dg.read_recording(p, layout=_layout("OBJ3", "OBJ1"))
    assert np.array_equal(back.object_markers, marked.object_markers[:, [2, 0]], equal_nan=True)
    assert np.array_equal(back.truth.object_markers, marked.truth.object_markers[[2, 0]])
    assert dg.read_recording(p, layout=default_layout()).object_markers is None


def test_recording_writer_appends_object_markers(marked, tmp_path):
    p = tmp_path / "w.h5"
    with RecordingWriter(p, layout=marked.layout, rate=marked.rate) as w:
        w.append(marked.t[:100], marked.diodes[:100], marked.fsr[:100], object_markers=marked.object_markers[:100])
        w.append(marked.t[100:150], marked.diodes[100:150], marked.fsr[100:150])  # none given: unseen
    back = load_recording(p)
    assert np.array_equal(back.object_markers[:100], marked.object_markers[:100], equal_nan=True)
    assert np.isnan(back.object_markers[100:]).all()
    with RecordingWriter(tmp_path / "x.h5", rate=60.0) as w, pytest.raises(dg.DualgraspError, match=r"\[object\]"):
        w.append(marked.t[:2], marked.diodes[:2], marked.fsr[:2], object_markers=marked.object_markers[:2])


def test_cli_simulate_object_markers(tmp_path):
    out = tmp_path / "s.h5"
    cmd = [sys.executable, "-m", "dualgrasp_fg.cli", "simulate", "--object", "bottle", "--seed", "2", "--rate", "60",
           "--grasps", "2", "--object-markers", "3", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "3 object markers" in r.stdout
    assert load_recording(out).object_markers.shape[1:] == (3, 3)
    r = subprocess.run(cmd[:-4] + ["--object-markers", "40", "--out", str(tmp_path / "t.h5")], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "--object-markers" in r.stderr and "0..32" in r.stderr
