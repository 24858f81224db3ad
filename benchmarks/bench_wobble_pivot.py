"""Where the shape of the graph's correlated covariance goes wrong: the pivot each grasp's wobble turns about.

    .venv/bin/python benchmarks/bench_wobble_pivot.py                       # 120 Hz, both profiles, 8 seeds
    .venv/bin/python benchmarks/bench_wobble_pivot.py --seeds 2100 2110 --json out.jsonl

For each recording (bottle, 10 grasps, the honesty campaign's trial at ``--rate``), the graph's final-pose
sandwich covariance linearised at the truth with the simulator's true error figures told
(:func:`dualgrasp_fg.bench.bound.graph_sandwich_at_truth`), against the graph's true covariance there
(:func:`~dualgrasp_fg.bench.bound.graph_true_covariance_at_truth`: the simulator's errors as they are, the
wobble about each grasp's true squeeze axis as a spline through OU knots). The sandwich is formed four ways,
which differ only in each grasp's pivot, the line its hand's wobble turns about:

- ``library``: the graph's own (``_common.pivots``: the thumb nail to the other contacting nails' mean, centred
  midway), as the library reports it;
- ``true``: the simulator's squeeze axis through its grasp centre;
- ``true_axis``: the simulator's axis through the library's centre;
- ``true_centre``: the library's axis through the simulator's centre.

Printed per profile and way: the medians over the trials of the smallest and largest generalised eigenvalue of
the sandwich against the true covariance (both 1 where the sandwich is right in every direction; below 1 it
claims more than the estimate holds) and of ``tr(S^-1 C) / 6`` (the mean NEES over 6 such a sandwich would give
if the estimate's error had the true covariance), and the pivots' errors (the library's axis against the true
one, degrees; its centre's distance from the true line, mm). Not a test: seconds per trial at 120 Hz.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _honesty_trials import parser
from _honesty_trials import rows as run_rows

from dualgrasp_fg.bench import bound
from dualgrasp_fg.bench.campaigns import simulate_trial
from dualgrasp_fg.pipeline import reconstruct

WAYS = ("library", "true", "true_axis", "true_centre")


def _against(C_true: np.ndarray, S: np.ndarray) -> tuple[float, float, float]:
    """``(smallest, largest generalised eigenvalue of S against C_true, tr(S^-1 C_true) / 6)``."""
    L = np.linalg.cholesky(C_true)
    M = np.linalg.solve(L, np.linalg.solve(L, S).T)
    ev = np.linalg.eigvalsh(0.5 * (M + M.T))
    return float(ev[0]), float(ev[-1]), float(np.trace(np.linalg.solve(S, C_true)) / 6.0)


def one(profile: str, rate: float, seed: int) -> dict:
    rec = simulate_trial(dict(object="bottle", grasps=10, rate=rate, noise=profile, seed=seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = reconstruct(rec, method="graph", features=False)
    at = bound._graph_at_truth(rec, r)
    prob = at[0]
    C_true, _ = bound.graph_true_covariance_at_truth(rec, r, at=at)
    G = len(r.timeline.grasps)
    u_lib, c_lib = prob.axis[:G].copy(), prob.centroid[:G].copy()
    u_true, c_true = bound.true_pivots(rec, r)
    pivots = {"library": None, "true": (u_true, c_true), "true_axis": (u_true, c_lib), "true_centre": (u_lib, c_true)}
    row: dict = dict(profile=profile, rate=rate, seed=seed)
    for way in WAYS:
        row[way] = _against(C_true, bound.graph_sandwich_at_truth(rec, r, at=at, pivots=pivots[way]))
    row["axis_error_deg"] = np.degrees(np.arccos(np.minimum(1.0, np.abs(np.sum(u_lib * u_true, axis=1))))).tolist()
    off = c_lib - c_true
    row["centre_off_line_mm"] = (1e3 * np.linalg.norm(off - np.sum(off * u_true, axis=1)[:, None] * u_true,
                                                      axis=1)).tolist()
    return row


def main(argv=None) -> int:
    a = parser(__doc__, (2000, 2008)).parse_args(argv)
    for profile in a.profiles:
        rows = run_rows(one, a, profile)
        print(f"{profile} {a.rate:g} Hz, seeds {a.seeds[0]}-{a.seeds[1] - 1} ({len(rows)} trials), medians:")
        for way in WAYS:
            v = np.median(np.array([r[way] for r in rows]), axis=0)
            print(f"  {way:12s} smallest {v[0]:.2f}  largest {v[1]:.2f}  tr(S^-1 C)/6 {v[2]:.2f}")
        ax = np.concatenate([r["axis_error_deg"] for r in rows])
        cm = np.concatenate([r["centre_off_line_mm"] for r in rows])
        print(f"  library pivot: axis {np.median(ax):.1f} deg off (max {ax.max():.1f}), centre {np.median(cm):.1f} mm "
              f"off the true line (max {cm.max():.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
