"""bench: campaign definitions, serial and Dask runners (same numbers), summaries, outputs, the CLI."""

import csv
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from dualgrasp_fg import bench
from dualgrasp_fg.bench import CAMPAIGNS, TIMING_KEYS, Campaign, CampaignResult, campaign, run_trials, summarize


def seeded_trial(spec):
    """A stand-in trial: a few seeded random numbers per method (module level, so Dask workers import it)."""
    rng = np.random.default_rng(spec["seed"])
    rows = []
    for m in spec["methods"]:
        e = rng.random(2)
        rows.append({**{k: v for k, v in spec.items() if k != "methods"}, "method": m,
                     "final_position_error_m": float(e[0]) * 1e-3, "final_rotation_error_deg": float(e[1]),
                     "trajectory_rmse_position_m": float(e[0]) * 5e-4, "contact_rmse_m": None,
                     "final_pose_nees": float(rng.chisquare(6)), "seconds": float(rng.random()), "error": None})
    return rows


def failing_trial(spec):
    raise RuntimeError(f"seed {spec['seed']} broke")


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def test_every_campaign_is_defined_as_the_issue_asks():
    for name in CAMPAIGNS:
        for quick in (False, True):
            c = campaign(name, quick=quick)
            assert c.trials and c.quick == quick
            json.dumps(list(c.trials))  # trials travel to workers as plain data
    paper = campaign("paper")
    assert len({t["seed"] for t in paper.trials if t["noise"] == "default"}) == 10
    assert all(t["object"] == "bottle" and t["grasps"] >= 10 and t["noise"] in ("default", "white") for t in paper.trials)
    rates = {t["rate"] for t in campaign("sweep").trials if t["axis"] == "rate"}
    assert min(rates) == 25.0 and max(rates) == 480.0
    assert sum(t["noise"] == "gaussian" for t in campaign("nees").trials) >= 50
    speed = campaign("speed")
    assert {t["duration"] for t in speed.trials} >= {30.0, 600.0}
    assert all(t["rate"] == 480.0 for t in speed.trials) and speed.exclusive
    with pytest.raises(bench.BenchError, match="unknown campaign 'nope'"):
        campaign("nope")


def _trials(n=6):
    return [{"campaign": "paper", "seed": s, "methods": ["svd", "graph"]} for s in range(n)]


def test_serial_runner_keeps_trial_order_and_is_reproducible():
    a = run_trials(seeded_trial, _trials())
    b = run_trials("tests.test_bench:seeded_trial", _trials())
    assert [r[0]["seed"] for r in a] == list(range(6))
    assert a == b


def test_dask_local_cluster_gives_the_serial_numbers():
    serial = run_trials(seeded_trial, _trials(8))
    with bench.local_client(2) as client:
        assert client.scheduler.address.startswith("tcp://127.0.0.1:")
        dask = run_trials(seeded_trial, _trials(8), client=client)
        excl = run_trials(seeded_trial, _trials(3), client=client, exclusive=True)
    assert dask == serial
    assert excl == serial[:3]


def test_paper_summary_gives_worst_and_median():
    rows = [r for rs in run_trials(seeded_trial, _trials(5)) for r in rs]
    s = {d["method"]: d for d in summarize("paper", rows)}
    p = np.array([r["final_position_error_m"] for r in rows if r["method"] == "graph"]) * 1e3
    assert s["graph"]["median_final_position_mm"] == pytest.approx(np.median(p))
    assert s["graph"]["worst_final_position_mm"] == pytest.approx(p.max())
    assert s["graph"]["trials"] == 5 and s["graph"]["failed"] == 0


def test_nees_summary_interval_and_consistency():
    rows = [{**r, "noise": "gaussian"} for rs in run_trials(seeded_trial, _trials(60)) for r in rs]
    s = {d["method"]: d for d in summarize("nees", rows)}
    d = s["graph"]
    assert d["with_covariance"] == 60
    assert d["interval_low"] < 6.0 < d["interval_high"]
    assert d["consistent"] == (d["interval_low"] <= d["mean_nees"] <= d["interval_high"])
    # an over-confident estimator: NEES 10x too large is flagged
    bad = [{**r, "final_pose_nees": 10 * r["final_pose_nees"]} for r in rows if r["method"] == "graph"]
    assert summarize("nees", bad)[0]["consistent"] is False


