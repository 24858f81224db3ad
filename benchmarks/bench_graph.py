"""Benchmark of the graph estimator (issue 6): exactness, the paper's experiment, NEES, outliers, speed.

    .venv/bin/python benchmarks/bench_graph.py [--quick] [--rate HZ] [--seeds N] [--parts exact,paper,nees,outliers,speed]

Every figure is measured on ``drivers.sim`` recordings of the bottle with the true timeline
(``timeline_from_truth``) and the true diode offsets, so that segmentation and calibration errors are taken out;
the SVD baseline runs on the same recordings. Errors and NEES come from :func:`dualgrasp_fg.evaluate.evaluate`
(truth re-expressed in the model's object frame). Prints one line per recording and a summary per part.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim import NOISE_PROFILES, simulate
from dualgrasp_fg.errors import DualgraspError
from dualgrasp_fg.estimate.graph import DriftParams, GraphParams, NoiseParams, estimate_graph
from dualgrasp_fg.evaluate import evaluate, nees_interval
from dualgrasp_fg.timeline import timeline_from_truth


def run_one(rec, params, svd=True):
    tl = timeline_from_truth(rec)
    off = rec.truth.diode_offsets
    out = {}
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = estimate_graph(rec, tl, off, params)
    out["graph_s"] = time.perf_counter() - t
    out["graph"] = evaluate(m, rec)
    out["iterations"] = m.solver.iterations
    out["converged"] = m.solver.converged
    if svd:
        from dualgrasp_fg.estimate.svd import estimate_svd

        t = time.perf_counter()
        try:
            ms = estimate_svd(rec, tl, off)
            out["svd"] = evaluate(ms, rec)
        except DualgraspError as exc:
            out["svd"] = None
            out["svd_error"] = str(exc)[:80]
        out["svd_s"] = time.perf_counter() - t
    return out


def fmt(ev):
    if ev is None:
        return "failed"
    return (f"pos {ev['final_position_error_m'] * 1e3:7.3f} mm  rot {ev['final_rotation_error_deg']:6.3f} deg  "
            f"contacts {ev['contact_rmse_m'] * 1e3:5.2f} mm")


def part_exact(args):
    print("== exactness: noise-free bottle, graph told sigma=1e-5 and no drift")
    worst = 0.0
    for seed in range(2):
        rec = simulate("bottle", seed=seed, rate=args.rate, grasps=10, noise="noise-free")
        r = run_one(rec, GraphParams(noise=NoiseParams(sigma=1e-5), drift=DriftParams(enabled=False)), svd=False)
        ev = r["graph"]
        worst = max(worst, ev["final_position_error_m"])
        print(f"seed {seed}: {fmt(ev)}  ({r['graph_s']:.1f} s)")
    print(f"worst final position error {worst:.2e} m")


def part_paper(args):
    print(f"== the paper's experiment: bottle, 10 grasps, default noise, {args.seeds} seeds, {args.rate:g} Hz")
    rows = []
    for seed in range(args.seeds):
        rec = simulate("bottle", seed=seed, rate=args.rate, grasps=10, noise="default")
        r = run_one(rec, GraphParams())
        rows.append(r)
        print(f"seed {seed}: graph {fmt(r['graph'])} nees {r['graph']['final_pose_nees']:.1f} it {r['iterations']} "
              f"({r['graph_s']:.1f} s) | svd {fmt(r['svd'])}")
    g = np.array([[r["graph"]["final_position_error_m"], r["graph"]["final_rotation_error_deg"]] for r in rows])
    s = np.array([[r["svd"]["final_position_error_m"], r["svd"]["final_rotation_error_deg"]] for r in rows
                  if r["svd"] is not None])
    print(f"graph: worst {g[:, 0].max() * 1e3:.3f} mm {g[:, 1].max():.3f} deg; median {np.median(g[:, 0]) * 1e3:.3f} mm "
          f"{np.median(g[:, 1]):.3f} deg")
    if len(s):
        print(f"svd ({len(s)} of {len(rows)} ran): worst {s[:, 0].max() * 1e3:.3f} mm {s[:, 1].max():.3f} deg; median "
              f"{np.median(s[:, 0]) * 1e3:.3f} mm {np.median(s[:, 1]):.3f} deg")
    nees = [r["graph"]["final_pose_nees"] for r in rows]
    print(f"mean NEES on the default profile {np.mean(nees):.2f}")


def part_nees(args):
    n = args.trials
    lo, hi = nees_interval(n)
    for label, noise, extra, params in (
        ("the simulator's 'gaussian' profile (white diode noise only; occlusion and dropouts as default); graph "
         "told sigma = 0.4 mm, no drift, no gate", "gaussian", {},
         GraphParams(noise=NoiseParams(sigma=0.4e-3, outlier_gate=None), drift=DriftParams(enabled=False))),
        ("white noise + the simulator's hand drift (OU wobble); graph with its OU drift prior", "gaussian",
         dict(hand_drift=NOISE_PROFILES["default"].hand_drift), GraphParams(noise=NoiseParams(sigma=0.4e-3, outlier_gate=None))),
    ):
        vals = []
        for seed in range(n):
            rec = simulate("bottle", seed=1000 + seed, rate=args.nees_rate, grasps=args.nees_grasps, noise=noise,
                           **extra)
            r = run_one(rec, params, svd=False)
            vals.append(r["graph"]["final_pose_nees"])
        print(f"== NEES, {label}: {n} trials at {args.nees_rate:g} Hz, {args.nees_grasps} grasps: mean {np.mean(vals):.2f} "
              f"(95 % interval {lo:.2f}-{hi:.2f}), median {np.median(vals):.2f}")


def part_outliers(args):
    print("== robustness: the same recordings with 1 % of sightings replaced by outliers 2-6 cm away")
    base = dict(outlier_rate=0.0)
    ratios = []
    for seed in range(args.seeds):
        clean = simulate("bottle", seed=seed, rate=args.rate, grasps=10, noise="default", **base)
        d = np.array(clean.diodes)
        rng = np.random.default_rng(seed)
        seen = np.isfinite(d[..., 0])
        bad = seen & (rng.random(seen.shape) < 0.01)
        dirs = rng.normal(size=(int(bad.sum()), 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        d[bad] += dirs * rng.uniform(0.02, 0.06, size=(int(bad.sum()), 1))
        dirty = clean.with_diodes(d)
        a = run_one(clean, GraphParams(), svd=False)["graph"]
        b = run_one(dirty, GraphParams(), svd=False)["graph"]
        ratio = b["final_position_error_m"] / max(a["final_position_error_m"], 1e-12)
        ratios.append(ratio)
        print(f"seed {seed}: clean {fmt(a)} | 1 % outliers {fmt(b)} | ratio {ratio:.2f}")
    print(f"worst position ratio {max(ratios):.2f}")


def _vm_hwm_mib() -> float:
    """Peak resident memory of this process [MiB] (VmHWM; ru_maxrss as a fallback)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def part_speed(args):
    print(f"== speed at {args.speed_rate:g} Hz (graph with default parameters; SVD timed on the same recordings; "
          "each size in a fresh process so that the peak memory is its own)")
    import subprocess

    for dur in args.durations:
        load0 = os.getloadavg()[0]
        out = subprocess.run([sys.executable, __file__, "--parts", "speed1", "--speed-rate", str(args.speed_rate),
                              "--durations", str(dur)], capture_output=True, text=True)
        print(out.stdout.strip() + f"  [load average {load0:.2f} before, {os.getloadavg()[0]:.2f} after]")
        if out.returncode:
            print(out.stderr.strip()[-500:])


