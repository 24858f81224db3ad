"""Speed and memory against recording length (issue 19): the speed campaign's trial for chosen lengths.

    .venv/bin/python benchmarks/bench_speed_lengths.py --durations 120 600 300 --jsonl rows.jsonl
    .venv/bin/python benchmarks/bench_speed_lengths.py --durations 120 600 --repeat 3

Each length is one trial of ``dualgrasp_fg.bench.campaign("speed")`` (bottle, default noise, 480 Hz, seed 0)
run by its trial function, :func:`dualgrasp_fg.bench.campaigns.speed_trial`: the recording is simulated and
saved, then each method's whole pipeline runs alone in a fresh process, which reports its wall time, the
estimator's own time, the iterations, its peak memory (``VmHWM``) and the final-pose error. The same as
``dualgrasp bench --campaign speed`` for those lengths, without Dask. Printed: one line per (length, method)
and the machine's ``uptime`` after each length (compare ratios within one run on a shared machine); with
``--jsonl``, every row appended to that file. With ``--repeat N`` the lengths are run N times in turn
(120, 600, 120, 600, ...: the machine's drift spread over all of them) and each method's median wall time per
length is printed last, with the ratios of the medians. Not a test: 600 s takes minutes and several GiB;
1200 s about twice that.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics

from dualgrasp_fg.bench import campaign
from dualgrasp_fg.bench.campaigns import speed_trial

KEYS = ("wall_s", "solver_seconds", "iterations", "converged", "peak_rss_mb", "final_position_error_m", "error")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--durations", type=float, nargs="+", default=[120.0, 600.0],
                    help="recording lengths [s]; a length the speed campaign lacks (e.g. 1200) is its 600 s "
                         "trial with that duration")
    ap.add_argument("--jsonl", help="append every row to this file")
    ap.add_argument("--repeat", type=int, default=1, help="run the lengths this many times in turn; medians last")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat must be at least 1, got {args.repeat}")
    trials = {float(t["duration"]): t for t in campaign("speed").trials}
    if any(d <= 0 for d in args.durations):
        ap.error(f"recording lengths must be positive, got {args.durations}")
    longest = trials[max(trials)]
    for d in args.durations:
        trials.setdefault(d, {**longest, "duration": d})
    walls: dict[tuple[float, str], list[float]] = {}
    for _ in range(args.repeat):
        for d in args.durations:
            for row in speed_trial(trials[d]):
                row = {k: v for k, v in row.items() if k != "launch_env"}
                print(f"{d:g} s {row['method']}: " + ", ".join(f"{k}={row.get(k)}" for k in KEYS), flush=True)
                if row.get("error") is None:
                    walls.setdefault((d, row["method"]), []).append(float(row["wall_s"]))
                if args.jsonl:
                    with open(args.jsonl, "a") as f:
                        f.write(json.dumps(row) + "\n")
            print(os.popen("uptime").read().strip(), flush=True)
    if args.repeat > 1:
        _print_medians(walls, args.durations)
    return 0


def _print_medians(walls: dict, durations: list[float]) -> None:
    """Each method's median wall time per length, its ratio to the first length's and to the baseline's."""
    med = {k: statistics.median(v) for k, v in walls.items()}
    first = durations[0]
    for (d, method), m in sorted(med.items()):
        parts = [f"median wall {m:.2f} s over {len(walls[(d, method)])} runs"]
        if (first, method) in med and d != first:
            parts.append(f"{m / med[(first, method)]:.2f}x its {first:g} s median")
        if method != "svd" and (d, "svd") in med:
            parts.append(f"{m / med[(d, 'svd')]:.2f}x the svd median")
        print(f"{d:g} s {method}: " + ", ".join(parts), flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
