"""The kinematic grasp timeline (the diodes alone) against the true grasps, and the graph's pose from it.

    .venv/bin/python benchmarks/bench_kinematic.py [--objects bottle,orange,book,hammer,drill,phone]
        [--seeds 20 21 22 23 24] [--rate 120] [--noise default] [--object-markers N] [--no-solve] [--csv FILE]

For every object and seed: a simulated recording (default noise profile, 10 grasps) with its FSR channels
removed; :func:`dualgrasp_fg.timeline_kinematic.kinematic_timeline` on its conditioned tracks (as
``reconstruct --timeline kinematic`` runs it) against the true grasps — grasp F1 (:func:`~dualgrasp_fg.timeline.
match_grasps`: same hand, overlapping, one to one), the boundary errors (start and end of every matched grasp),
the share of (matched grasp, finger) whose contact state agrees with the truth — and, unless ``--no-solve``, the graph's final-pose error from the kinematic timeline and from the FSR
timeline of the same recording (with its FSR channels), and their ratio. The issue's targets: F1 >= 0.95,
median boundary error <= 50 ms, final pose within 1.5 x of the FSR timeline's. Prints one row per recording
and a summary per object and over all; ``--csv`` also writes the rows. Not a test: the times depend on the
machine's load. ``--object-markers N`` gives the simulated object N markers (:func:`drivers.sim.simulate`'s
``object_markers``): with 3 or more the timeline is decided by them (:mod:`dualgrasp_fg.timeline_objects`); the
FSR timeline's graph solve then uses them too.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import sys
import time

import numpy as np

OBJECTS = ("bottle", "orange", "book", "hammer", "drill", "phone")


def one(obj: str, seed: int, rate: float, solve: bool, noise: str = "default", object_markers: int = 0) -> dict:
    """The figures of one recording (module docstring)."""
    from drivers.sim import simulate
    from dualgrasp_fg.condition import condition_recording
    from dualgrasp_fg.errors import DualgraspError
    from dualgrasp_fg.evaluate import evaluate
    from dualgrasp_fg.pipeline import reconstruct
    from dualgrasp_fg.timeline import match_grasps
    from dualgrasp_fg.timeline_kinematic import KinematicParams, kinematic_timeline

    rec = simulate(obj, seed=seed, rate=rate, noise=noise, object_markers=object_markers)
    nofsr = dataclasses.replace(rec, fsr=None)
    cond, _ = condition_recording(nofsr)
    row: dict = {"object": obj, "seed": seed, "true_grasps": len(rec.truth.grasps)}
    t0 = time.perf_counter()
    try:
        tl = kinematic_timeline(cond)
    except DualgraspError as exc:
        row["error"] = f"kinematic: {exc}"
        tl = kinematic_timeline(cond, KinematicParams(on_break="longest"))
    row["timeline_s"] = time.perf_counter() - t0
    m = match_grasps(tl, rec)
    row["grasps"] = len(tl.grasps)
    row["f1"] = 2 * len(m.pairs) / (len(rec.truth.grasps) + len(tl.grasps))
    row["boundary_errors_s"] = np.abs(np.r_[m.start_error_s, m.end_error_s])
    row["median_boundary_error_s"] = float(np.median(row["boundary_errors_s"])) if m.pairs else float("nan")
    row["min_confidence"] = min(g.confidence for g in tl.grasps)
    agree = [tl.grasps[i].finger_mask == np.array(rec.truth.grasps[j].fingers) for i, j in m.pairs]
    row["finger_agreement"] = float(np.mean(agree)) if agree else float("nan")
    if solve:
        from dualgrasp_fg.timeline_kinematic import kinematic_timeline as source

        for name, r, kw in (("kin", nofsr, {"timeline": source}), ("fsr", rec, {})):
            try:
                res = reconstruct(r, "graph", features=False, **kw)
                ev = evaluate(res.model, rec)
                row[f"{name}_pos_mm"] = 1e3 * ev["final_position_error_m"]
                row[f"{name}_rot_deg"] = ev["final_rotation_error_deg"]
            except DualgraspError as exc:
                row[f"{name}_pos_mm"] = row[f"{name}_rot_deg"] = float("nan")
                row["error"] = (row.get("error", "") + f" {name} graph: {exc}").strip()
    return row


def _fmt(x, spec: str) -> str:
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def print_row(r: dict) -> None:
    print(f"{r['object']:7s} {r['seed']:3d}  grasps {r['grasps']:2d}/{r['true_grasps']:2d}  F1 {r['f1']:.3f}  "
          f"boundary median {_fmt(1e3 * r['median_boundary_error_s'], '5.1f')} ms  "
          f"max {_fmt(1e3 * float(np.max(r['boundary_errors_s'])) if r['boundary_errors_s'].size else None, '5.0f')} ms  "
          f"conf>={r['min_confidence']:.2f}  fingers {r['finger_agreement']:.3f}  "
          + (f"final kin {_fmt(r.get('kin_pos_mm'), '.2f')} mm {_fmt(r.get('kin_rot_deg'), '.2f')} deg  "
             f"fsr {_fmt(r.get('fsr_pos_mm'), '.2f')} mm {_fmt(r.get('fsr_rot_deg'), '.2f')} deg"
             if "kin_pos_mm" in r else "")
          + (f"  [{r['error'][:160]}]" if r.get("error") else ""), flush=True)


def summary(rows: list[dict], label: str, solve: bool) -> str:
    """F1 (min, mean), boundary errors (median and 90th percentile of all), final-pose errors (median and worst
    of each timeline) and the ratios kinematic / FSR of the medians and of the worsts."""
    be = np.concatenate([r["boundary_errors_s"] for r in rows])
    f1 = np.array([r["f1"] for r in rows])
    fa = np.mean([r["finger_agreement"] for r in rows])
    s = (f"{label:7s} n={len(rows):2d}  F1 min {f1.min():.3f} mean {f1.mean():.3f}  boundary median "
         f"{1e3 * np.median(be):.1f} ms, p90 {1e3 * np.percentile(be, 90):.0f} ms, max {1e3 * be.max():.0f} ms  "
         f"fingers {fa:.3f}")
    if solve:
        out = []
        for q in ("pos_mm", "rot_deg"):
            k = np.array([r.get(f"kin_{q}", np.nan) for r in rows], float)
            f = np.array([r.get(f"fsr_{q}", np.nan) for r in rows], float)
            ok = np.isfinite(k) & np.isfinite(f)
            if not ok.any():
                continue
            unit = q.split("_")[1]
            out.append(f"{q.split('_')[0]}: kin median {np.median(k[ok]):.2f} worst {k[ok].max():.2f} {unit}, fsr median "
                       f"{np.median(f[ok]):.2f} worst {f[ok].max():.2f} {unit}, ratio median "
                       f"{np.median(k[ok]) / np.median(f[ok]):.2f} worst {k[ok].max() / f[ok].max():.2f}"
                       + (f" ({int((~ok).sum())} without a model)" if (~ok).any() else ""))
        s += "\n        " + "\n        ".join(out)
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[20, 21, 22, 23, 24])
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--noise", default="default", help="the simulator's noise profile")
    ap.add_argument("--object-markers", type=int, default=0, metavar="N",
                    help="markers fixed on the simulated object (default 0; 3 or more decide the timeline)")
    ap.add_argument("--no-solve", action="store_true", help="the timelines only, no graph solves")
    ap.add_argument("--csv", help="also write one row per recording to this CSV file")
    a = ap.parse_args(argv)
    rows = []
    for obj in a.objects.split(","):
        for seed in a.seeds:
            r = one(obj, seed, a.rate, not a.no_solve, a.noise, a.object_markers)
            print_row(r)
            rows.append(r)
    print()
    for obj in dict.fromkeys(r["object"] for r in rows):
        print(summary([r for r in rows if r["object"] == obj], obj, not a.no_solve))
    print(summary(rows, "all", not a.no_solve))
    if a.csv:
        keys = [k for k in rows[0] if k != "boundary_errors_s"] + ["error"]
        with open(a.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(dict.fromkeys(keys)), extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