def test_failed_trials_are_counted_not_fatal(tmp_path):
    c = Campaign("paper", "test", tuple(_trials(3)), trial="tests.test_bench:seeded_trial")
    res = bench.run_campaign(c)
    assert len(res.rows) == 6 and not res.failures
    rows = list(res.rows)
    rows[0] = {**rows[0], "error": "TimelineError: no grasp", "final_position_error_m": None}
    res = CampaignResult(c, tuple(rows), tuple(summarize("paper", rows)), 1.0, "serial", bench.machine_info())
    assert len(res.failures) == 1
    assert {d["method"]: d["failed"] for d in res.summary}[rows[0]["method"]] == 1
    assert "failures: TimelineError: no grasp" in bench.format_summary(res)
    with pytest.raises(RuntimeError):
        run_trials(failing_trial, _trials(1))


def test_outputs_csv_json_png(tmp_path):
    c = Campaign("paper", "test", tuple(_trials(4)), trial="tests.test_bench:seeded_trial")
    res = bench.run_campaign(c)
    paths = bench.write_outputs(res, tmp_path, command="dualgrasp bench --campaign paper")
    with paths["rows"].open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8 and {"seed", "method", "final_position_error_m"} <= set(rows[0])
    doc = json.loads(paths["json"].read_text())
    assert doc["command"] == "dualgrasp bench --campaign paper" and doc["machine"]["cores"] >= 1
    assert len(doc["summary"]) == 2
    assert paths["plot"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    txt = bench.format_summary(res)
    assert "median_final_position_mm" in txt and "8 rows" in txt


@pytest.mark.parametrize("name", ["sweep", "nees", "speed"])
def test_other_plots_render(tmp_path, name):
    rows = []
    for s in range(3):
        for m in ("svd", "graph"):
            rows.append({"axis": "noise" if s < 2 else "rate", "noise": "gaussian", "noise_scale": [0.5, 1.0, 1.0][s],
                         "rate": [120.0, 120.0, 25.0][s], "duration": [30.0, 60.0, 60.0][s], "method": m,
                         "final_position_error_m": 1e-3 * (s + 1), "final_rotation_error_deg": 0.1,
                         "final_pose_nees": 5.0 + s, "wall_s": 1.0 + s, "peak_rss_mb": 200.0 + s, "frames": 100,
                         "error": None})
    c = Campaign(name, "test", ())
    res = CampaignResult(c, tuple(rows), tuple(summarize(name, rows)), 0.1, "serial", {})
    paths = bench.write_outputs(res, tmp_path)
    assert paths["plot"].stat().st_size > 1000


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "dualgrasp_fg.cli", *args], capture_output=True, text=True,
                          timeout=120)


def test_cli_usage_and_failures():
    r = _cli("bench", "--help")
    assert r.returncode == 0 and "--scheduler" in r.stdout and "--quick" in r.stdout
    r = _cli("bench", "--workers", "x")
    assert r.returncode == 2
    r = _cli("bench", "--campaign", "nope")
    assert r.returncode == 1 and r.stderr.strip().count("\n") == 0 and "unknown campaign 'nope'" in r.stderr
    r = _cli("bench", "--serial", "--scheduler", "tcp://127.0.0.1:1")
    assert r.returncode == 1 and "exclude each other" in r.stderr
    r = _cli("bench", "--scheduler", "tcp://127.0.0.1:9", "--scheduler-timeout", "1", "--campaign", "paper")
    assert r.returncode == 1 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in r.stderr
    assert r.stderr.strip().count("\n") == 0


def test_subset_keeps_seeds_and_the_swept_axis():
    c = bench.subset(campaign("sweep"), seeds=[0], rate=60.0, grasps=6)
    assert {t["seed"] for t in c.trials} == {0}
    assert all(t["grasps"] == 6 for t in c.trials)
    assert {t["rate"] for t in c.trials if t["axis"] == "noise"} == {60.0}
    assert {t["rate"] for t in c.trials if t["axis"] == "rate"} == {25.0, 60.0, 120.0, 240.0, 480.0}


