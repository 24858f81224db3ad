"""Is the live estimator's final covariance honest under the errors as they are, as the batch graph's is?

    PYTHONPATH=$PWD nice -n 10 .venv/bin/python benchmarks/bench_live_honesty.py [--seeds 20] \
        [--profiles default,measured] [--rate 120] [--out OUT.json] [--partial OUT.jsonl]

The honesty campaign's recordings (``dualgrasp_fg.bench.campaign("honesty")``: bottle, 10 grasps, seeds from 2000;
``drivers.sim`` through ``bench.campaigns.simulate_trial``), at ``--rate`` (120 Hz by default; the campaign has 120
and 480 Hz), the first ``--seeds`` seeds of each profile. Each recording:

1. the batch graph as the campaign runs it (``pipeline.reconstruct(rec, "graph")``, defaults: nothing told, the
   final covariance under the error model measured from the recording), its final-pose NEES, and the NEES of its
   own white-noise covariance on the same solve (``meta["error_model"]["white_final_covariance"]``);
2. the live estimator fed the frames directly (48 at a time, its own causal FSR front end, as ``estimate_live``;
   not over LSL) twice: ``covariance="white"`` (the covariance before this change) and ``"correlated"`` (the
   default now): final-pose NEES of each, the window solve times (mean, max), the time ``finish()`` takes, the
   error model live measured, and its final sigmas against the batch's (per Pose3 tangent component).

Prints, per profile, the mean NEES with the 95 % interval the mean of that many honest trials lies in
(``evaluate.nees_interval``: chi-square with 6 x trials degrees of freedom) and the observed mean's own 95 %
interval (mean +- 1.96 sd / sqrt(n)); writes every trial's row to ``--partial`` as it goes (a rerun skips the
trials already there) and the summary to ``--out``. The machine's load average is recorded before and after:
the timings depend on it, the NEES do not.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def _nees(T_est: np.ndarray, T_true: np.ndarray, P) -> float | None:
    from dualgrasp_fg.evaluate import _pose_nees

    return None if P is None else _pose_nees(T_est, T_true, np.asarray(P, float))


def _truth_final(rec, model) -> np.ndarray:
    """The true final pose in the model's object-frame convention (ARCHITECTURE: the world at the first held
    frame), at the model's final frame."""
    W = np.asarray(rec.truth.world_T_object)
    f0, f = int(model.frames[0]), int(model.frames[-1])
    return W[f] @ np.linalg.inv(W[f0])


def run_live(rec, covariance: str) -> tuple:
    """``(model, finish_seconds)``: the live estimator over ``rec``, 48 frames at a time, its own front end."""
    from dualgrasp_fg.estimate.graph import GraphParams
    from dualgrasp_fg.estimate.live import LiveParams, LiveReconstructor

    live = LiveReconstructor(rate=rec.rate, params=LiveParams(graph=GraphParams().with_(covariance=covariance)))
    for s in range(0, rec.n_frames, 48):
        e = min(s + 48, rec.n_frames)
        live.push(rec.t[s:e], rec.diodes[s:e], rec.fsr[s:e])
    t0 = time.perf_counter()
    model = live.finish()
    return model, time.perf_counter() - t0


def trial(spec: dict) -> dict:
    """One recording: the batch graph and live (white, correlated) on it (module docstring)."""
    from dualgrasp_fg.bench.campaigns import simulate_trial
    from dualgrasp_fg.evaluate import evaluate
    from dualgrasp_fg.pipeline import reconstruct

    rec = simulate_trial(spec)
    row: dict = {"noise": spec["noise"], "seed": spec["seed"], "rate": spec["rate"]}
    t0 = time.perf_counter()
    batch = reconstruct(rec, method="graph").model
    row["batch_seconds"] = time.perf_counter() - t0
    em = batch.meta.get("error_model") or {}
    Tt = _truth_final(rec, batch)
    row["batch_nees"] = _nees(batch.world_T_object[-1], Tt, batch.final_covariance)
    row["batch_white_nees"] = _nees(batch.world_T_object[-1], Tt, em.get("white_final_covariance"))
    row["batch_final_position_error_m"] = evaluate(batch, rec)["final_position_error_m"]
    row["batch_error_model"] = {k: em.get(k) for k in ("white_m", "slow_m", "tau_s", "wobble_rad", "wobble_tau_s")}
    sd_b = np.sqrt(np.diag(batch.final_covariance))
    for cov in ("white", "correlated"):
        model, fin = run_live(rec, cov)
        ex = model.solver.extra
        key = f"live_{cov}"
        Tt = _truth_final(rec, model)
        row[f"{key}_nees"] = _nees(model.world_T_object[-1], Tt, model.final_covariance)
        row[f"{key}_update_ms_mean"] = 1e3 * ex["update_seconds_mean"]
        row[f"{key}_update_ms_max"] = 1e3 * ex["update_seconds_max"]
        row[f"{key}_updates"] = ex["updates"]
        row[f"{key}_finish_s"] = fin
        row[f"{key}_busy_s"] = ex["busy_seconds"]
        row[f"{key}_final_frame"] = int(model.frames[-1])
        row[f"{key}_sigma_over_batch"] = (np.sqrt(np.diag(model.final_covariance)) / sd_b).tolist()
        if cov == "correlated":
            lem = model.meta["error_model"]
            row["live_error_model"] = {k: lem[k] for k in ("white_m", "slow_m", "tau_s", "wobble_rad", "wobble_tau_s")}
            row["live_error_notes"] = lem["notes"]
            row["live_propagation_s"] = lem["propagation_seconds"]
            row["live_white_nees_same_solve"] = _nees(model.world_T_object[-1], Tt, lem["white_final_covariance"])
            row["live_final_position_error_m"] = evaluate(model, rec)["final_position_error_m"]
    return row


