"""`dualgrasp demo`, `evaluate` and `compare` end to end: exit codes, outputs, one-line failures."""

import json
import subprocess
import sys

import pytest

from dualgrasp_fg.evaluate import METRIC_KEYS


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "dualgrasp_fg.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env={"MPLBACKEND": "Agg", **__import__("os").environ})


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    r = _cli("demo", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    return out, r


def test_demo_prints_both_methods_and_writes_models_and_figures(demo_dir):
    out, r = demo_dir
    head = [line for line in r.stdout.splitlines() if line.startswith("metric")][0]
    assert head.split()[-2:] == ["svd", "graph"]
    assert "final position error [mm]" in r.stdout
    for name in ("demo.h5", "MODEL_svd.json", "MODEL_graph.json", "figure_svd.png", "figure_graph.png",
                 "metrics.json"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())
    for method in ("svd", "graph"):
        assert set(METRIC_KEYS) <= set(metrics[method])
        assert metrics[method]["final_position_error_m"] < 0.05  # a reconstruction, not noise
    assert metrics["graph"]["final_pose_nees"] is not None  # the graph has covariances


def test_evaluate_cli_table_and_json(demo_dir):
    out, _ = demo_dir
    r = _cli("evaluate", str(out / "MODEL_graph.json"), "--truth", str(out / "demo.h5"), "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert set(METRIC_KEYS) <= set(m) and m["method"] == "graph"
    ref = json.loads((out / "metrics.json").read_text())["graph"]
    assert m["final_position_error_m"] == pytest.approx(ref["final_position_error_m"], rel=1e-9)
    r = _cli("evaluate", str(out / "MODEL_svd.json"), "--truth", str(out / "demo.h5"))
    assert r.returncode == 0 and "final rotation error [deg]" in r.stdout


def test_compare_cli_on_a_simulated_recording(demo_dir):
    out, _ = demo_dir
    r = _cli("compare", str(out / "demo.h5"), "--methods", "svd", "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    ref = json.loads((out / "metrics.json").read_text())["svd"]
    assert m["svd"]["final_position_error_m"] == pytest.approx(ref["final_position_error_m"], rel=1e-9)


def test_cli_failures_are_one_line(tmp_path):
    r = _cli("evaluate", str(tmp_path / "missing.json"), "--truth", str(tmp_path / "x.h5"))
    assert r.returncode == 1 and "missing.json: no such model file" in r.stderr
    assert r.stderr.strip().count("\n") == 0
    r = _cli("evaluate", "m.json")  # --truth is required
    assert r.returncode == 2
    r = _cli("compare", str(tmp_path / "x.h5"), "--methods", "svd,magic")  # bad usage: exit 2, still one line
    assert r.returncode == 2 and "--methods 'svd,magic'" in r.stderr and r.stderr.strip().count("\n") == 0
    r = _cli("compare", str(tmp_path / "x.h5"))
    assert r.returncode == 1 and "no such file" in r.stderr
    (tmp_path / "afile").write_text("a file, not a folder")
    r = _cli("demo", "--out", str(tmp_path / "afile" / "demo"), "--quiet")
    assert r.returncode == 1 and "cannot create the output folder" in r.stderr and r.stderr.strip().count("\n") == 0


def test_evaluate_cli_refuses_a_recording_without_truth(demo_dir, tmp_path):
    import dataclasses

    from dualgrasp_fg.io import load_recording, save_recording

    out, _ = demo_dir
    rec = load_recording(out / "demo.h5")
    bare = save_recording(dataclasses.replace(rec, truth=None), tmp_path / "bare.h5")
    r = _cli("evaluate", str(out / "MODEL_graph.json"), "--truth", str(bare))
    assert r.returncode == 1 and "has no ground truth" in r.stderr and r.stderr.strip().count("\n") == 0
    r = _cli("compare", str(bare), "--methods", "svd")
    assert r.returncode == 0 and "no ground truth; solver statistics and final poses" in r.stdout
