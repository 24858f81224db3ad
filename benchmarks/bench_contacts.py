"""Contact points (issue 18): the pad direction from the object's surface against the paper's rule.

    .venv/bin/python benchmarks/bench_contacts.py                       # both campaigns below, both rules
    .venv/bin/python benchmarks/bench_contacts.py --campaign noise-free --objects orange --seeds 0 1
    .venv/bin/python benchmarks/bench_contacts.py --json out.json        # every row, for the notes

Two campaigns, each on the same recordings for both rules (``ContactUncertainty.direction`` ``surface`` and
``paper``; the graph estimator, features on):

- ``noise-free``: ``drivers.sim.simulate(object, seed, rate, noise="noise-free")``, six objects x seeds 0-4:
  contact RMSE per object (target <= 0.5 mm on each).
- ``default``: the default noise profile, seeds 20-29 (not in 0-9): per object the median contact RMSE
  (target <= 1.5 mm), the contact NEES (3 dof: ``e^T P^-1 e`` of every matched contact with its covariance,
  mean over all of the object's contacts against the 95 % interval of that many honest trials), the smallest
  ``gobb_containment`` (target >= 0.95 on every seed) and the mean ``clustering_ari``.

``--variants`` picks the rules and their error models (``RULE[+RULE_ERROR]``, ``ContactUncertainty.direction``
and ``.rule_error``; default ``surface paper``, each with its default error model; e.g. ``paper+calibrated``
measures the paper rule's error on the recording by the surface fit, ``paper+fixed`` is the one fixed angular
uncertainty of earlier versions). Besides the NEES mean: its median and the share of contacts above the 3-dof
chi-square's 95 % point (7.81), which a heavy-tailed error raises while the mean stays honest.

Printed: one table per campaign; rates and grasps as given (default 60 Hz, 10 grasps). The recordings are
simulated once per (object, seed) and reconstructed once per rule; a recording the estimator refuses (e.g. a
weak handover) is listed under the table, with its error, and left out of it. Not a test: 2 x 90 reconstructions take
some minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim import simulate
from dualgrasp_fg import evaluate as ev
from dualgrasp_fg.errors import DualgraspError
from dualgrasp_fg.estimate.graph import GraphParams
from dualgrasp_fg.layout import FINGERS
from dualgrasp_fg.pipeline import reconstruct

OBJECTS = ("bottle", "orange", "book", "hammer", "drill", "phone")
CAMPAIGNS = {"noise-free": ("noise-free", tuple(range(5))), "default": ("default", tuple(range(20, 30)))}
RULES = ("surface", "paper")
ERROR_MODELS = ("fixed", "geometry", "calibrated")
VARIANTS = RULES + tuple(f"{r}+{e}" for r in RULES for e in ERROR_MODELS)
CHI2_3_95 = 7.814727903251178


def contact_nees(model, rec) -> list[float]:
    """``e^T P^-1 e`` of every matched contact that has a covariance (3 dof), in the model's object frame."""
    truth = rec.truth
    oTb = np.asarray(truth.world_T_object, float)[int(model.frames[0])]
    out = []
    for gid, j in ev.match_grasps(model, rec).items():
        g = model.grasps[gid]
        tg = truth.grasps[j]
        if g.contact_cov is None:
            continue
        true_obj = ev._apply(oTb, np.asarray(tg.contacts_object, float))
        for k, f in enumerate(FINGERS):
            if f not in g.fingers or not tg.fingers[k]:
                continue
            e = np.asarray(g.contacts[k]) - true_obj[k]
            P = np.asarray(g.contact_cov[k], float)
            if np.all(np.isfinite(e)) and np.all(np.isfinite(P)):
                out.append(float(e @ np.linalg.solve(P, e)))
    return out


