"""File readers and writers: C3D, Qualisys TSV, CSV, XDF (drivers/c3d, tsv, csv, xdf, _common).

Real recordings come from ../shared/real-data (fixture ``real_data`` skips when it is absent); every other
file is made here, by our writers or by other tools (the ``c3d`` package's Writer, a minimal XDF writer), so
that a reader is never checked only against its own writer.
"""

from __future__ import annotations

import dataclasses
import struct
import warnings
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
import pytest

import drivers.c3d as dc3d
import drivers.csv as dcsv
import drivers.tsv as dtsv
import drivers.xdf as dxdf
from dualgrasp_fg import Recording, default_layout, load_layout
from dualgrasp_fg.errors import DualgraspError, ReaderError
from dualgrasp_fg.layout import DIODE_ROLES, FINGERS, GloveLayout, fsr_name, role_name

from .conftest import tiny_recording

DATA = Path(__file__).parent / "data"
TSV_NAME = "hand_embodiment_recording.tsv"
C3D_NAME = "ktk_kinematics_racing_propulsion.c3d"


# -- helpers ----------------------------------------------------------------------------------------------

def glove_recording(T=240, seed=1, rate=120.0, t0=0.0, with_fsr=True) -> Recording:
    """Two gloves moving smoothly near (0.4, 0, 1) m, with gaps, and smooth FSR signals."""
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(T) / rate
    shape = 0.08 * rng.standard_normal((2, 9, 3))
    drift = np.stack([0.2 * np.sin(2 * np.pi * 0.3 * t), 0.1 * np.cos(2 * np.pi * 0.2 * t), 0.05 * t], axis=1)
    diodes = np.array([0.4, 0.0, 1.0]) + shape[None] + drift[:, None, None, :]
    diodes = diodes + 1e-4 * rng.standard_normal(diodes.shape)
    diodes[rng.random((T, 2, 9)) < 0.08] = np.nan
    fsr = None
    if with_fsr:
        fsr = 2.0 + np.sin(2 * np.pi * 0.5 * t[:, None, None] + rng.uniform(0, 6, (1, 2, 5)))
    return Recording(t=t, diodes=diodes, fsr=fsr, meta={"source": "glove_recording", "generator": "tests"})


def layout_from(tmp_path: Path, text: str, name: str = "LAYOUT.toml") -> GloveLayout:
    p = tmp_path / name
    p.write_text(text)
    return load_layout(p)


