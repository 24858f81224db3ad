"""Every frame's covariance against the truth: the NEES of each held frame's pose with
``GraphParams().with_(frame_covariances=True, covariance=COVARIANCE[0])`` on the honesty campaign's recordings.

    .venv/bin/python benchmarks/bench_frame_covariances.py                          # 120 Hz, both profiles, 20 seeds
    .venv/bin/python benchmarks/bench_frame_covariances.py --rate 480 --seeds 2100 2110 --json out.jsonl

For each recording (bottle, 10 grasps, the honesty campaign's trial at ``--rate``; ``default`` and ``measured``),
the graph with nothing told and every frame's covariance asked for; each held frame's pose error (Pose3 tangent,
body frame, as ``evaluate``'s final-pose NEES) against its covariance, the gauge frame left out. Printed per
profile: the mean over trials of each trial's mean NEES over its frames, with the spread of those per-trial means
(6 for an honest covariance; a trial's frames share their errors, so its mean is far from a chi-square's of
6 N degrees of freedom), the pooled frames' 10 / 50 / 90 % points (a chi-square with 6 degrees of freedom:
2.20 / 5.35 / 10.64), and the final frame's NEES. With ``--against S`` each recording is reconstructed once more
with separators ``S`` seconds apart (``_graph_report.FRAME_SEPARATION_S``), and every frame's covariance compared
with that one: the generalised eigenvalues of each frame's covariance against the reference's (1 in every
direction where they agree), their 1st and 99th percentiles over the frames and the extremes. Run from a checkout
of an older commit (``DG_PATH``) it measures that commit's every-frame covariances the same way (without
``--against``).
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, os.environ.get("DG_PATH") or str(Path(__file__).resolve().parents[1]))
sys.path.insert(1, str(Path(__file__).resolve().parent))

from _honesty_trials import parser
from _honesty_trials import rows as run_rows
from scipy.stats import chi2

from dualgrasp_fg.bench.campaigns import simulate_trial
from dualgrasp_fg.estimate.graph import GraphParams
from dualgrasp_fg.geometry import se3_log
from dualgrasp_fg.pipeline import reconstruct


def frame_nees(model, rec) -> np.ndarray:
    """``[N - 1]``: ``e^T P^-1 e`` of every held frame but the gauge frame, ``e = Log(T_est^-1 T_true)`` with the
    truth in the model's object frame (world at its first held frame)."""
    fr = np.asarray(model.frames)
    W = np.asarray(rec.truth.world_T_object, float)
    T_true = W[fr] @ np.linalg.inv(W[fr[0]])
    T_est = np.asarray(model.world_T_object, float)
    e = se3_log(np.linalg.inv(T_est[1:]) @ T_true[1:])
    P = np.asarray(model.covariance, float)[1:]
    return np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])


AGAINST: list[float | None] = [None]
COVARIANCE = ["correlated"]


def _every_frame(rec):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return reconstruct(rec, method="graph", estimator_params=GraphParams().with_(frame_covariances=True, covariance=COVARIANCE[0]),
                           features=False).model


def eigen_ratios(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``[n, 6]``: the generalised eigenvalues of each ``P[k]`` against ``Q[k]``, ascending."""
    L = np.linalg.cholesky(Q)
    Li = np.linalg.inv(L)
    return np.linalg.eigvalsh(Li @ P @ np.swapaxes(Li, 1, 2))


def one(profile: str, rate: float, seed: int) -> dict:
    rec = simulate_trial(dict(object="bottle", grasps=10, rate=rate, noise=profile, seed=seed))
    model = _every_frame(rec)
    n = frame_nees(model, rec)
    q = np.percentile(n, [10, 50, 90])
    row = dict(profile=profile, rate=rate, seed=seed, frames=int(n.size), mean_nees=float(n.mean()),
               q10=float(q[0]), q50=float(q[1]), q90=float(q[2]), final_nees=float(n[-1]),
               covariance_s=float(model.solver.extra["timings"]["covariance"]))
    if AGAINST[0] is not None:
        from dualgrasp_fg.estimate import _graph_report as rep

        keep = rep.FRAME_SEPARATION_S
        rep.FRAME_SEPARATION_S = AGAINST[0]
        try:
            ref = _every_frame(rec)
        finally:
            rep.FRAME_SEPARATION_S = keep
        r = eigen_ratios(np.asarray(model.covariance)[1:], np.asarray(ref.covariance)[1:])
        row.update(against_s=AGAINST[0], ratio_p1=float(np.percentile(r[:, 0], 1)),
                   ratio_p99=float(np.percentile(r[:, -1], 99)), ratio_min=float(r[:, 0].min()),
                   ratio_max=float(r[:, -1].max()), ratio_median_dev=float(np.median(np.abs(r - 1.0))))
    return row


def main(argv=None) -> int:
    ap = parser(__doc__, (2100, 2120))
    ap.add_argument("--against", type=float, help="also compare with separators this many seconds apart")
    ap.add_argument("--covariance", default="correlated", choices=["correlated", "white"])
    a = ap.parse_args(argv)
    AGAINST[0] = a.against
    COVARIANCE[0] = a.covariance
    ref = chi2.ppf([0.1, 0.5, 0.9], 6)
    print(f"chi-square, 6 dof: 10/50/90 % points {ref[0]:.2f} / {ref[1]:.2f} / {ref[2]:.2f}")
    for profile in a.profiles:
        rows = run_rows(one, a, profile)
        m = np.array([r["mean_nees"] for r in rows])
        se = m.std(ddof=1) / np.sqrt(m.size) if m.size > 1 else np.nan
        qs = np.array([[r["q10"], r["q50"], r["q90"]] for r in rows])
        fin = np.array([r["final_nees"] for r in rows])
        print(f"{profile} {a.rate:g} Hz, seeds {a.seeds[0]}-{a.seeds[1] - 1} ({len(rows)} trials):")
        print(f"  per-trial mean NEES over the frames: mean {m.mean():.2f} (+- {1.96 * se:.2f}, 95 %), median "
              f"{np.median(m):.2f}, smallest {m.min():.2f}, largest {m.max():.2f}")
        print(f"  frames' 10/50/90 % points, median over trials: {np.median(qs[:, 0]):.2f} / "
              f"{np.median(qs[:, 1]):.2f} / {np.median(qs[:, 2]):.2f}; final frame's mean NEES {fin.mean():.2f}")
        print(f"  covariance step: median {np.median([r['covariance_s'] for r in rows]):.2f} s")
        if a.against is not None:
            p1, p99 = np.array([r["ratio_p1"] for r in rows]), np.array([r["ratio_p99"] for r in rows])
            print(f"  against separators {a.against:g} s apart: per trial 1st percentile {p1.min():.2f}-{p1.max():.2f}, "
                  f"99th {p99.min():.2f}-{p99.max():.2f}; extremes {min(r['ratio_min'] for r in rows):.2f} / "
                  f"{max(r['ratio_max'] for r in rows):.2f}; median |ratio - 1| "
                  f"{np.median([r['ratio_median_dev'] for r in rows]):.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
