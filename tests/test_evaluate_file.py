"""`dualgrasp evaluate MODEL.json --truth REC.h5`: the front-end metrics come from the model file too."""

import json
import subprocess
import sys

import pytest

import drivers.sim as sim
import dualgrasp_fg as dg


def test_model_file_gives_front_end_metrics(tmp_path):
    rec = sim.simulate("drill", seed=4, rate=60.0)
    result = dg.reconstruct(rec, method="svd")
    direct = dg.evaluate_model(result, rec)
    path = dg.save_model(result.model, tmp_path / "m.json")
    from_file = dg.evaluate_model(dg.load_model(path), rec)
    for key in ("contact_f1", "grasp_boundary_error_s", "calibration_offset_error_m"):
        assert from_file[key] is not None, key
        assert from_file[key] == pytest.approx(direct[key], rel=1e-9, abs=1e-12), key
    dg.save_recording(rec, tmp_path / "r.h5")
    r = subprocess.run([sys.executable, "-m", "dualgrasp_fg.cli", "evaluate", str(path), "--truth", str(tmp_path / "r.h5"),
                        "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["contact_f1"] == pytest.approx(direct["contact_f1"])
