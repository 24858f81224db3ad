"""Does ``dualgrasp live`` keep up with a 480 Hz (or ``--rate``) stream, and does its final model match the batch
graph solve?

    .venv/bin/python benchmarks/bench_live.py [--seconds 60] [--rate 480] [--object bottle] [--seed 0] [--json] \
        [--no-contrast]

1. Simulates a recording (``drivers.sim.simulate``) of ``--seconds`` at ``--rate`` Hz and saves it.
2. Starts ``dualgrasp live`` (a separate process) and ``dualgrasp replay`` of the recording (another one), both
   on loopback, and waits for both.
3. Reads live's report: how far the processed frames lag behind the stream clock over time (beyond the
   front end's fixed latency), the solver's busy fraction, the window size, and the window solves' CPU time
   (``LiveStats``: the solving thread's ``time.thread_time``, in ``finish()`` with the graph's worker threads'; less
   affected by other processes than the wall times).
4. Runs the batch graph solve on the same recording (default GraphParams — centred, rigid grasps — the model
   the live window solves by default; and, for contrast, with the hand's drift knots, GraphParams(drift=True))
   and checks the live pose of the batch's final frame within the batch model's 3 sigma (per tangent component,
   Pose3 order rotation, translation), and reports the NEES of the difference. ``--drift`` runs live with the
   drift knots too (then the first comparison is against the batch with them); ``--no-contrast`` skips the
   second batch solve (the other drift variant).
5. Records the load average before and after (the machine is shared).

Prints one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _log_se3(D: np.ndarray) -> np.ndarray:
    """Pose3 Logmap (rotation, then translation), the tangent the covariances are in."""
    from dualgrasp_fg.geometry import pose_log

    return pose_log(D)


def compare_with_batch(rec, live_model, drift: bool = False, contrast: bool = True) -> dict:
    """The live final pose against the batch graph solve on ``rec`` (``batch``: the live model's, GraphParams()
    or with ``drift`` GraphParams(drift=True)): the difference in the batch final pose's tangent, its sigmas,
    whether every component is within 3 sigma, the NEES of the difference; and the same against the other
    variant (``batch_other``: with drift knots when live ran without, and the other way round)."""
    from dualgrasp_fg.calibration import DEFAULT_OFFSETS
    from dualgrasp_fg.estimate.graph import DriftParams, GraphParams, estimate_graph
    from dualgrasp_fg.timeline import build_timeline, detect_contacts

    tl = build_timeline(rec, detect_contacts(rec))
    out = {"live_grasps": len(live_model.grasps), "final_frame_live": int(live_model.frames[-1])}
    same, other = GraphParams(drift=DriftParams(enabled=drift)), GraphParams(drift=DriftParams(enabled=not drift))
    out["live_drift"] = bool(drift)
    for key, gp in (("batch", same), ("batch_other", other))[:2 if contrast else 1]:
        t = time.perf_counter()
        batch = estimate_graph(rec, tl, DEFAULT_OFFSETS, gp)
        secs = time.perf_counter() - t
        P = batch.final_covariance
        f = int(batch.frames[-1])
        # the live pose of the batch's final frame (the two front ends may end the last grasp a few frames apart)
        where = np.flatnonzero(live_model.frames == f)
        Tl = live_model.world_T_object[where[0]] if where.size else live_model.world_T_object[-1]
        xi = _log_se3(np.linalg.inv(batch.world_T_object[-1]) @ Tl)
        sd = np.sqrt(np.diag(P)) if P is not None else np.full(6, np.nan)
        out[key] = {
            "seconds": secs, "grasps": len(batch.grasps), "final_frame": f,
            "final_diff_tangent": xi.tolist(), "final_sigma": sd.tolist(),
            "diff_in_sigmas": (xi / sd).tolist(),
            "within_3_sigma": bool(np.all(np.abs(xi) <= 3 * sd)),
            "diff_nees": float(xi @ np.linalg.solve(P, xi)) if P is not None else None,
            "live_sigma_over_batch_sigma": (np.sqrt(np.diag(live_model.final_covariance)) / sd).tolist()
            if live_model.final_covariance is not None else None,
        }
    return out


def _print_summary(summary: dict, rec) -> None:
    """The summary as a few lines of text."""
    lv = summary["live"]
    print(f"live on {rec.duration:.0f} s at {rec.rate:.0f} Hz: busy {lv['busy_fraction']:.0%} of real time, "
          f"lag behind the stream median {lv['lag_seconds_median'] * 1e3:.0f} ms, max {lv['lag_seconds_max'] * 1e3:.0f} ms, "
          f"trend {lv['lag_slope_s_per_s'] * 1e3:+.2f} ms/s; max lag per 10 s: "
          f"{[round(x * 1e3) for x in summary['lag_by_10s']]} ms")
    print(f"window solves (per {lv['batch_seconds']:g} s of data): wall mean {lv['update_seconds_mean'] * 1e3:.1f} ms, "
          f"max {lv['update_seconds_max'] * 1e3:.1f} ms; CPU mean {lv.get('update_cpu_seconds_mean', float('nan')) * 1e3:.1f} ms, "
          f"max {lv.get('update_cpu_seconds_max', float('nan')) * 1e3:.1f} ms; busy CPU "
          f"{lv.get('busy_cpu_seconds', float('nan')) / max(lv['stream_seconds'], 1e-9):.0%} of real time; "
          f"{lv['updates']} windows, {lv['iterations_mean']:.2f} Gauss-Newton iterations, "
          f"at most {lv['window_dofs_max']} unknowns")
    vb = summary["vs_batch"]
    if isinstance(vb, dict):
        for key in [k for k in ("batch", "batch_other") if k in vb]:
            b = vb[key]
            label = f"{key} ({'with' if vb['live_drift'] != (key == 'batch_other') else 'without'} drift knots)"
            print(f"vs {label}: final frame {b['final_frame']} (live {vb['final_frame_live']}); difference in its "
                  f"sigmas {np.round(b['diff_in_sigmas'], 2).tolist()}, within 3 sigma: {b['within_3_sigma']}, "
                  f"NEES {b['diff_nees']:.2f}; live sigma / batch sigma "
                  f"{np.round(b['live_sigma_over_batch_sigma'], 2).tolist()}")
    else:
        print(f"vs batch: {vb}")
    print(f"load average (1, 5, 15 min) before {summary['load_average_1_5_15']['before']}, after "
          f"{summary['load_average_1_5_15']['after']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=480.0, help="frame rate of the simulated stream (Hz; default 480)")
    ap.add_argument("--no-contrast", action="store_true", help="skip the batch solve of the other drift variant")
    ap.add_argument("--object", default="bottle")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--drift", action="store_true", help="run live with the hand's drift knots (GraphParams.drift)")
    ap.add_argument("--out", help="folder for the recording, model, PNG and report (default: a temp folder)")
    args = ap.parse_args(argv)

    from drivers.sim import simulate
    from dualgrasp_fg import save_recording
    from dualgrasp_fg.model import load_model

    out = Path(args.out or tempfile.mkdtemp(prefix="bench_live_"))
    out.mkdir(parents=True, exist_ok=True)
    if not (args.rate > 0 and args.seconds > 0):
        ap.error("--rate and --seconds must be positive")
    rec = simulate(args.object, seed=args.seed, duration=args.seconds, rate=args.rate)
    src = out / "stream.h5"
    save_recording(rec, src)
    name = f"bench{uuid.uuid4().hex[:8]}"
    cli = [sys.executable, "-m", "dualgrasp_fg.cli"]
    load_before = os.getloadavg()
    live = subprocess.Popen(cli + ["live", "--name", name, "--out", str(out / "live.json"), "--png",
                                   str(out / "live.png"), "--report", str(out / "report.json"), "--idle", "3",
                                   "--quiet"] + (["--drift"] if args.drift else []), cwd=REPO, stderr=subprocess.PIPE,
                            text=True)
    rp = subprocess.run(cli + ["replay", str(src), "--name", name, "--wait", "60", "--quiet"], cwd=REPO,
                        capture_output=True, text=True)
    _, err = live.communicate(timeout=args.seconds + 120)
    load_after = os.getloadavg()
    if rp.returncode or live.returncode:
        print(f"replay: {rp.stderr}\nlive: {err}", file=sys.stderr)
        return 1
    report = json.loads((out / "report.json").read_text())
    model = load_model(out / "live.json")
    lag = np.array(report.pop("lag_log"))
    summary = {
        "recording": {"object": args.object, "seed": args.seed, "seconds": rec.duration, "frames": rec.n_frames,
                      "rate_hz": rec.rate},
        "live": report,
        "lag_by_10s": [float(np.max(lag[(lag[:, 0] >= s) & (lag[:, 0] < s + 10), 1]))
                       for s in range(0, int(rec.duration), 10) if np.any((lag[:, 0] >= s) & (lag[:, 0] < s + 10))],
        "out": str(out),
        "load_average_1_5_15": {"before": list(load_before), "after": list(load_after)},
    }
    from dualgrasp_fg.errors import DualgraspError

    try:
        summary["vs_batch"] = compare_with_batch(rec, model, drift=args.drift, contrast=not args.no_contrast)
    except (ImportError, DualgraspError) as exc:
        summary["vs_batch"] = f"not run: {exc}"
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        _print_summary(summary, rec)
    return 0


if __name__ == "__main__":
    sys.exit(main())