def _tiny_campaign():
    trials = tuple({"campaign": "paper", "object": "bottle", "grasps": 4, "noise": "gaussian", "rate": 25.0,
                    "seed": s, "methods": ["svd", "graph"]} for s in range(4))
    return Campaign("paper", "tiny", trials)


def test_a_real_campaign_on_a_local_dask_cluster_matches_the_serial_run():
    """Simulate -> reconstruct (svd, graph) -> evaluate, on 2 loopback workers and in this process."""
    import drivers.sim  # noqa: F401
    c = _tiny_campaign()
    serial = bench.run_campaign(c)
    with bench.local_client(2) as client:
        assert client.scheduler.address.startswith("tcp://127.0.0.1:")
        dask = bench.run_campaign(c, client=client)
    assert not serial.failures, serial.failures[0]["error"]
    assert _strip(dask.rows) == _strip(serial.rows)
    assert dask.executor.startswith("dask tcp://127.0.0.1:") and serial.executor == "serial"
    graph = [r for r in serial.rows if r["method"] == "graph"]
    assert all(r["final_pose_nees"] is not None and r["final_position_error_m"] < 0.01 for r in graph)


def test_speed_trial_measures_a_fresh_process():
    import drivers.sim  # noqa: F401
    rows = bench.speed_trial({"campaign": "speed", "object": "bottle", "noise": "gaussian", "rate": 25.0, "seed": 0,
                              "duration": 20.0, "methods": ["svd"]})
    (row,) = rows
    assert row["error"] is None, row["error"]
    assert row["frames"] == pytest.approx(500, abs=2)
    assert row["wall_s"] > 0 and row["peak_rss_mb"] > 50  # a Python process with numpy and gtsam loaded
    assert row["rss_increase_mb"] >= 0 and row["final_position_error_m"] < 0.01
    assert row["converged"] is True


def test_the_speed_child_reports_the_solver_s_verdict(tmp_path, monkeypatch, capsys):
    import io as _io

    import dualgrasp_fg.pipeline as pipeline
    from drivers.sim import simulate
    from dualgrasp_fg.bench import campaigns
    from dualgrasp_fg.io import save_recording

    rec = simulate("bottle", seed=0, rate=25.0, duration=20.0, noise="gaussian")
    path = save_recording(rec, tmp_path / "rec.h5")
    real = pipeline.reconstruct

    def unconverged(*a, **k):
        r = real(*a, **k)
        solver = dataclasses.replace(r.model.solver, converged=False)
        return dataclasses.replace(r, model=dataclasses.replace(r.model, solver=solver))

    monkeypatch.setattr(pipeline, "reconstruct", unconverged)
    monkeypatch.setattr("sys.stdin", _io.StringIO(json.dumps({"path": str(path), "method": "svd"})))
    assert campaigns._child_main() == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["converged"] is False
    summary = bench.summarize("speed", [{"duration": 20.0, "method": "graph", "converged": False, "wall_s": 1.0},
                                        {"duration": 20.0, "method": "graph", "converged": True, "wall_s": 1.0}])
    assert summary[0]["not_converged"] == 1