def part_speed1(args):
    dur = args.durations[0]
    rec = simulate("bottle", seed=0, rate=args.speed_rate, noise="default", duration=dur)
    r = run_one(rec, GraphParams())
    print(f"{dur:5.0f} s, {rec.n_frames} frames: graph {r['graph_s']:.1f} s ({r['iterations']} iterations, "
          f"converged {r['converged']}), svd {r['svd_s']:.1f} s, peak memory (VmHWM, simulation included) "
          f"{_vm_hwm_mib():.0f} MiB; graph final error {r['graph']['final_position_error_m'] * 1e3:.2f} mm "
          f"{r['graph']['final_rotation_error_deg']:.2f} deg")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--nees-rate", type=float, default=60.0)
    ap.add_argument("--nees-grasps", type=int, default=4)
    ap.add_argument("--speed-rate", type=float, default=480.0)
    ap.add_argument("--durations", type=float, nargs="+", default=[30.0, 120.0, 600.0])
    ap.add_argument("--parts", default="exact,paper,nees,outliers,speed")
    a = ap.parse_args(argv)
    parts = {"exact": part_exact, "paper": part_paper, "nees": part_nees, "outliers": part_outliers, "speed": part_speed,
             "speed1": part_speed1}
    for p in a.parts.split(","):
        parts[p](a)
        sys.stdout.flush()


if __name__ == "__main__":
    main()