def run_one(obj: str, seed: int, noise: str, rate: float, grasps: int | None,
            variants: tuple[str, ...] = RULES) -> list[dict]:
    rec = simulate(obj, seed=seed, rate=rate, noise=noise, grasps=grasps)
    rows = []
    for rule in variants:
        direction, _, error = rule.partition("+")
        gp = GraphParams().with_(contact_direction=direction, contact_rule_error=error or None)
        t0 = time.perf_counter()
        res = reconstruct(rec, "graph", estimator_params=gp)
        m = ev.evaluate(res.model, rec)
        nees = contact_nees(res.model, rec)
        rows.append(dict(object=obj, seed=seed, noise=noise, rule=rule, contact_rmse_m=m["contact_rmse_m"],
                         gobb_containment=m["gobb_containment"], clustering_ari=m["clustering_ari"],
                         nees=nees, seconds=time.perf_counter() - t0))
    return rows


def summary(rows: list[dict], campaign: str, variants: tuple[str, ...] = RULES) -> None:
    print(f"\n{campaign}: per object, every variant on the same recordings")
    print(f"{'object':8} {'rule':16} {'n':>3} {'median RMSE':>12} {'max RMSE':>9} {'contact NEES':>13} "
          f"{'95% interval':>14} {'NEES med':>9} {'>7.81':>6} {'min GOBB':>9} {'mean ARI':>9}")
    for obj in OBJECTS:
        for rule in variants:
            rs = [r for r in rows if r["object"] == obj and r["rule"] == rule]
            if not rs:
                continue
            e = np.array([r["contact_rmse_m"] for r in rs], float) * 1e3
            nees = np.concatenate([r["nees"] for r in rs]) if any(r["nees"] for r in rs) else np.zeros(0)
            lo, hi = ev.nees_interval(len(nees), dof=3) if len(nees) else (np.nan, np.nan)
            gobb = [r["gobb_containment"] for r in rs if r["gobb_containment"] is not None]
            ari = [r["clustering_ari"] for r in rs if r["clustering_ari"] is not None]
            med = np.median(nees) if len(nees) else np.nan
            tail = np.mean(nees > CHI2_3_95) if len(nees) else np.nan
            print(f"{obj:8} {rule:16} {len(rs):3d} {np.median(e):9.3f} mm {e.max():6.3f} mm "
                  f"{np.mean(nees) if len(nees) else np.nan:13.2f} {lo:6.2f}-{hi:<7.2f} {med:9.2f} {tail:6.3f} "
                  f"{min(gobb) if gobb else np.nan:9.3f} {np.mean(ari) if ari else np.nan:9.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", choices=(*CAMPAIGNS, "all"), default="all")
    ap.add_argument("--objects", nargs="+", default=list(OBJECTS), choices=OBJECTS)
    ap.add_argument("--seeds", nargs="+", type=int, help="override the campaign's seeds")
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--grasps", type=int, default=None)
    ap.add_argument("--variants", nargs="+", default=list(RULES), choices=VARIANTS,
                    help="pad-direction rules and their error models, RULE[+RULE_ERROR] (default: surface paper)")
    ap.add_argument("--json", type=Path, help="write every row here")
    a = ap.parse_args(argv)
    names = list(CAMPAIGNS) if a.campaign == "all" else [a.campaign]
    everything: list[dict] = []
    failed: list[dict] = []
    for name in names:
        noise, seeds = CAMPAIGNS[name]
        rows = []
        for obj in a.objects:
            for seed in a.seeds or seeds:
                try:
                    new = run_one(obj, seed, noise, a.rate, a.grasps, tuple(a.variants))
                except DualgraspError as e:     # e.g. a weak handover: listed, left out of the table
                    failed.append(dict(object=obj, seed=seed, noise=noise, error=str(e)))
                    print(f"{name} {obj} seed {seed}: FAILED: {str(e)[:160]}", flush=True)
                    continue
                rows += new
                print(f"{name} {obj} seed {seed}: " + ", ".join(
                    f"{r['rule']} {1e3 * r['contact_rmse_m']:.3f} mm" for r in new), flush=True)
        summary(rows, name, tuple(a.variants))
        for f in failed:
            print(f"not in the table: {f['object']} seed {f['seed']} ({f['error'][:100]})")
        everything += rows
    if a.json:
        a.json.write_text(json.dumps(everything + failed, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