def test_peak_memory_of_a_child_is_its_own_not_its_parents():
    """A child forked from a process with a big peak reports its own, small peak (ru_maxrss would not)."""
    big = np.ones(400 * 2**20 // 8)  # 400 MiB in this process
    big[::4096] = 2.0
    code = "from dualgrasp_fg.bench.campaigns import _peak_rss_mb; print(_peak_rss_mb())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    del big
    assert float(out) < 300


def test_partial_results_are_kept_as_trials_finish(tmp_path):
    c = Campaign("paper", "test", tuple(_trials(3)), trial="tests.test_bench:seeded_trial")
    part = tmp_path / "paper.partial.jsonl"
    res = bench.run_campaign(c, partial=part)
    lines = [json.loads(x) for x in part.read_text().splitlines()]
    assert len(lines) == len(res.rows) == 6
    assert sorted({x["trial"] for x in lines}) == [0, 1, 2]


def test_speed_child_gets_the_launching_shells_thread_and_malloc_settings(monkeypatch):
    """A Dask nanny sets MALLOC_TRIM_THRESHOLD_ and one-thread BLAS in its workers; the timed child must not
    inherit them (they slow the graph solve by ~15 %), but what the launching shell had."""
    from dualgrasp_fg.bench import campaigns as bench

    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    spec = {"launch_env": {"MALLOC_TRIM_THRESHOLD_": None, "OMP_NUM_THREADS": "4", "MKL_NUM_THREADS": None,
                           "OPENBLAS_NUM_THREADS": None}}
    env = bench._child_env(spec)
    assert "MALLOC_TRIM_THRESHOLD_" not in env and env["OMP_NUM_THREADS"] == "4" and env["MPLBACKEND"] == "Agg"
    assert bench._child_env({})["MALLOC_TRIM_THRESHOLD_"] == "65536"  # no launcher values: left as they are
    assert all(t["launch_env"].keys() == set(bench._NANNY_ENV) for t in bench.campaign("speed").trials)
    # what the process had when bench was imported, not what a local cluster wrote into os.environ since
    # (the monkeypatched values above stand for it)
    launch = bench.campaign("speed").trials[0]["launch_env"]
    assert launch == bench._ENV_AT_IMPORT
    if bench._ENV_AT_IMPORT["OMP_NUM_THREADS"] != "1":
        assert launch["OMP_NUM_THREADS"] != "1"


_NO_DASK = "import sys; sys.modules['dask'] = None; sys.modules['distributed'] = None\n"


def test_the_core_and_every_other_command_work_without_dask(tmp_path):
    """Dask is the ``bench`` extra: with it unimportable the library, the CLI's parser and a non-bench command
    work, and ``dualgrasp bench`` says in one line what to install (exit 1)."""
    code = _NO_DASK + (
        "import dualgrasp_fg, dualgrasp_fg.bench\n"
        "from dualgrasp_fg.cli import build_parser, main\n"
        "build_parser()\n"
        f"rc = main(['simulate', '--object', 'bottle', '--seed', '0', '--rate', '25', '--grasps', '4', "
        f"'--out', {str(tmp_path / 'r.h5')!r}])\n"
        f"rc += main(['info', {str(tmp_path / 'r.h5')!r}])\n"
        "assert 'distributed' not in sys.modules or sys.modules['distributed'] is None\n"
        "print('RC', rc)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "RC 0" in r.stdout
    code = _NO_DASK + "from dualgrasp_fg.cli import main; sys.exit(main(['bench', '--campaign', 'paper', '--quick']))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and r.stderr.strip().count("\n") == 0, r.stderr
    assert "pip install 'dualgrasp_fg[bench]'" in r.stderr


def test_a_campaigns_extra_columns_join_each_row_and_their_failure_keeps_the_metrics():
    from dualgrasp_fg.bench.campaigns import method_rows

    spec = {"campaign": "t", "object": "bottle", "seed": 1, "rate": 60.0, "grasps": 4, "noise": "default",
            "methods": ["svd"]}
    seen = []

    def extra(rec, r, row):
        seen.append((rec.n_frames, len(r.model.grasps), row["method"]))
        return {"extra_frames": rec.n_frames}

    (row,) = method_rows(spec, extra)
    assert row["error"] is None and row["extra_frames"] == row["frames"] == seen[0][0]
    assert seen == [(row["frames"], row["n_grasps"], "svd")]

    def broken(rec, r, row):
        raise ValueError("no bound here")

    (bad,) = method_rows(spec, broken)
    assert "no bound here" in bad["error"]
    assert bad["final_position_error_m"] == pytest.approx(row["final_position_error_m"], rel=1e-12)


def test_a_seed_offset_shifts_every_trial_and_nothing_else():
    """``campaign(name, seed_offset=K)`` (``dualgrasp bench --seed-offset K``): the same trials, each seed K on."""
    from dualgrasp_fg.bench.campaigns import BenchError

    for name in CAMPAIGNS:
        base, moved = campaign(name, quick=True), campaign(name, quick=True, seed_offset=50)
        assert len(moved.trials) == len(base.trials) > 0 and moved.trial == base.trial
        for a, b in zip(base.trials, moved.trials):
            assert b["seed"] == a["seed"] + 50 and {k: v for k, v in b.items() if k != "seed"} == \
                {k: v for k, v in a.items() if k != "seed"}
    with pytest.raises(BenchError, match="whole number"):
        campaign("bound", seed_offset=-1)
