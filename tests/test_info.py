"""``dualgrasp info REC``: the summary of a recording and its timeline."""

import json

import numpy as np
import pytest

from dualgrasp_fg import Recording, save_recording
from dualgrasp_fg.cli import main

from .test_timeline import NORMAL, contacts_of, fsr_from

RATE = 480.0


def write(tmp_path, grasps=NORMAL, fsr=True, name="rec.h5"):
    T = int(10 * RATE)
    c = contacts_of(T, grasps)
    rng = np.random.default_rng(0)
    d = 0.5 + 0.05 * rng.standard_normal((1, 2, 9, 3)) + 1e-4 * rng.standard_normal((T, 2, 9, 3))
    d[100:130, 0, 2] = np.nan  # one 62.5 ms gap
    d[:, 1, 8] = np.nan  # the right wrist never seen
    rec = Recording(t=np.arange(T) / RATE, diodes=d, fsr=fsr_from(c) if fsr else None, meta={"source": "sim-like"})
    return save_recording(rec, tmp_path / name)


def test_text_summary(tmp_path, capsys):
    path = write(tmp_path)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "frames      4800, 9.998 s at 480.00 Hz" in out
    assert "L_MIDDLE    99.4%     1      62 ms" in out
    assert "R_WRIST" in out and "never seen" in out
    assert "L_FSR_LITTLE" in out and "never touches" in out
    assert "timeline    3 grasps, 2 two-hand states" in out
    g1 = [line for line in out.splitlines() if line.startswith("  G1   right  t=   3.50")]
    assert len(g1) == 1 and "frames 1680-312" in g1[0] and g1[0].endswith("thumb,index,middle,ring,little")


def test_json_summary_and_conditioning(tmp_path, capsys):
    path = write(tmp_path)
    assert main(["info", str(path), "--json", "--condition"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["frames"] == 4800 and s["rate_hz"] == pytest.approx(480.0)
    d = {(x["hand"], x["role"]): x for x in s["diodes"]}
    assert d[("left", "MIDDLE")]["gaps"] == 1 and d[("left", "MIDDLE")]["longest_gap_s"] == pytest.approx(30 / RATE)
    assert d[("right", "WRIST")]["seen_fraction"] == 0.0
    f = {(x["hand"], x["finger"]): x for x in s["fsr"]}
    assert f[("left", "little")]["on"] is None and f[("right", "little")]["contacts"] == 1
    assert [g["hand"] for g in s["timeline"]["grasps"]] == ["left", "right", "left"]
    # no outliers in this recording: what the gate rejects are its false alarms, (1 - gate_probability) of the
    # ~81,600 white-noise sightings on average (8.2); allow three times that
    from dualgrasp_fg.condition import ConditionParams

    n_seen = sum(round(x["seen_fraction"] * s["frames"]) for x in s["diodes"])
    expected = (1 - ConditionParams().gate_probability) * n_seen
    assert 70_000 < n_seen < 90_000 and s["conditioning"]["rejected"] < 3 * expected
    assert s["conditioning"]["filled"] <= 2 * s["conditioning"]["rejected"]


def test_timeline_failure_is_shown_not_fatal(tmp_path, capsys):
    path = write(tmp_path, grasps=[(0, 1.0, 4.0, (0, 1, 2, 3)), (1, 4.2, 7.0, (0, 1, 2, 3))])
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    # the message names the file the user gave (its stored provenance stays in meta["origin"])
    assert f"timeline    cannot be built: recording {path}: the chain of grasps breaks" in out
    assert "handover without overlap" in out


def test_no_fsr(tmp_path, capsys):
    path = write(tmp_path, fsr=False)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "FSR         none" in out and "no FSR channels" in out


def test_missing_file_is_one_line_and_exit_1(tmp_path, capsys):
    assert main(["info", str(tmp_path / "nope.h5")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.h5: no such file" in err[0]


def test_real_recordings(real_data, capsys):
    from pathlib import Path

    layouts = Path(__file__).resolve().parents[1] / "examples" / "layouts"
    for rec, layout in (("hand_embodiment_recording.tsv", "hand_embodiment_qualisys.toml"),
                        ("ktk_kinematics_racing_propulsion.c3d", "kineticstoolkit_wheelchair_c3d.toml")):
        if not (layouts / layout).exists():
            pytest.fail(f"layout {layout} not found in examples/layouts (it ships with the repository)")
        assert main(["info", str(real_data / rec), "--layout", str(layouts / layout), "--condition"]) == 0
        out = capsys.readouterr().out
        assert "FSR         none" in out and "conditioning" in out