def c3d_with(path: Path, labels, points_mm, rate=100.0, units="mm  ", residual=None, first_frame=1):
    """A C3D written by the pure-Python ``c3d`` package (another tool than our writer). ``points_mm`` [T, M, 3]."""
    import c3d

    w = c3d.Writer(point_rate=float(rate), analog_rate=0.0, point_scale=-1.0, point_units=units)
    w.set_point_labels(list(labels))
    w.set_start_frame(first_frame)
    frames = []
    for i in range(points_mm.shape[0]):
        p = np.zeros((points_mm.shape[1], 5), np.float32)
        p[:, :3] = points_mm[i]
        if residual is not None:
            p[:, 3] = residual[i]
        frames.append((p, np.zeros((0, 0), np.float32)))
    w.add_frames(frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open(path, "wb") as fh:
            w.write(fh)
    return path


def c3d_ezc3d(path: Path, labels, points, rate, analog_labels=(), analog=None, units="m", analog_ratio=1):
    """A C3D written directly with ezc3d: ``points`` [T, M, 3], ``analog`` [C, T * ratio]."""
    import ezc3d

    c = ezc3d.c3d()
    T, M = points.shape[:2]
    pts = np.ones((4, M, T))
    pts[:3] = np.transpose(points, (2, 1, 0))
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = [units]
    c["data"]["points"] = pts
    if analog is not None:
        c["parameters"]["ANALOG"]["RATE"]["value"] = [rate * analog_ratio]
        c["parameters"]["ANALOG"]["LABELS"]["value"] = tuple(analog_labels)
        c["parameters"]["ANALOG"]["SCALE"]["value"] = [1.0] * len(analog_labels)
        c["parameters"]["ANALOG"]["OFFSET"]["value"] = [0] * len(analog_labels)
        c["data"]["analogs"] = np.asarray(analog, dtype=np.float64)[None]
    c.write(str(path))
    return path


def write_xdf(path: Path, streams: list[dict], chunk_samples: int = 10**9) -> Path:
    """A minimal XDF 1.0 file (FileHeader, StreamHeader, Samples, ClockOffset, StreamFooter chunks).

    Each stream: ``name``, ``type``, ``rate``, ``t [N]``, ``x [N, C]`` and optional ``channels`` (list of dicts
    of ``label``/``unit``/``type``/``marker``), as LabRecorder stores LSL stream infos.
    """
    out = bytearray(b"XDF:")

    def chunk(tag: int, content: bytes) -> None:
        n = len(content) + 2
        out.extend(bytes([4]) + n.to_bytes(4, "little") + tag.to_bytes(2, "little") + content)

    chunk(1, b'<?xml version="1.0"?><info><version>1.0</version></info>')
    for sid, s in enumerate(streams, 1):
        chans = "".join(
            "<channel>" + "".join(f"<{k}>{escape(str(v))}</{k}>" for k, v in ch.items()) + "</channel>"
            for ch in s.get("channels", [])
        )
        desc = f"<desc><channels>{chans}</channels></desc>" if s.get("channels") else "<desc/>"
        xml = (f'<?xml version="1.0"?><info><name>{s["name"]}</name><type>{s["type"]}</type>'
               f'<channel_count>{np.shape(s["x"])[1]}</channel_count><nominal_srate>{s["rate"]}</nominal_srate>'
               f'<channel_format>double64</channel_format><created_at>0</created_at>{desc}</info>')
        chunk(2, sid.to_bytes(4, "little") + xml.encode())
    n_max = max(len(s["t"]) for s in streams)
    for start in range(0, n_max, chunk_samples):  # interleaved Samples chunks, as LabRecorder writes them
        for sid, s in enumerate(streams, 1):
            t = np.asarray(s["t"], float)[start:start + chunk_samples]
            x = np.asarray(s["x"], "<f8")[start:start + chunk_samples]
            if not len(t):
                continue
            body = bytearray(sid.to_bytes(4, "little") + bytes([4]) + len(t).to_bytes(4, "little"))
            for ti, xi in zip(t, x):
                body += b"\x08" + struct.pack("<d", ti) + xi.tobytes()
            chunk(3, bytes(body))
            chunk(4, sid.to_bytes(4, "little") + struct.pack("<dd", t[-1], 0.0))
    for sid, s in enumerate(streams, 1):
        t = s["t"]
        xml = (f'<?xml version="1.0"?><info><first_timestamp>{t[0]}</first_timestamp><last_timestamp>{t[-1]}'
               f'</last_timestamp><sample_count>{len(t)}</sample_count></info>')
        chunk(6, sid.to_bytes(4, "little") + xml.encode())
    path.write_bytes(bytes(out))
    return path


def mocap_channels(unit="meters"):
    return [{"label": f"{role_name(h, r)}_{a}", "marker": role_name(h, r), "type": f"Position{a.upper()}", "unit": unit}
            for h in range(2) for r in range(len(DIODE_ROLES)) for a in "xyz"]


def fsr_channels():
    return [{"label": fsr_name(h, f), "type": "FSR", "unit": "a.u."} for h in range(2) for f in range(len(FINGERS))]


def same_nan(a, b) -> bool:
    return bool(np.array_equal(np.isnan(a), np.isnan(b)))


def max_err(a, b) -> float:
    return float(np.nanmax(np.abs(np.asarray(a) - np.asarray(b))))


def raises(fn, *args, match=None, **kw) -> str:
    """Call ``fn``; it must raise a ReaderError (a DualgraspError), whose message is returned and must name
    the file when a path is the first argument."""
    with pytest.raises(ReaderError) as info:
        fn(*args, **kw)
    msg = str(info.value)
    if args and isinstance(args[0], (str, Path)):
        assert str(args[0]) in msg, msg
    if match is not None:
        assert match in msg, msg
    assert "\n" not in msg, msg
    return msg


# -- real recordings --------------------------------------------------------------------------------------

def test_real_qualisys_tsv(real_data):
    layout = load_layout(DATA / "hand_embodiment_LAYOUT.toml")
    rec = dtsv.read(real_data / TSV_NAME, layout=layout)
    assert rec.n_frames == 6000
    assert rec.rate == pytest.approx(100.0, rel=1e-9)
    assert rec.t[0] == 0.0 and rec.t[-1] == pytest.approx(59.99)
    assert rec.fsr is None
    # The left glove is absent and there is no wrist marker: NaN throughout.
    assert np.isnan(rec.diodes[:, 0]).all() and np.isnan(rec.diodes[:, 1, 8]).all()
    # thumb_tip misses 493 frames (the README); 'nan' cells became NaN in all three coordinates.
    seen = rec.visible[:, 1]
    assert int((~seen[:, 0]).sum()) == 493
    assert seen[:, 5:8].all()
    # mm -> m: frame 0 of hand_top is 110.406, 135.075, 460.584 mm in the file.
    np.testing.assert_allclose(rec.diodes[0, 1, 7], [0.110406, 0.135075, 0.460584], rtol=0, atol=1e-12)
    # plausible hand sizes in metres: the back triad a few cm apart, fingertips within 0.25 m of it.
    back = rec.diodes[:, 1, 5:8]
    d = np.linalg.norm(back[:, 0] - back[:, 1], axis=-1)
    assert 0.01 < np.median(d) < 0.15
    reach = np.linalg.norm(rec.diodes[:, 1, :5] - back.mean(axis=1, keepdims=True), axis=-1)
    assert 0.03 < np.nanmedian(reach) < 0.25
    assert rec.meta["units"] == "mm" and "L_THUMB" in rec.meta["markers_missing"]
    assert "R_THUMB=thumb_tip" in rec.meta["markers_found"]


def test_real_c3d_metres_y_up(real_data):
    import ezc3d

    layout = load_layout(DATA / "ktk_LAYOUT.toml")
    rec = dc3d.read(real_data / C3D_NAME, layout=layout)
    assert rec.n_frames == 700
    assert rec.rate == pytest.approx(69.99, abs=0.01)
    assert rec.meta["units"] == "m" and rec.meta["reader"].startswith("drivers.c3d via ezc3d")
    assert rec.fsr is None
    # Only the back-of-hand clusters exist; GloveR1 misses 11 frames.
    assert rec.visible[:, :, 5:8].any() and not rec.visible[:, :, :5].any() and not rec.visible[:, :, 8].any()
    assert int((~rec.visible[:, 1, 5]).sum()) == 11
    # Y-up file rotated to Z-up: library z is the file's y, library y is minus the file's z.
    raw = ezc3d.c3d(str(real_data / C3D_NAME))
    i = list(raw["parameters"]["POINT"]["LABELS"]["value"]).index("GloveR2")
    p = raw["data"]["points"][:3, i, :].T
    np.testing.assert_allclose(rec.diodes[:, 1, 6], np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1), atol=1e-12)
    # metres, plausible: a glove cluster a few cm across, hands at about table height (0.9 m up after rotation).
    c = rec.diodes[:, :, 5:8]
    spread = np.nanmax(np.linalg.norm(c - np.nanmean(c, axis=2, keepdims=True), axis=-1), axis=2)
    assert 0.005 < np.nanmedian(spread) < 0.15
    assert 0.5 < np.nanmedian(c[..., 2]) < 1.5
    # the left hand is on +y (left) once Z-up.
    assert np.nanmedian(c[:, 0, :, 1]) > np.nanmedian(c[:, 1, :, 1])


def test_real_c3d_without_layout_names_what_it_has(real_data):
    msg = raises(dc3d.read, real_data / C3D_NAME, match="none of the markers")
    assert "GloveL1" in msg or "Probe1" in msg
    assert "--layout" in msg


def test_example_layouts_match_test_layouts():
    ex = Path(__file__).resolve().parents[1] / "examples" / "layouts"
    assert load_layout(ex / "hand_embodiment_qualisys.toml").markers == load_layout(DATA / "hand_embodiment_LAYOUT.toml").markers
    assert load_layout(ex / "kineticstoolkit_wheelchair_c3d.toml").up_axis == "y"