def _mean_ci(x: list[float]) -> tuple[float, float, float]:
    a = np.asarray([v for v in x if v is not None and math.isfinite(v)], float)
    m = float(a.mean())
    h = 1.96 * float(a.std(ddof=1)) / math.sqrt(a.size) if a.size > 1 else math.nan
    return m, m - h, m + h


def summarise(rows: list[dict]) -> dict:
    """Per profile: mean NEES (with the honest 95 % interval and the observed mean's), cost, sigma ratios."""
    from dualgrasp_fg.evaluate import nees_interval

    out = {}
    for noise in sorted({r["noise"] for r in rows}):
        rs = [r for r in rows if r["noise"] == noise]
        s: dict = {"trials": len(rs), "honest_interval": nees_interval(len(rs))}
        for k in ("live_correlated_nees", "live_white_nees", "batch_nees", "batch_white_nees"):
            s[k] = _mean_ci([r[k] for r in rs])
            s[k + "_median"] = float(np.median([r[k] for r in rs]))
        for k in ("live_white_update_ms_mean", "live_correlated_update_ms_mean", "live_white_update_ms_max",
                  "live_correlated_update_ms_max", "live_white_finish_s", "live_correlated_finish_s",
                  "live_propagation_s", "batch_seconds"):
            s[k] = float(np.mean([r[k] for r in rs]))
        ratio = np.array([r["live_correlated_sigma_over_batch"] for r in rs])
        s["sigma_live_over_batch_median"] = np.median(ratio, axis=0).tolist()
        s["sigma_live_over_batch_range"] = [float(ratio.min()), float(ratio.max())]
        s["same_final_frame"] = sum(r["live_correlated_final_frame"] == r["live_white_final_frame"] for r in rs)
        out[noise] = s
    return out


def _print(summary: dict) -> None:
    for noise, s in summary.items():
        lo, hi = s["honest_interval"]
        print(f"{noise}: {s['trials']} trials, honest 95 % interval of the mean {lo:.2f}-{hi:.2f}")
        for k in ("live_correlated_nees", "live_white_nees", "batch_nees", "batch_white_nees"):
            m, a, b = s[k]
            print(f"  {k:22s} mean {m:7.2f} (observed 95 % {a:.2f}-{b:.2f}), median {s[k + '_median']:.2f}")
        print(f"  window solve mean {s['live_white_update_ms_mean']:.1f} -> {s['live_correlated_update_ms_mean']:.1f} ms, "
              f"max {s['live_white_update_ms_max']:.1f} -> {s['live_correlated_update_ms_max']:.1f} ms; finish "
              f"{s['live_white_finish_s']:.3f} -> {s['live_correlated_finish_s']:.3f} s; propagation "
              f"{s['live_propagation_s']:.2f} s per recording; batch {s['batch_seconds']:.1f} s")
        print(f"  live sigma / batch sigma: median per component "
              f"{np.round(s['sigma_live_over_batch_median'], 3).tolist()}, range {np.round(s['sigma_live_over_batch_range'], 3).tolist()}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20, help="seeds per profile, from 2000 (default 20)")
    ap.add_argument("--profiles", default="default,measured")
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--out", help="write the summary (and every row) as JSON here")
    ap.add_argument("--partial", help="append each trial's row here as JSON lines; trials already there are skipped")
    a = ap.parse_args(argv)
    from dualgrasp_fg.bench import campaign
    from dualgrasp_fg.estimate._live_errors import TAU_GRID, WOBBLE_TAU_GRID

    profiles = a.profiles.split(",")
    specs = [t for t in campaign("honesty").trials
             if t["rate"] == a.rate and t["noise"] in profiles and t["seed"] < 2000 + a.seeds]
    rows: list[dict] = []
    done = set()
    if a.partial and Path(a.partial).exists():
        rows = [json.loads(ln) for ln in Path(a.partial).read_text().splitlines() if ln.strip()]
        done = {(r["noise"], r["seed"], r["rate"]) for r in rows}
    load_before = os.getloadavg()
    for spec in sorted(specs, key=lambda t: (t["seed"], t["noise"])):
        if (spec["noise"], spec["seed"], spec["rate"]) in done:
            continue
        row = trial(dict(spec))
        rows.append(row)
        print(f"{row['noise']} seed {row['seed']}: live NEES {row['live_correlated_nees']:.2f} (white "
              f"{row['live_white_nees']:.2f}), batch {row['batch_nees']:.2f} (white {row['batch_white_nees']:.2f})",
              flush=True)
        if a.partial:
            with open(a.partial, "a") as fh:
                fh.write(json.dumps(row) + "\n")
    summary = summarise(rows)
    _print(summary)
    meta = {"load_before": load_before, "load_after": os.getloadavg(), "tau_grid_s": TAU_GRID.tolist(),
            "wobble_tau_grid_s": WOBBLE_TAU_GRID.tolist(), "cpu_count": os.cpu_count()}
    print(f"load average before {load_before}, after {meta['load_after']}")
    if a.out:
        Path(a.out).write_text(json.dumps({"summary": summary, "meta": meta, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
