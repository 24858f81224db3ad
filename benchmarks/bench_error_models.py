"""What the graph's estimate would gain by modelling the errors' correlations: the efficiency of
estimators that model part of the simulator's errors, against the Cramér–Rao bound.

    .venv/bin/python benchmarks/bench_error_models.py                          # 120 Hz, both profiles, 20 seeds
    .venv/bin/python benchmarks/bench_error_models.py --rates 480 --seeds 2000 2001 --json out.jsonl

For each honesty-campaign recording (bottle, 10 grasps, seeds from 2000; ``default`` and ``measured``), the
final-pose span of its SVD reconstruction and the bound's linear model of it (:func:`dualgrasp_fg.bench.bound.
bound_problem`: the truth's poses and diode sets unknown, the white part, each diode track's AR(1) slow part and
each grasp's wobble about its squeeze axis as the simulator made them). For four linear estimators, each the
generalised least squares of one model of the errors (:func:`~dualgrasp_fg.bench.bound.error_model_variant`,
:func:`~dualgrasp_fg.bench.bound.estimator_covariance`), the true covariance of the final pose under the
simulator's errors:

- ``white``: every sighting independent, weighted alike (the graph's estimate, without its motion prior and
  robust loss);
- ``slow``: each track's slow error modelled (AR(1) states), rigid grasps;
- ``wobble``: the wobble modelled (the simulator's own knots, axis and centre told), the slow error as white;
- ``full``: both — the bound itself;
- ``series``: every sighting independent, each point's sightings weighed as one series
  (:func:`dualgrasp_fg.estimate._graph_errors.series_weights` with the true white part, slow part and correlation
  time: the graph's ``NoiseParams.weights="series"``, without its motion prior and robust loss).

Printed per profile and rate: each estimator's RMS position and rotation std over the trials, over the bound's
RMS std (1.00 is efficient), and its mean whitened error ``tr(CRB^-1 C)`` (6 for the bound). Not a test: each
estimator costs about one bound (seconds per trial at 120 Hz, tens of seconds at 480 Hz).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dualgrasp_fg.bench import bound as bd
from dualgrasp_fg.bench.campaigns import simulate_trial
from dualgrasp_fg.estimate._graph_errors import series_weights
from dualgrasp_fg.pipeline import reconstruct

#: the estimators: name -> (models the slow error, models the wobble)
MODELS = {"white": (False, False), "slow": (True, False), "wobble": (False, True), "full": (True, True)}
#: every estimator reported: the models' and ``series`` (``white`` with each sighting's series weight)
ESTIMATORS = (*MODELS, "series")


def trial(seed: int, noise: str, rate: float) -> dict:
    """One recording's row: the bound's std and, per estimator, its std over the bound's and whitened error."""
    rec = simulate_trial(dict(object="bottle", grasps=10, rate=rate, noise=noise, seed=seed))
    model = reconstruct(rec, method="svd").model
    first, last = int(model.frames[0]), int(model.frames[-1])
    prob, info = bd.bound_problem(rec, first, last)
    crb = bd.crb_sparse(prob)
    A = bd.centroid_map(rec, first)                      # the pose's tangent -> the contact centroid's motion
    row = dict(seed=seed, noise=noise, rate=rate, sightings=info["sightings"], knots=info["knots"],
               crb_position_var=float(np.trace(A @ crb @ A.T)), crb_rotation_var=float(np.trace(crb[:3, :3])))
    for name in ESTIMATORS:
        t0 = time.perf_counter()
        slow, wobble = MODELS.get(name, (False, False))
        model = bd.error_model_variant(prob, slow=slow, wobble=wobble)
        if name == "series":
            model = series_model(prob, model, float(np.median(np.diff(rec.t))))
        C = bd.estimator_covariance(prob, model)
        row[name] = dict(position_var=float(np.trace(A @ C @ A.T)), rotation_var=float(np.trace(C[:3, :3])),
                         whitened=float(np.trace(np.linalg.solve(crb, C))), seconds=time.perf_counter() - t0)
    return row


def series_model(prob, white_model, dt: float):
    """``white_model`` (:func:`~dualgrasp_fg.bench.bound.error_model_variant` with neither part) with each sighting's
    std divided by the square root of its series weight: its least squares is the series-weighted one."""
    tau = -dt / np.log(prob.phi) if 0.0 < prob.phi < 1.0 else 1.0
    v = series_weights(prob.shape, prob.tick * dt, prob.white, prob.slow, tau)
    return dataclasses.replace(white_model, sigma_white=white_model.white_std() / np.sqrt(np.maximum(v, 1e-12)))


def summary(rows: list[dict]) -> str:
    out = ["| profile | rate | trials | estimator | RMS position std / bound's | RMS rotation std / bound's | "
           "mean tr(CRB^-1 C) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for noise in sorted({r["noise"] for r in rows}):
        for rate in sorted({r["rate"] for r in rows}):
            rs = [r for r in rows if r["noise"] == noise and r["rate"] == rate]
            if not rs:
                continue
            pb = sum(r["crb_position_var"] for r in rs)
            rb = sum(r["crb_rotation_var"] for r in rs)
            for name in ESTIMATORS:
                if name not in rs[0]:
                    continue
                p = np.sqrt(sum(r[name]["position_var"] for r in rs) / pb)
                q = np.sqrt(sum(r[name]["rotation_var"] for r in rs) / rb)
                w = np.mean([r[name]["whitened"] for r in rs])
                out.append(f"| `{noise}` | {rate:g} Hz | {len(rs)} | {name} | {p:.3f} | {q:.3f} | {w:.2f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(2000, 2020)))
    ap.add_argument("--profiles", nargs="+", default=["default", "measured"])
    ap.add_argument("--rates", type=float, nargs="+", default=[120.0])
    ap.add_argument("--json", type=Path, help="append every trial's row to this JSON-lines file")
    a = ap.parse_args(argv)
    rows = []
    for rate in a.rates:
        for seed in a.seeds:
            for noise in a.profiles:
                r = trial(seed, noise, rate)
                rows.append(r)
                print(f"seed {seed} {noise} {rate:g} Hz: " + ", ".join(
                    f"{m} {np.sqrt(r[m]['position_var'] / r['crb_position_var']):.3f} / "
                    f"{np.sqrt(r[m]['rotation_var'] / r['crb_rotation_var']):.3f}" for m in ESTIMATORS), flush=True)
                if a.json:
                    with a.json.open("a") as f:
                        f.write(json.dumps(r) + "\n")
    print(summary(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
