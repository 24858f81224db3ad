"""``dualgrasp reconstruct``: usage errors (exit 2), failures (exit 1, one line) and a whole run."""

import dataclasses
import json

import numpy as np
import pytest

from dualgrasp_fg.cli import main
from dualgrasp_fg.io import save_recording

from .test_svd import scene


def scene_file(tmp_path, seed=0):
    """A hand-built recording with FSR readings that follow its grasps, saved as HDF5."""
    rec, tl, truth, _ = scene(seed=seed)
    fsr = np.where(tl.contacts, 4.0, 0.05) + 0.01 * np.random.default_rng(seed).random(tl.contacts.shape)
    rec = dataclasses.replace(rec, fsr=fsr)
    path = tmp_path / "scene.h5"
    save_recording(rec, path)
    return path, rec, tl, truth


def test_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as e:
        main(["reconstruct", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--method", "--out", "--layout", "--calibration", "--table-plane", "--figure", "--no-condition", "--quiet"):
        assert opt in out


@pytest.mark.parametrize("plane, why", [("1,2,3", "four"), ("a,b,c,d", "not four numbers"), ("0,0,0,1", "zero"),
                                        ("1,0,0,nan", "finite")])
def test_bad_table_plane_is_a_usage_error(tmp_path, capsys, plane, why):
    path, *_ = scene_file(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["reconstruct", str(path), "--method", "svd", "--out", str(tmp_path / "m.json"), f"--table-plane={plane}"])
    assert e.value.code == 2
    assert why in capsys.readouterr().err


def test_bad_method_is_a_usage_error(tmp_path, capsys):
    path, *_ = scene_file(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["reconstruct", str(path), "--method", "kalman", "--out", str(tmp_path / "m.json")])
    assert e.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_failures_are_one_clear_line(tmp_path, capsys):
    rc = main(["reconstruct", str(tmp_path / "nope.h5"), "--method", "svd", "--out", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    assert rc == 1 and "nope.h5: no such file" in err and len(err.strip().splitlines()) == 1
    path, *_ = scene_file(tmp_path)
    rc = main(["reconstruct", str(path), "--method", "svd", "--out", str(tmp_path / "missing" / "m.json")])
    err = capsys.readouterr().err
    assert rc == 1 and "does not exist" in err
    rc = main(["reconstruct", str(path), "--method", "svd", "--out", str(tmp_path / "m.json"), "--table-plane", "0,0,1,0"])
    err = capsys.readouterr().err
    assert rc == 1 and "no calibration session" in err and "--calibration" in err


def test_reconstruct_writes_a_model(tmp_path, capsys):
    path, rec, tl, truth = scene_file(tmp_path)
    out = tmp_path / "m.json"
    rc = main(["reconstruct", str(path), "--method", "svd", "--out", str(out), "--no-condition"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "svd model" in captured.out and "final pose" in captured.out
    d = json.loads(out.read_text())
    assert d["format"] == "dualgrasp-model" and d["method"] == "svd" and d["final"]["covariance"] is None
    assert len(d["grasps"]) == len(tl.grasps)
    # the detected timeline may differ from the hand-built one by a frame or so; the final pose must be close
    from dualgrasp_fg.model import load_model

    model = load_model(out)
    final_true = truth[model.frames[-1]] @ np.linalg.inv(truth[model.frames[0]])
    assert np.abs(model.final_world_T_object - final_true).max() < 1e-6


def test_drift_is_a_graph_option(tmp_path, capsys):
    path, rec, tl, truth = scene_file(tmp_path)
    with pytest.raises(SystemExit) as exit_:  # bad usage (exit 2), before the recording is read
        main(["reconstruct", str(path), "--method", "svd", "--drift", "--out", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "--drift is a parameter of the graph method" in err
    out = tmp_path / "g.json"
    rc = main(["reconstruct", str(path), "--method", "graph", "--drift", "--no-condition", "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    d = json.loads(out.read_text())
    assert d["meta"]["params"]["drift"]["enabled"] is True and d["solver"]["n_drift_knots"] > 0
    rc = main(["reconstruct", str(path), "--method", "graph", "--no-condition", "--quiet", "--out", str(out),
               "--force"])
    d = json.loads(out.read_text())
    assert rc == 0 and d["meta"]["params"]["drift"]["enabled"] is False and d["solver"]["n_drift_knots"] == 0


def test_weak_handover_is_a_graph_option(tmp_path, capsys):
    path, rec, tl, truth = scene_file(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(["reconstruct", str(path), "--method", "svd", "--weak-handover", "longest", "--out", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "--weak-handover longest is a parameter of the graph method, not of svd" in err
    out = tmp_path / "g.json"
    rc = main(["reconstruct", str(path), "--method", "graph", "--weak-handover", "bridge", "--no-condition", "--quiet",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert json.loads(out.read_text())["meta"]["params"]["handover"]["on_weak_handover"] == "bridge"


def test_contact_direction_is_a_graph_option(tmp_path, capsys):
    path, rec, tl, truth = scene_file(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(["reconstruct", str(path), "--method", "svd", "--contact-direction", "paper", "--out", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "--contact-direction paper is a parameter of the graph method, not of svd" in err
    for rule in ("paper", "surface"):
        out = tmp_path / f"{rule}.json"
        rc = main(["reconstruct", str(path), "--method", "graph", "--contact-direction", rule, "--no-condition",
                   "--quiet", "--out", str(out)])
        assert rc == 0, capsys.readouterr().err
        d = json.loads(out.read_text())
        assert d["meta"]["params"]["contacts"]["direction"] == rule
        assert d["meta"]["contacts"]["direction"] == rule


def test_the_summary_shows_the_estimators_notes(tmp_path, capsys):
    rec, tl, truth, _ = scene(seed=8)
    d = np.array(rec.diodes)
    o = tl.overlaps[1]
    d[o.start:o.end, 0, 1:] = np.nan  # the left hand shows one diode through two-hand state 1
    fsr = np.where(tl.contacts, 4.0, 0.05) + 0.01 * np.random.default_rng(8).random(tl.contacts.shape)
    path = tmp_path / "hidden.h5"
    save_recording(dataclasses.replace(rec, diodes=d, fsr=fsr), path)
    rc = main(["reconstruct", str(path), "--method", "svd", "--no-condition", "--out", str(tmp_path / "s.json")])
    out = capsys.readouterr().out
    assert rc == 0 and "svd: two-hand state 1" in out and "taken as still" in out


def test_method_variants():
    from dualgrasp_fg.errors import DualgraspError
    from dualgrasp_fg.estimate.graph import GraphParams
    from dualgrasp_fg.pipeline import method_and_params

    assert method_and_params("svd") == ("svd", None)
    m, p = method_and_params("graph+drift")
    assert m == "graph" and isinstance(p, GraphParams) and p.drift.enabled and not GraphParams().drift.enabled
    m, p = method_and_params("graph+diodes")
    assert m == "graph" and p.motion.origin == "diodes" and GraphParams().motion.origin == "smoothest"
    with pytest.raises(DualgraspError, match="graph\\+drift"):
        method_and_params("kalman")


def test_a_short_calibration_session_is_named_and_its_error_carried(tmp_path, capsys):
    """A session with fewer presses than the recommended protocol gets a note in the summary; the model
    records the touches and standard errors, and the graph's offset uncertainty is the session's own."""
    import drivers.sim as sim
    from dualgrasp_fg.calibration import RECOMMENDED_PRESSES
    from dualgrasp_fg.pipeline import reconstruct

    rec = sim.simulate("bottle", seed=3, rate=40, grasps=3, noise="default", calibration_presses=3)
    path = tmp_path / "short.h5"
    save_recording(rec, path)
    rc = main(["reconstruct", str(path), "--method", "svd", "--out", str(tmp_path / "m.json")])
    out = capsys.readouterr().out
    assert rc == 0
    assert f"calibration: 10 of 10 calibrated fingers have fewer than the recommended {RECOMMENDED_PRESSES} touches" in out
    meta = json.loads((tmp_path / "m.json").read_text())["meta"]
    assert meta["calibration"]["touches"] == [[3] * 5] * 2
    se = np.array(meta["calibration"]["stderr_m"], float)
    assert se.shape == (2, 5) and np.all((se > 0) & (se < 1e-3))
    r = reconstruct(rec, "graph")
    np.testing.assert_allclose(r.model.meta["params"]["contacts"]["offset_std"], np.maximum(se, 1e-4))
    assert r.model.meta["calibration"]["notes"] == list(r.calibration.notes)
    # a finger that never touched keeps the default offset, and with it the default's uncertainty
    from dualgrasp_fg.calibration import DEFAULT_OFFSET_STD
    from dualgrasp_fg.pipeline import calibrated_offset_std

    fsr = np.array(rec.calibration.fsr)
    fsr[:, 1, 0] = 0.0  # the right thumb's sensor is dead
    cal_rec = dataclasses.replace(rec, calibration=dataclasses.replace(rec.calibration, fsr=fsr))
    r = reconstruct(cal_rec, "graph")
    std = np.array(r.model.meta["params"]["contacts"]["offset_std"])
    assert std[1, 0] == DEFAULT_OFFSET_STD and np.all(std[0] < 1e-3)
    assert calibrated_offset_std(r.calibration)[1][0] == DEFAULT_OFFSET_STD
    assert any("right thumb: never touches" in n for n in r.model.meta["calibration"]["notes"])