def test_info_shows_real_recordings(real_data):
    import subprocess
    import sys

    for name, lay in ((TSV_NAME, "hand_embodiment_LAYOUT.toml"), (C3D_NAME, "ktk_LAYOUT.toml")):
        r = subprocess.run([sys.executable, "-m", "dualgrasp_fg.cli", "info", str(real_data / name), "--layout",
                            str(DATA / lay)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert "BACK1" in r.stdout or "back1" in r.stdout.lower(), r.stdout


# -- C3D --------------------------------------------------------------------------------------------------

def test_c3d_round_trip_exact(tmp_path):
    rec = glove_recording()
    dc3d.write(rec, tmp_path / "r.c3d")
    back = dc3d.read(tmp_path / "r.c3d")
    assert same_nan(back.diodes, rec.diodes)
    assert max_err(back.diodes, rec.diodes) < 1e-12
    assert max_err(back.fsr, rec.fsr) < 1e-12
    assert max_err(back.t, rec.t) < 1e-12
    assert back.meta["precision"].startswith("float32 + dualgrasp")


def test_c3d_plain_float32_precision_and_analog_block_mean(tmp_path):
    """Without the residual channels positions come back at float32 precision — what C3D allows."""
    rec = glove_recording(t0=0.5)
    dc3d.write(rec, tmp_path / "p.c3d", exact=False, analog_per_frame=4)
    back = dc3d.read(tmp_path / "p.c3d")
    err = np.abs(back.diodes - rec.diodes)
    bound = 2.0 ** -24 * np.abs(rec.diodes)
    assert np.nanmax(err - bound) <= 0, "float32 rounding is at most half an ulp"
    assert np.nanmax(err) > 1e-9, "a plain float32 C3D cannot hold 1e-9 m at ~1 m: why exact=True exists"
    assert back.meta["analog_per_frame"] == "4" and back.meta["first_frame"] == "61"
    np.testing.assert_allclose(back.t, rec.t, atol=1e-9)  # first frame 61 at 120 Hz: t0 = 0.5 s
    assert np.max(np.abs(back.fsr - rec.fsr) - 2.0 ** -24 * np.abs(rec.fsr)) <= 0


def test_c3d_analog_resampled_by_block_mean_and_named_by_layout(tmp_path):
    T, k = 20, 3
    pts = np.array([0.3, 0.1, 0.9]) + 0.01 * np.arange(18 * 3).reshape(1, 18, 3) + np.zeros((T, 1, 1))
    labels = [f"sub:{role_name(h, r)}" for h in range(2) for r in range(9)]  # Vicon-style "Subject:Marker"
    names = [f"Analog{i}" for i in range(1, 11)] + ["EMG1"]
    analog = np.arange(11 * T * k, dtype=float).reshape(11, T * k)
    c3d_ezc3d(tmp_path / "a.c3d", labels, pts, 100.0, names, analog, analog_ratio=k)
    lay = layout_from(tmp_path, "[fsr.left]\n" + "".join(f'{f} = "Analog{i + 1}"\n' for i, f in enumerate(FINGERS))
                      + "[fsr.right]\n" + "".join(f'{f} = "Analog{i + 6}"\n' for i, f in enumerate(FINGERS)))
    rec = dc3d.read(tmp_path / "a.c3d", layout=lay)
    expect = analog.reshape(11, T, k).mean(axis=2).T  # [T, 11]
    np.testing.assert_allclose(rec.fsr[:, 0, :], expect[:, 0:5], atol=1e-4)  # float32 storage of values < 700
    np.testing.assert_allclose(rec.fsr[:, 1, :], expect[:, 5:10], atol=1e-4)
    assert rec.fsr[1, 0, 0] == pytest.approx(np.mean([3, 4, 5]))
    assert "mean of the 3 analog samples" in rec.meta["fsr_resampling"]
    assert "L_FSR_THUMB=Analog1" in rec.meta["fsr_channels"]


def test_c3d_units_mm_residual_and_first_frame_from_another_writer(tmp_path):
    T = 6
    pts = np.zeros((T, 3, 3))
    pts[:, 0] = [100.0, 200.0, 900.0]
    pts[:, 1] = [150.0, 220.0, 910.0]
    pts[:, 2] = [120.0, 260.0, 905.0]
    res = np.zeros((T, 3))
    res[2, 1] = -1  # not seen, though its coordinates are written
    c3d_with(tmp_path / "mm.c3d", ["L_BACK1", "L_BACK2", "L_BACK3"], pts, rate=50.0, residual=res, first_frame=11)
    rec = dc3d.read(tmp_path / "mm.c3d")
    assert rec.meta["units"].strip() == "mm"
    np.testing.assert_allclose(rec.diodes[0, 0, 5], [0.1, 0.2, 0.9], atol=1e-7)
    assert np.isnan(rec.diodes[2, 0, 6]).all() and not np.isnan(rec.diodes[3, 0, 6]).any()
    assert rec.t[0] == pytest.approx(10 / 50.0) and rec.rate == pytest.approx(50.0)
    assert np.isnan(rec.diodes[:, 1]).all()  # no right glove in the file
    # the units argument overrides the file: taken as metres, these are no glove
    with pytest.raises(DualgraspError, match="look like millimetres"):
        dc3d.read(tmp_path / "mm.c3d", units="m")
    cm = dc3d.read(tmp_path / "mm.c3d", units="cm")
    assert cm.meta["units_from"] == "argument"
    np.testing.assert_allclose(cm.diodes[0, 0, 5], [1.0, 2.0, 9.0], atol=1e-6)


def test_c3d_unknown_unit_is_an_error(tmp_path):
    pts = np.full((4, 2, 3), 5.0)
    c3d_with(tmp_path / "in.c3d", ["L_BACK1", "L_BACK2"], pts, units="in  ")
    msg = raises(dc3d.read, tmp_path / "in.c3d", match="'in'")
    assert "POINT:UNITS" in msg and "mm" in msg


def _strip_parameters(src: Path, dst: Path) -> Path:
    """PhaseSpace-like: keep the header and data, blank the parameter section (no labels, no units)."""
    b = bytearray(src.read_bytes())
    p0 = (b[0] - 1) * 512  # first parameter block
    data_block = struct.unpack("<H", bytes(b[16:18]))[0]
    b[p0 + 4:(data_block - 1) * 512] = bytes((data_block - 1) * 512 - p0 - 4)
    dst.write_bytes(bytes(b))
    return dst


def test_c3d_without_parameters_falls_back_and_maps_by_index(tmp_path):
    rec = glove_recording(with_fsr=False)
    dc3d.write(rec, tmp_path / "full.c3d", exact=False)
    bare = _strip_parameters(tmp_path / "full.c3d", tmp_path / "bare.c3d")
    import ezc3d

    assert ezc3d.c3d(str(bare))["data"]["points"].shape[2] == 0, "ezc3d reads no frames: the fallback case"
    # without [index_order] the markers cannot be placed
    raises(dc3d.read, bare, match="[index_order]")
    order = [role_name(h, r) for h in range(2) for r in range(9)]
    order[3] = ""  # skip one marker
    lay = layout_from(tmp_path, "[index_order]\nmarkers = [" + ", ".join(f'"{n}"' for n in order) + "]\n")
    back = dc3d.read(bare, layout=lay)
    assert back.meta["reader"].startswith("drivers.c3d via c3d") and "fallback" in back.meta["reader"]
    assert back.meta["markers_by"] == "index_order"
    assert back.meta["units"] == "m" and "inferred" in back.meta["units_from"]
    assert np.isnan(back.diodes[:, 0, 3]).all()
    keep = np.ones(9, bool)
    keep[3] = False
    assert same_nan(back.diodes[:, 0, keep], rec.diodes[:, 0, keep])
    assert max_err(back.diodes[:, 0, keep], rec.diodes[:, 0, keep]) < 1e-7
    # a millimetre file without units is recognised as millimetres
    mm = dataclasses.replace(rec)  # same data, written in mm through the c3d package
    pts = mm.diodes.reshape(rec.n_frames, 18, 3) * 1000.0
    res = np.where(np.isnan(pts[..., 0]), -1.0, 0.0)
    c3d_with(tmp_path / "mm_full.c3d", order, np.nan_to_num(pts), rate=120.0, residual=res)
    bare_mm = _strip_parameters(tmp_path / "mm_full.c3d", tmp_path / "mm_bare.c3d")
    back = dc3d.read(bare_mm, layout=lay)
    assert back.meta["units"] == "mm"
    assert max_err(back.diodes[:, 0, keep], rec.diodes[:, 0, keep]) < 1e-6


def test_c3d_fsr_incomplete_is_an_error(tmp_path):
    rec = glove_recording(T=30)
    pts = rec.diodes.reshape(30, 18, 3)
    labels = [role_name(h, r) for h in range(2) for r in range(9)]
    names = [fsr_name(h, f) for h in range(2) for f in range(5)]
    del names[7]  # R_FSR_MIDDLE missing
    analog = np.ones((len(names), 30))
    c3d_ezc3d(tmp_path / "f.c3d", labels, np.nan_to_num(pts), 120.0, names, analog)
    msg = raises(dc3d.read, tmp_path / "f.c3d", match="right glove's FSR channels are incomplete")
    assert "middle (R_FSR_MIDDLE)" in msg and "4 of 5" in msg


def test_c3d_fsr_for_one_glove_only(tmp_path):
    T = 30
    pts = np.array([0.3, 0.0, 1.0]) + 0.02 * np.arange(27).reshape(1, 9, 3) + np.zeros((T, 1, 1))
    names = [fsr_name(1, f) for f in range(5)]
    # right glove only: left FSR absent, its markers too -> zero force for the left hand, said in meta
    c3d_ezc3d(tmp_path / "r.c3d", [role_name(1, r) for r in range(9)], pts, 120.0, names, np.ones((5, T)))
    rec = dc3d.read(tmp_path / "r.c3d")
    assert (rec.fsr[:, 0] == 0).all() and (rec.fsr[:, 1] == 1).all()
    assert "left" in rec.meta["fsr_absent_hands"]
    # both gloves' markers but FSR only on the right: an error, unless the layout says the left has none
    labels = [role_name(h, r) for h in range(2) for r in range(9)]
    both = np.concatenate([pts, pts + [0.3, 0, 0]], axis=1)
    c3d_ezc3d(tmp_path / "b.c3d", labels, both, 120.0, names, np.ones((5, T)))
    raises(dc3d.read, tmp_path / "b.c3d", match="left glove, whose markers are in the file, has none")
    lay = layout_from(tmp_path, "[fsr.left]\n" + "".join(f'{f} = ""\n' for f in FINGERS))
    assert (dc3d.read(tmp_path / "b.c3d", layout=lay).fsr[:, 0] == 0).all()


def test_c3d_bad_files(tmp_path, real_data):
    src = (real_data / C3D_NAME).read_bytes()
    (tmp_path / "trunc.c3d").write_bytes(src[:300_000])
    raises(dc3d.read, tmp_path / "trunc.c3d", match="truncated: its header announces 700 frames")
    (tmp_path / "head.c3d").write_bytes(src[:1000])
    raises(dc3d.read, tmp_path / "head.c3d", match="cannot be read as C3D")
    rng = np.random.default_rng(0)
    bad = bytearray(src)
    bad[512:3000] = rng.integers(0, 256, 2488, dtype=np.uint8).tobytes()
    (tmp_path / "corrupt.c3d").write_bytes(bytes(bad))
    raises(dc3d.read, tmp_path / "corrupt.c3d")
    (tmp_path / "empty.c3d").write_bytes(b"")
    raises(dc3d.read, tmp_path / "empty.c3d", match="empty")
    (tmp_path / "text.c3d").write_text("this is not a c3d file\n" * 40)
    raises(dc3d.read, tmp_path / "text.c3d", match="cannot be read as C3D")
    raises(dc3d.read, tmp_path / "missing.c3d", match="no such file")


def test_c3d_no_layout_marker(tmp_path):
    c3d_with(tmp_path / "o.c3d", ["Head", "Sternum"], np.full((3, 2, 3), 500.0))
    msg = raises(dc3d.read, tmp_path / "o.c3d", match="none of the markers")
    assert "Head, Sternum" in msg and "L_THUMB" in msg


# -- Qualisys TSV ---------------------------------------------------------------------------------------------

def _qtm(names, rows, frames=None, column_row=True, freq=100, trailing_tab=True) -> str:
    head = [f"NO_OF_FRAMES\t{len(rows) if frames is None else frames}", "NO_OF_CAMERAS\t8",
            f"NO_OF_MARKERS\t{len(names)}", f"FREQUENCY\t{freq}", "NO_OF_ANALOG\t0", "ANALOG_FREQUENCY\t0",
            "DESCRIPTION\t--", "TIME_STAMP\t2024-01-01, 10:00:00.000\t123.4", "DATA_INCLUDED\t3D",
            "MARKER_NAMES\t" + "\t".join(names)]
    if column_row:
        head.append("Frame\tTime\t" + "\t".join(f"{n} {a}" for n in names for a in "XYZ") + ("\t" if trailing_tab else ""))
    body = []
    for i, r in enumerate(rows):
        cells = ([str(i + 1), f"{i / freq:.5f}"] if column_row else []) + list(r)
        body.append("\t".join(cells))
    return "\r\n".join(head) + "\r\n" + "\n".join(body) + "\n"


def test_tsv_gaps_empty_nan_and_zero_triplets(tmp_path):
    names = ["R_BACK1", "R_BACK2", "R_BACK3"]
    ok = ["100.000", "200.000", "900.000"]
    rows = [ok + ["110.0", "205.0", "901.0"] + ["120.0", "190.0", "899.0"] for _ in range(5)]
    rows[1][3:6] = ["", "", ""]          # empty cells
    rows[2][6:9] = ["nan", "NaN", "nan"]  # nan words
    rows[3][0:3] = ["0.000", "0.000", "0.000"]  # older exports: zero triplet = no data
    (tmp_path / "g.tsv").write_text(_qtm(names, rows))
    rec = dtsv.read(tmp_path / "g.tsv")
    v = rec.visible[:, 1, 5:8]
    assert not v[1, 1] and not v[2, 2] and not v[3, 0] and v[0].all() and v[4].all()
    assert rec.meta["zero_as_unseen"] == "1"
    np.testing.assert_allclose(rec.diodes[0, 1, 5], [0.1, 0.2, 0.9], atol=1e-15)
    np.testing.assert_allclose(rec.t, np.arange(5) / 100)


def test_tsv_without_column_row_and_with_y_up(tmp_path):
    names = ["R_BACK1", "R_BACK2"]
    rows = [["100", "900", "-200", "110", "905", "-190"] for _ in range(4)]
    (tmp_path / "n.tsv").write_text(_qtm(names, rows, column_row=False, freq=200))
    lay = layout_from(tmp_path, '[axes]\nup = "y"\n')
    rec = dtsv.read(tmp_path / "n.tsv", layout=lay)
    np.testing.assert_allclose(rec.diodes[0, 1, 5], [0.1, 0.2, 0.9], atol=1e-15)  # (x, -z, y)
    assert rec.t[1] == pytest.approx(1 / 200) and rec.meta["time_from"] == "row number / FREQUENCY"


def test_tsv_bad_files(tmp_path):
    names = ["R_BACK1", "R_BACK2"]
    rows = [["100", "200", "900", "110", "205", "901"] for _ in range(5)]
    (tmp_path / "short.tsv").write_text(_qtm(names, rows, frames=10))
    raises(dtsv.read, tmp_path / "short.tsv", match="truncated: NO_OF_FRAMES is 10 but it holds 5")
    cut = _qtm(names, rows)
    (tmp_path / "cut.tsv").write_text(cut[: cut.rindex("\t")])  # last row cut mid-way
    raises(dtsv.read, tmp_path / "cut.tsv", match="has 7 cells, expected 8")
    bad = [r[:] for r in rows]
    bad[2][1] = "20o.0"
    (tmp_path / "bad.tsv").write_text(_qtm(names, bad))
    raises(dtsv.read, tmp_path / "bad.tsv", match="not a number at line 14")
    (tmp_path / "other.tsv").write_text(_qtm(["elbow", "knee"], rows))
    raises(dtsv.read, tmp_path / "other.tsv", match="elbow, knee")
    (tmp_path / "notqtm.tsv").write_text("hello\tworld\n1\t2\n")
    raises(dtsv.read, tmp_path / "notqtm.tsv", match="not a QTM TSV export")
    (tmp_path / "bin.tsv").write_bytes(b"NO_OF_FRAMES\t1\n\x00\x01\x02")
    raises(dtsv.read, tmp_path / "bin.tsv", match="binary")


# -- CSV --------------------------------------------------------------------------------------------------

def test_csv_round_trip_is_bit_exact(tmp_path):
    rec = glove_recording()
    dcsv.write(rec, tmp_path / "r.csv")
    back = dcsv.read(tmp_path / "r.csv")
    assert np.array_equal(back.diodes, rec.diodes, equal_nan=True)
    assert np.array_equal(back.fsr, rec.fsr) and np.array_equal(back.t, rec.t)
    dcsv.write(rec, tmp_path / "mm.csv", units="mm")
    back = dcsv.read(tmp_path / "mm.csv")
    assert back.meta["units"] == "mm" and max_err(back.diodes, rec.diodes) < 1e-15
    text = (tmp_path / "r.csv").read_text().splitlines()
    assert text[0] == dcsv.FORMAT_LINE and text[1] == "# units: m" and text[4].startswith("t,L_THUMB_x,L_THUMB_y")
    assert ",," in "\n".join(text[5:]), "unseen samples are empty cells"


def test_csv_lab_names_no_time_column(tmp_path):
    (tmp_path / "lab.csv").write_text(
        "# exported by hand\n# units: mm\n# rate_hz: 50\n"
        "RThumb_X;RThumb_Y;RThumb_Z;Hand1_x;Hand1_y;Hand1_z;Press1\n"
        "10;20;900;50;60;910;0.5\n"
        ";;;51;61;911;0.6\n"
    )
    lay = layout_from(tmp_path, '[markers.right]\nTHUMB = "RThumb"\nBACK1 = "Hand1"\n')
    rec = dcsv.read(tmp_path / "lab.csv", layout=lay)
    np.testing.assert_allclose(rec.diodes[0, 1, 0], [0.01, 0.02, 0.9])
    assert np.isnan(rec.diodes[1, 1, 0]).all() and rec.t[1] == pytest.approx(0.02)
    assert rec.fsr is None  # 'Press1' is no layout FSR channel
    assert rec.meta["csv_version"] == "unstated"


def test_csv_bad_files(tmp_path):
    def w(name, text):
        (tmp_path / name).write_text(text)
        return tmp_path / name

    good_head = "t,L_BACK1_x,L_BACK1_y,L_BACK1_z"
    raises(dcsv.read, w("noz.csv", "t,L_BACK1_x,L_BACK1_y\n0,1,2\n0.1,1,2\n"), match="L_BACK1_x, L_BACK1_y but not all")
    raises(dcsv.read, w("cell.csv", f"{good_head}\n0,0.1,0.2,0.3\n0.1,0.1,abc,0.3\n"), match="not a number in data row 2 (line 3)")
    raises(dcsv.read, w("cut.csv", f"{good_head}\n0,0.1,0.2,0.3\n0.1,0.1\n"), match="data row 2 (line 3) has 2 cells, the column row 4")
    raises(dcsv.read, w("unit.csv", f"# units: furlong\n{good_head}\n0,1,2,3\n0.1,1,2,3\n"), match="'furlong'")
    raises(dcsv.read, w("notime.csv", "L_BACK1_x,L_BACK1_y,L_BACK1_z\n1,2,3\n1,2,3\n"), match="no time column")
    raises(dcsv.read, w("none.csv", "t,elbow_x,elbow_y,elbow_z\n0,1,2,3\n0.1,1,2,3\n"), match="elbow")
    raises(dcsv.read, w("nohead.csv", "0,1,2,3\n0.1,1,2,3\n"), match="column row")
    fsr_head = good_head + "," + ",".join(fsr_name(0, f) for f in range(4))
    raises(dcsv.read, w("fsr4.csv", f"{fsr_head}\n0,0.1,0.2,0.3,1,1,1,1\n0.1,0.1,0.2,0.3,1,1,1,1\n"),
           match="left glove's FSR channels are incomplete")
    fsr_head = good_head + "," + ",".join(fsr_name(0, f) for f in range(5))
    raises(dcsv.read, w("fsrnan.csv", f"{fsr_head}\n0,0.1,0.2,0.3,1,1,1,1,1\n0.1,0.1,0.2,0.3,1,,1,1,1\n"),
           match="FSR channel 'L_FSR_INDEX' (left index) is nan at frame 1")
    # millimetres without a units line: the Recording's unit check names the fix
    with pytest.raises(DualgraspError, match="millimetres"):
        dcsv.read(w("mm.csv", "t,L_BACK1_x,L_BACK1_y,L_BACK1_z,L_BACK2_x,L_BACK2_y,L_BACK2_z\n"
                              "0,100,200,900,250,600,1200\n0.1,100,200,900,250,600,1200\n"))


# -- XDF --------------------------------------------------------------------------------------------------

def test_xdf_labrecorder_two_streams(tmp_path):
    rec = glove_recording(T=200, rate=100.0)
    t = 5000.0 + rec.t
    ft = t + 0.004  # the FSR device samples 4 ms later
    streams = [
        dict(name="eeg", type="EEG", rate=100, t=t, x=np.zeros((200, 2)), channels=[{"label": "Fz"}, {"label": "Cz"}]),
        dict(name="gloves_mocap", type="Mocap", rate=100, t=t, x=rec.diodes.reshape(200, -1), channels=mocap_channels()),
        dict(name="gloves_fsr", type="FSR", rate=100, t=ft, x=rec.fsr.reshape(200, -1), channels=fsr_channels()),
    ]
    back = dxdf.read(write_xdf(tmp_path / "r.xdf", streams))
    assert same_nan(back.diodes, rec.diodes) and max_err(back.diodes, rec.diodes) == 0.0
    np.testing.assert_allclose(back.t, t, atol=1e-9)
    expect = np.stack([np.interp(back.t, ft, rec.fsr.reshape(200, -1)[:, c]) for c in range(10)], axis=1)
    np.testing.assert_allclose(back.fsr.reshape(200, -1), expect, atol=1e-9)
    assert back.meta["mocap_stream"].startswith("'gloves_mocap'") and "linear interpolation" in back.meta["fsr_resampling"]
    # same stamps on both streams: the FSR samples are taken as they are
    streams[2]["t"] = t
    back = dxdf.read(write_xdf(tmp_path / "s.xdf", streams))
    assert np.array_equal(back.fsr, rec.fsr)


def test_xdf_unlabelled_and_millimetre_streams(tmp_path):
    rec = glove_recording(T=50, rate=100.0, with_fsr=False)
    t = 10.0 + rec.t
    bare = [dict(name="m", type="Mocap", rate=100, t=t, x=rec.diodes.reshape(50, -1))]
    back = dxdf.read(write_xdf(tmp_path / "bare.xdf", bare))
    assert back.meta["markers_by"] == "default order" and max_err(back.diodes, rec.diodes) == 0.0
    mm = [dict(name="m", type="Mocap", rate=100, t=t, x=rec.diodes.reshape(50, -1) * 1000, channels=mocap_channels("millimeters"))]
    back = dxdf.read(write_xdf(tmp_path / "mm.xdf", mm))
    assert back.fsr is None and max_err(back.diodes, rec.diodes) < 1e-12
    ch = mocap_channels()
    ch[0]["unit"] = "mm"
    raises(dxdf.read, write_xdf(tmp_path / "mix.xdf", [dict(mm[0], channels=ch)]), match="mix units")
    ch = mocap_channels("furlongs")
    raises(dxdf.read, write_xdf(tmp_path / "fur.xdf", [dict(mm[0], channels=ch)]), match="'furlongs'")


def test_xdf_bad_files(tmp_path):
    (tmp_path / "no.xdf").write_bytes(b"<xml>not xdf</xml>")
    raises(dxdf.read, tmp_path / "no.xdf", match="does not start with 'XDF:'")
    other = [dict(name="eeg", type="EEG", rate=100, t=np.arange(5.0), x=np.zeros((5, 2)), channels=[{"label": "Fz"}, {"label": "Cz"}])]
    raises(dxdf.read, write_xdf(tmp_path / "eeg.xdf", other), match="no stream carries")
    rec = glove_recording(T=20, rate=100.0)
    ch = mocap_channels()[:-1]  # R_WRIST_z missing
    x = rec.diodes.reshape(20, -1)[:, :-1]
    raises(dxdf.read, write_xdf(tmp_path / "noz.xdf", [dict(name="m", type="Mocap", rate=100, t=rec.t, x=x, channels=ch)]),
           match="marker 'R_WRIST' has only coordinate(s) ['x', 'y']")
    fch = fsr_channels()[:7]
    s = [dict(name="m", type="Mocap", rate=100, t=rec.t, x=rec.diodes.reshape(20, -1), channels=mocap_channels()),
         dict(name="f", type="FSR", rate=100, t=rec.t, x=rec.fsr.reshape(20, -1)[:, :7], channels=fch)]
    raises(dxdf.read, write_xdf(tmp_path / "f7.xdf", s), match="right glove's FSR channels are incomplete")
    good = write_xdf(tmp_path / "good.xdf", s[:1])
    (tmp_path / "cut.xdf").write_bytes(good.read_bytes()[:200])
    raises(dxdf.read, tmp_path / "cut.xdf", match="cannot be read as XDF")
    (tmp_path / "nodata.xdf").write_bytes(good.read_bytes()[:-2000])  # stream headers, but no whole sample chunk
    raises(dxdf.read, tmp_path / "nodata.xdf", match="holds no samples")


def test_xdf_cut_short_keeps_the_complete_chunks(tmp_path):
    """A LabRecorder killed mid-way leaves the chunks it wrote: they are read, the torn one is not."""
    rec = glove_recording(T=200, rate=100.0)
    s = [dict(name="m", type="Mocap", rate=100, t=rec.t, x=rec.diodes.reshape(200, -1), channels=mocap_channels()),
         dict(name="f", type="FSR", rate=100, t=rec.t, x=rec.fsr.reshape(200, -1), channels=fsr_channels())]
    b = write_xdf(tmp_path / "full.xdf", s, chunk_samples=50).read_bytes()
    (tmp_path / "cut.xdf").write_bytes(b[: int(len(b) * 0.6)])
    back = dxdf.read(tmp_path / "cut.xdf")
    assert 50 <= back.n_frames < 200 and back.n_frames % 50 == 0
    n = back.n_frames
    assert max_err(back.diodes, rec.diodes[:n]) == 0.0 and same_nan(back.diodes, rec.diodes[:n])
    assert back.fsr is not None and np.array_equal(back.fsr, rec.fsr[:n])


# -- dispatch, writers' inputs, the simulator ------------------------------------------------------------------

def test_read_recording_dispatches_by_extension(tmp_path):
    from dualgrasp_fg import read_recording

    rec = glove_recording(T=40)
    dc3d.write(rec, tmp_path / "a.c3d")
    dcsv.write(rec, tmp_path / "a.csv")
    for name in ("a.c3d", "a.csv"):
        back = read_recording(tmp_path / name)
        assert max_err(back.diodes, rec.diodes) < 1e-12 and back.meta["source"] == str(tmp_path / name)


def test_read_recording_errors_name_the_file_and_the_supported_extensions(tmp_path):
    from dualgrasp_fg import read_recording, reader_extensions

    assert {".h5", ".hdf5", ".c3d", ".tsv", ".csv", ".xdf", ".xdfz"} <= set(reader_extensions())
    with pytest.raises(ReaderError, match=r"x\.trc: unknown extension '\.trc'; supported: .*\.c3d.*\.h5"):
        read_recording(tmp_path / "x.trc")
    with pytest.raises(ReaderError, match=r"nope\.c3d: no such file"):
        read_recording(tmp_path / "nope.c3d")
    (tmp_path / "a.csv").write_text("t\n")
    with pytest.raises(ReaderError, match="layout must be a path to a LAYOUT.toml or a GloveLayout"):
        read_recording(tmp_path / "a.csv", layout=3)


def test_read_recording_takes_a_layout_object_or_a_path(tmp_path):
    from dualgrasp_fg import read_recording

    rec = glove_recording(T=40)
    dcsv.write(rec, tmp_path / "a.csv")
    (tmp_path / "L.toml").write_text("")
    assert read_recording(tmp_path / "a.csv", default_layout()).layout == default_layout()
    assert read_recording(tmp_path / "a.csv", tmp_path / "L.toml").layout == load_layout(tmp_path / "L.toml")


def _reader_of_the_test(path, layout):
    return dataclasses.replace(glove_recording(T=20), meta={"source": str(path), "layout_given": "yes" if layout is not None else "no"})


def test_register_reader_adds_a_format(tmp_path, monkeypatch):
    from dualgrasp_fg import read_recording, readers, register_reader

    monkeypatch.setattr(readers, "_REGISTERED", {})
    (tmp_path / "a.TRC").write_text("whatever")
    register_reader("trc", _reader_of_the_test)
    back = read_recording(tmp_path / "a.TRC", default_layout())
    assert dict(back.meta) == {"source": str(tmp_path / "a.TRC"), "layout_given": "yes"} and back.n_frames == 20
    assert ".trc" in readers.reader_extensions()
    with pytest.raises(ValueError, match="already known"):
        register_reader(".c3d", _reader_of_the_test)
    register_reader(".C3D", _reader_of_the_test, replace=True)
    (tmp_path / "b.c3d").write_text("not a c3d")
    assert read_recording(tmp_path / "b.c3d").meta["layout_given"] == "no"
    with pytest.raises(TypeError, match="must be callable"):
        register_reader(".x", "not a function")


def test_installed_entry_points_give_readers_and_the_project_table_matches_pyproject(tmp_path, monkeypatch):
    """The project's drivers are entry points (pyproject); the fallback table is the same, and an installed
    entry point wins over it; a reader that cannot be imported is one clear error naming the file."""
    import tomllib
    from importlib.metadata import EntryPoint

    from dualgrasp_fg import read_recording, readers

    doc = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    assert doc["project"]["entry-points"][readers.ENTRY_POINT_GROUP] == readers.PROJECT_READERS
    group = readers.ENTRY_POINT_GROUP
    eps = [EntryPoint(name="trc", value="tests.test_readers:_reader_of_the_test", group=group),
           EntryPoint(name="c3d", value="tests.test_readers:_reader_of_the_test", group=group),
           EntryPoint(name="gone", value="no_such_module_anywhere:read", group=group)]
    monkeypatch.setattr(readers, "entry_points", lambda group: [e for e in eps if e.group == group])
    for name in ("a.trc", "a.c3d", "a.gone"):
        (tmp_path / name).write_text("x")
    assert read_recording(tmp_path / "a.trc").n_frames == 20
    assert read_recording(tmp_path / "a.c3d").meta["layout_given"] == "no"
    with pytest.raises(DualgraspError, match=r"a\.gone: the gone reader .* is not available in this installation"):
        read_recording(tmp_path / "a.gone")


def test_read_recording_of_hdf5_names_the_given_file_and_keeps_the_origin(tmp_path):
    from dualgrasp_fg import read_recording, save_recording

    rec = dataclasses.replace(glove_recording(T=30), meta={"source": "/elsewhere/orig.c3d"})
    save_recording(rec, tmp_path / "r.h5")
    back = read_recording(tmp_path / "r.h5")
    assert back.meta["source"] == str(tmp_path / "r.h5") and back.meta["origin"] == "/elsewhere/orig.c3d"
    assert read_recording(tmp_path / "r.h5", default_layout()).layout == default_layout()


def test_writers_reject_non_recordings(tmp_path):
    raises(dc3d.write, {"t": [0, 1]}, tmp_path / "x.c3d", match="needs a Recording")
    with pytest.raises(ReaderError, match="needs a Recording"):
        dcsv.write([1, 2], tmp_path / "x.csv")
    with pytest.raises(ReaderError, match="layout must be a GloveLayout"):
        dcsv.read(tmp_path / "x.csv", layout="LAYOUT.toml") if (tmp_path / "x.csv").write_text("t\n") else None


def test_tiny_recording_round_trips_through_every_writer(tmp_path):
    rec = tiny_recording(T=64, seed=3)
    for mod, name in ((dc3d, "t.c3d"), (dcsv, "t.csv")):
        mod.write(rec, tmp_path / name)
        back = mod.read(tmp_path / name)
        assert same_nan(back.diodes, rec.diodes) and max_err(back.diodes, rec.diodes) < 1e-9
        assert max_err(back.fsr, rec.fsr) < 1e-9 and max_err(back.t, rec.t) < 1e-9
        assert back.layout == default_layout()


def test_simulated_recording_round_trips_c3d_and_csv(tmp_path):
    """A simulated demonstration written as C3D and CSV reads back to the same data (1e-9 m), FSR in analog."""
    import drivers.sim as sim
    rec = sim.simulate("bottle", seed=0, rate=120.0, grasps=4)
    assert rec.fsr is not None and (~rec.visible).any()
    for mod, name in ((dc3d, "s.c3d"), (dcsv, "s.csv")):
        mod.write(rec, tmp_path / name)
        back = mod.read(tmp_path / name)
        assert same_nan(back.diodes, rec.diodes), name
        assert max_err(back.diodes, rec.diodes) < 1e-9, name
        assert max_err(back.t, rec.t) < 1e-9, name
        assert back.fsr is not None and max_err(back.fsr, rec.fsr) < 1e-9, name
    import ezc3d

    labels = list(ezc3d.c3d(str(tmp_path / "s.c3d"))["parameters"]["ANALOG"]["LABELS"]["value"])
    assert labels[:10] == [fsr_name(h, f) for h in range(2) for f in range(5)], "FSR are analog channels"


def test_simulated_recording_same_reconstruction_after_c3d_and_csv(tmp_path):
    """The same pipeline on the original and on the read-back files gives the same model (to 1e-9 m)."""
    import drivers.sim as sim
    from dualgrasp_fg.pipeline import reconstruct

    rec = sim.simulate("bottle", seed=0, rate=120.0, grasps=4, noise="noise-free")
    # the files carry no calibration session nor truth: run the original without them too (same offsets)
    base = dataclasses.replace(rec, calibration=None, truth=None)
    ref = reconstruct(base, "svd", features=False).model
    for mod, name in ((dc3d, "n.c3d"), (dcsv, "n.csv")):
        mod.write(rec, tmp_path / name)
        got = reconstruct(mod.read(tmp_path / name), "svd", features=False).model
        assert np.array_equal(got.frames, ref.frames), name
        assert max_err(got.world_T_object[:, :3, 3], ref.world_T_object[:, :3, 3]) < 1e-9, name
        assert max_err(got.world_T_object[:, :3, :3], ref.world_T_object[:, :3, :3]) < 1e-9, name
        assert len(got.grasps) == len(ref.grasps) > 0, name
        for a, b in zip(got.grasps, ref.grasps):
            assert (a.hand, a.start, a.end) == (b.hand, b.start, b.end), name
            assert same_nan(a.contacts, b.contacts) and (np.isnan(a.contacts).all() or max_err(a.contacts, b.contacts) < 1e-9), name


def test_c3d_without_parameters_analog_channels_by_number(tmp_path):
    """No ANALOG:LABELS either: channels are ANALOG1, ANALOG2, ... and the layout names them."""
    rec = glove_recording(T=50)
    dc3d.write(rec, tmp_path / "fa.c3d", exact=False)
    bare = _strip_parameters(tmp_path / "fa.c3d", tmp_path / "fab.c3d")
    order = [role_name(h, r) for h in range(2) for r in range(9)]
    fsr = "".join(f"[fsr.{hand}]\n" + "".join(f'{f} = "ANALOG{5 * h + i + 1}"\n' for i, f in enumerate(FINGERS))
                  for h, hand in enumerate(("left", "right")))
    lay = layout_from(tmp_path, fsr + "[index_order]\nmarkers = [" + ", ".join(f'"{n}"' for n in order) + "]\n")
    back = dc3d.read(bare, layout=lay)
    assert max_err(back.fsr, rec.fsr) <= 2.0 ** -24 * np.max(np.abs(rec.fsr))
    assert "L_FSR_THUMB=ANALOG1" in back.meta["fsr_channels"]
    # With several analog samples per frame and no parameters, the c3d package cannot split channels from
    # samples: a clear error naming both readers' complaints.
    dc3d.write(rec, tmp_path / "fa2.c3d", exact=False, analog_per_frame=2)
    bare2 = _strip_parameters(tmp_path / "fa2.c3d", tmp_path / "fab2.c3d")
    msg = raises(dc3d.read, bare2, layout=lay, match="cannot be read as C3D (ezc3d read 0 frames")
    assert "analog count" in msg


# -- shared helpers and properties ------------------------------------------------------------------------

def test_up_rotation_is_proper_and_puts_up_on_z():
    from drivers._common import up_rotation

    for axis, up in (("x", [1, 0, 0]), ("y", [0, 1, 0]), ("z", [0, 0, 1])):
        R = up_rotation(axis)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ np.array(up, float), [0, 0, 1])


def test_unit_scale_and_block_mean_errors(tmp_path):
    from drivers._common import block_mean, unit_scale

    assert unit_scale(" MM ", tmp_path, "x") == 1e-3 and unit_scale("meters", tmp_path, "x") == 1.0
    with pytest.raises(ReaderError, match="'ft'"):
        unit_scale("ft", tmp_path, "x")
    np.testing.assert_allclose(block_mean(np.arange(12.0).reshape(2, 6), 3, tmp_path), [[0.5, 6.5], [2.5, 8.5], [4.5, 10.5]])
    with pytest.raises(ReaderError, match="not a whole number per frame"):
        block_mean(np.zeros((2, 7)), 3, tmp_path)


def test_labels_that_match_nothing_fall_back_to_index_order(tmp_path):
    names = ["m0", "m1", "m2"]
    rows = [["100", "200", "900", "110", "205", "901", "120", "190", "899"] for _ in range(3)]
    (tmp_path / "i.tsv").write_text(_qtm(names, rows))
    lay = layout_from(tmp_path, '[index_order]\nmarkers = ["R_BACK1", "", "R_BACK3"]\n')
    rec = dtsv.read(tmp_path / "i.tsv", layout=lay)
    assert rec.meta["markers_by"] == "index_order"
    np.testing.assert_allclose(rec.diodes[0, 1, 7], [0.12, 0.19, 0.899])
    assert np.isnan(rec.diodes[:, 1, 6]).all()


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), T=st.integers(2, 40), scale=st.sampled_from([1e-3, 1.0, 3.0]),
       p_nan=st.floats(0.0, 0.9), with_fsr=st.booleans())
