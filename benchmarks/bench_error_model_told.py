"""How much of the graph's over- or under-confidence is its own estimate of the errors: the final-pose NEES with
the error model measured from each recording (the default) against the same solve told the simulator's true
figures, trial by trial.

    .venv/bin/python benchmarks/bench_error_model_told.py                        # 120 Hz, both profiles, 25 seeds
    .venv/bin/python benchmarks/bench_error_model_told.py --rate 480 --seeds 2150 2160 --json out.jsonl

For each recording (bottle, 10 grasps, the honesty campaign's trial at ``--rate``; ``default`` and ``measured``),
the graph twice: with nothing told, and with ``NoiseParams(errors=ErrorModel(...))`` set to the profile's diode
figures and its wobble (``hand_drift`` over the back of the hand's lever, ``hand_drift_tau``). The
told solve also weighs its series by the told figures, so its estimate can differ a little. Printed per profile:
the mean and median NEES of each (6 for an honest covariance; the 95 % interval of the mean of ``n`` honest
trials beside it), and the measured wobble's median and 10-90 % range against the truth. Not a test: two
reconstructions per trial, seconds each at 120 Hz.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _honesty_trials import parser
from _honesty_trials import rows as run_rows

from dualgrasp_fg.bench.bound import _simulation, told_error_model
from dualgrasp_fg.bench.campaigns import simulate_trial
from dualgrasp_fg.estimate.graph import ErrorModel, GraphParams, NoiseParams
from dualgrasp_fg.evaluate import evaluate, nees_interval
from dualgrasp_fg.pipeline import reconstruct


def true_error_model(rec) -> ErrorModel:
    """The recording's simulator figures, the wobble as the angle its ``hand_drift`` makes at the back-of-hand
    lever (:func:`dualgrasp_fg.bench.bound.told_error_model`)."""
    p, plan = _simulation(rec)
    return told_error_model(p["noise"], plan)


def one(profile: str, rate: float, seed: int) -> dict:
    rec = simulate_trial(dict(object="bottle", grasps=10, rate=rate, noise=profile, seed=seed))
    row: dict = dict(profile=profile, rate=rate, seed=seed)
    told = GraphParams(noise=NoiseParams(errors=true_error_model(rec)))
    row["true_wobble_rad"] = told.noise.errors.wobble
    for name, gp in (("measured", GraphParams()), ("told", told)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = reconstruct(rec, method="graph", estimator_params=gp, features=False)
        m = evaluate(r.model, rec, timeline=r.timeline)
        row[f"{name}_nees"] = m["final_pose_nees"]
        row[f"{name}_position_error_m"] = m["final_position_error_m"]
        row[f"{name}_wobble_rad"] = r.model.meta["error_model"]["wobble_rad"]
    return row


def main(argv=None) -> int:
    a = parser(__doc__, (2150, 2175)).parse_args(argv)
    for profile in a.profiles:
        rows = run_rows(one, a, profile)
        lo, hi = nees_interval(len(rows))
        truth = float(np.median([r["true_wobble_rad"] for r in rows]))
        w = np.array([r["measured_wobble_rad"] for r in rows]) * 1e3
        print(f"{profile} {a.rate:g} Hz, seeds {a.seeds[0]}-{a.seeds[1] - 1} ({len(rows)} trials; honest mean "
              f"{lo:.2f}-{hi:.2f}):")
        for name in ("measured", "told"):
            n = np.array([r[f"{name}_nees"] for r in rows])
            print(f"  {name:8s} mean NEES {n.mean():6.2f}  median {np.median(n):5.2f}  worst {n.max():6.1f}")
        print(f"  measured wobble median {np.median(w):.1f} mrad (10-90 %: {np.percentile(w, 10):.1f}-"
              f"{np.percentile(w, 90):.1f}), truth {truth * 1e3:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