def test_round_trips_hold_for_any_recording(tmp_path, seed, T, scale, p_nan, with_fsr):
    """CSV is bit exact and C3D (exact=True) within 1e-12 m for any values, gaps and lengths."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(1e-3, 0.05, T)) + rng.uniform(0, 100)
    diodes = scale * rng.standard_normal((T, 2, 9, 3)) * 0.05 + scale * rng.uniform(-1, 1, 3)
    diodes[rng.random((T, 2, 9)) < p_nan] = np.nan
    fsr = rng.uniform(0, 5, (T, 2, 5)) if with_fsr else None
    rec = Recording(t=t, diodes=diodes, fsr=fsr, meta={"source": "hypothesis"})
    dcsv.write(rec, tmp_path / "h.csv")
    back = dcsv.read(tmp_path / "h.csv")
    assert np.array_equal(back.diodes, rec.diodes, equal_nan=True) and np.array_equal(back.t, rec.t)
    assert (back.fsr is None) == (fsr is None) and (fsr is None or np.array_equal(back.fsr, fsr))
    dc3d.write(rec, tmp_path / "h.c3d")
    back = dc3d.read(tmp_path / "h.c3d")
    assert same_nan(back.diodes, rec.diodes)
    if np.isfinite(rec.diodes).any():
        assert max_err(back.diodes, rec.diodes) < 1e-12
    assert max_err(back.t, rec.t) < 1e-10
    assert (back.fsr is None) == (fsr is None) and (fsr is None or max_err(back.fsr, fsr) < 1e-12)


def test_c3d_frame_limit(tmp_path):
    """C3D counts frames in 16 bits: the writer refuses more than 65535, the reader does not cut silently."""
    import ezc3d

    rec = glove_recording(T=65540, rate=480.0, with_fsr=False)
    with pytest.raises(ReaderError, match="65535"):
        dc3d.write(rec, tmp_path / "long.c3d")
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [480.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("L_BACK1", "L_BACK2")
    pts = np.ones((4, 2, 65540))
    pts[:3] = np.nan_to_num(np.transpose(rec.diodes[:, 0, 5:7], (2, 1, 0)), nan=0.5)
    c["data"]["points"] = pts
    c.write(str(tmp_path / "ez.c3d"))  # ezc3d writes all frames but reads back 65535
    raises(dc3d.read, tmp_path / "ez.c3d", match="holds more than 65535 frames (about 655")
