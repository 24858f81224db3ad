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
  mean over all of the object's contacts against the 95 % interval of that many honest trials; and the mean over
  the recordings of each one's mean NEES with 1.96 standard errors over the recordings, since a recording's
  contacts share its pose error and are not independent trials), the smallest
  ``gobb_containment`` (target >= 0.95 on every seed) and the mean ``clustering_ari``.

``--variants`` picks the rules and their error models (``RULE[+RULE_ERROR]``, ``ContactUncertainty.direction``
and ``.rule_error``; default ``surface paper``, each with its default error model; e.g. ``paper+calibrated``
measures the paper rule's error on the recording by the surface fit, ``paper+fixed`` is the one fixed angular
uncertainty of earlier versions). Besides the NEES mean: its median and the share of contacts above the 3-dof
chi-square's 95 % point (7.81), which a heavy-tailed error raises while the mean stays honest.

``--bound`` adds, per recording, the Cramér–Rao bound of the nails at the contacts the contact RMSE is taken over
(``bench.bound.contact_bound`` over the model's span, at the true contacts the model matches: the square root of
the mean bound, a lower bound on the expected mean square contact error of an unbiased estimator told every
offset and pad direction; the graph's motion prior is outside it, and one recording can fall below it), and per
object its median beside the median contact RMSE, and the RMS error of the model's nails at the same contacts
against the true nails the bound is of (the part of the contact error before any pad rule). A recording whose
bound cannot be formed gets NaN.

``--rule-angles`` adds, per object, the paper rule's angle to the true pad direction (the true contact less the
true nail's mean over the grasp), apart for the contacts of a thumbless finger row
(``calibration.rule_across_row``: the rule cannot tell the direction there) and the others, with those contacts'
nail NEES (the nail's own error against its covariance) and contact NEES.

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
from dualgrasp_fg.bench.bound import BoundError, contact_bound
from dualgrasp_fg.calibration import offset_directions, rule_across_row
from dualgrasp_fg.errors import DualgraspError
from dualgrasp_fg.estimate.graph import GraphParams
from dualgrasp_fg.layout import FINGERS, NAIL
from dualgrasp_fg.pipeline import reconstruct

OBJECTS = ("bottle", "orange", "book", "hammer", "drill", "phone")
CAMPAIGNS = {"noise-free": ("noise-free", tuple(range(5))), "default": ("default", tuple(range(20, 30)))}
RULES = ("surface", "paper")
ERROR_MODELS = ("fixed", "geometry", "calibrated")
VARIANTS = RULES + tuple(f"{r}+{e}" for r in RULES for e in ERROR_MODELS)
CHI2_3_95 = 7.814727903251178


def contact_nees(model, rec) -> list[float]:
    """``e^T P^-1 e`` of every matched contact that has a covariance (3 dof), in the model's object frame."""
    oTb = np.asarray(rec.truth.world_T_object, float)[int(model.frames[0])]
    out = []
    for g, _, k, a, b in ev.matched_contacts(model, rec.truth, ev.match_grasps(model, rec), oTb):
        if g.contact_cov is None:
            continue
        e, P = np.asarray(a) - b, np.asarray(g.contact_cov[k], float)
        if np.all(np.isfinite(P)):
            out.append(float(e @ np.linalg.solve(P, e)))
    return out


def _true_nails(rec, tg, oTb: np.ndarray) -> np.ndarray:
    """``[5, 3]``: the true nails' mean over the true grasp ``tg``, in the model's object frame."""
    tr = rec.truth
    fr = np.arange(tg.start, tg.end)
    W = np.asarray(tr.world_T_hand, float)[fr, tg.hand]
    world = ev._apply(W[:, None], np.asarray(tr.hand_diodes, float)[fr, tg.hand][:, list(NAIL)])
    body = ev._apply(np.linalg.inv(np.asarray(tr.world_T_object, float)[fr])[:, None], world)
    return ev._apply(oTb, body.mean(axis=0))


def rule_angles(model, rec) -> list[dict]:
    """Per matched contact: whether it is a thumbless row's, the paper rule's angle [deg] to the true pad direction,
    the nail's NEES (3 dof, against the diode's covariance) and the contact's NEES."""
    oTb = np.asarray(rec.truth.world_T_object, float)[int(model.frames[0])]
    out = []
    for gid, j in ev.match_grasps(model, rec).items():
        g, tg = model.grasps[gid], rec.truth.grasps[j]
        nails = np.asarray(g.diodes_object, float)[:5]
        fm = np.array([f in g.fingers for f in FINGERS])
        u, (row, _) = offset_directions(nails, fm), rule_across_row(nails, fm)
        tc = ev._apply(oTb, np.asarray(tg.contacts_object, float))
        tn = _true_nails(rec, tg, oTb)
        for k in np.flatnonzero(fm & np.asarray(tg.fingers, bool) & np.all(np.isfinite(u), axis=1)):
            ut = (tc[k] - tn[k]) / np.linalg.norm(tc[k] - tn[k])
            en, Pn = nails[k] - tn[k], np.asarray(g.diodes_cov[NAIL[k]], float) if g.diodes_cov is not None else None
            ec, Pc = np.asarray(g.contacts[k]) - tc[k], np.asarray(g.contact_cov[k]) if g.contact_cov is not None else None
            out.append(dict(grasp=gid, finger=FINGERS[k], thumbless_row=bool(row[k]),
                            angle_deg=float(np.degrees(np.arccos(np.clip(u[k] @ ut, -1, 1)))),
                            nail_nees=float(en @ np.linalg.solve(Pn, en)) if Pn is not None and np.all(np.isfinite(Pn)) else None,
                            nees=float(ec @ np.linalg.solve(Pc, ec)) if Pc is not None and np.all(np.isfinite(Pc)) else None))
    return out


def angle_summary(rows: list[dict]) -> None:
    """The paper rule's angles to the truth per object: thumbless rows apart from the rest (``--rule-angles``)."""
    print("\nthe paper rule's angle to the true pad direction [deg] (median / 90th percentile / max, n contacts)")
    for obj in OBJECTS:
        cs = [c for r in rows if r["object"] == obj and r["rule"] == rows[0]["rule"] for c in r.get("contacts", [])]
        for name, sel in (("with the thumb", [c for c in cs if not c["thumbless_row"]]),
                          ("thumbless row", [c for c in cs if c["thumbless_row"]])):
            if not sel:
                continue
            a = np.array([c["angle_deg"] for c in sel])
            nn = [c["nail_nees"] for c in sel if c["nail_nees"] is not None]
            cn = [c["nees"] for c in sel if c["nees"] is not None]
            print(f"{obj:8} {name:15} {np.median(a):6.1f} / {np.percentile(a, 90):6.1f} / {a.max():6.1f} "
                  f"(n={a.size}); nail NEES mean {np.mean(nn) if nn else np.nan:.2f}, contact NEES mean "
                  f"{np.mean(cn) if cn else np.nan:.2f} ({rows[0]['rule']})")


def run_one(obj: str, seed: int, noise: str, rate: float, grasps: int | None,
            variants: tuple[str, ...] = RULES, angles: bool = False, bound: bool = False) -> list[dict]:
    rec = simulate(obj, seed=seed, rate=rate, noise=noise, grasps=grasps)
    rows = []
    bounds: dict = {}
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
        if angles:
            rows[-1]["contacts"] = rule_angles(res.model, rec)
        if bound:                      # the variants that solved the same frames share one bound
            span = (int(res.model.frames[0]), int(res.model.frames[-1]))
            if span not in bounds:
                try:
                    bounds[span] = contact_bound(rec, *span)
                except BoundError as e:
                    print(f"{obj} seed {seed}: no contact bound ({str(e)[:120]})", flush=True)
                    bounds[span] = None
            rows[-1]["bound_rmse_m"] = matched_bound(res.model, rec, bounds[span])
            rows[-1]["nail_rmse_m"] = matched_nail_rmse(res.model, rec)
    return rows


def _matched_contacts(model, rec):
    """``(model grasp, true grasp index, finger index)`` of every contact ``evaluate``'s ``contact_rmse_m`` is
    taken over (:func:`dualgrasp_fg.evaluate.matched_contacts`)."""
    oTb = np.asarray(rec.truth.world_T_object, float)[int(model.frames[0])]
    for g, j, k, _, _ in ev.matched_contacts(model, rec.truth, ev.match_grasps(model, rec), oTb):
        yield g, j, k


def matched_nail_rmse(model, rec) -> float:
    """The RMS error of the model's nails at its matched contacts against the true nail points the contact bound
    is of (``TrueGrasp.diodes_object``, the nail where the grasp's wobble is zero), in the model's object frame:
    what the bound compares with before any pad rule."""
    oTb = np.asarray(rec.truth.world_T_object, float)[int(model.frames[0])]
    d2 = [float(np.sum((np.asarray(g.diodes_object, float)[NAIL[k]]
                        - ev._apply(oTb, np.asarray(rec.truth.grasps[j].diodes_object, float)[NAIL[k]])) ** 2))
          for g, j, k in _matched_contacts(model, rec)]
    return float(np.sqrt(np.mean(d2))) if d2 else float("nan")


def matched_bound(model, rec, b) -> float:
    """The contact bound ``b`` (:func:`dualgrasp_fg.bench.bound.contact_bound`) over the contacts
    ``evaluate``'s ``contact_rmse_m`` is taken over (:func:`_matched_contacts`): ``sqrt(mean trace)``; NaN without
    a bound or such a contact."""
    if b is None:
        return float("nan")
    at = {(int(k), int(f)): c for k, f, c in zip(b.grasps, b.fingers, b.covariance)}
    tr = [float(np.trace(at[(j, k)])) for _, j, k in _matched_contacts(model, rec) if (j, k) in at]
    return float(np.sqrt(np.mean(tr))) if tr else float("nan")


def summary(rows: list[dict], campaign: str, variants: tuple[str, ...] = RULES) -> None:
    print(f"\n{campaign}: per object, every variant on the same recordings")
    print(f"{'object':8} {'rule':16} {'n':>3} {'median RMSE':>12} {'max RMSE':>9} {'contact NEES':>13} "
          f"{'95% interval':>14} {'per recording (95%)':>20} {'NEES med':>9} {'>7.81':>6} {'min GOBB':>9} {'mean ARI':>9}"
          + (f" {'median bound':>13} {'max bound':>10} {'nail RMSE':>10}" if any("bound_rmse_m" in r for r in rows)
             else ""))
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
            rm, rlo, rhi = recording_interval(rs)
            print(f"{obj:8} {rule:16} {len(rs):3d} {np.median(e):9.3f} mm {e.max():6.3f} mm "
                  f"{np.mean(nees) if len(nees) else np.nan:13.2f} {lo:6.2f}-{hi:<7.2f} "
                  f"{rm:6.2f} ({rlo:5.2f}-{rhi:<5.2f}) {med:9.2f} {tail:6.3f} "
                  f"{min(gobb) if gobb else np.nan:9.3f} {np.mean(ari) if ari else np.nan:9.3f}"
                  + _bound_cells(rs))


def recording_interval(rs: list[dict]) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean over recordings of each recording's mean contact NEES, with 1.96 standard
    errors of it over the recordings (NaN with fewer than two). A recording's contacts share its pose chain's
    error, so they are not independent trials: the interval of that many honest contacts is far narrower than
    the spread an honest covariance shows from one recording to the next."""
    m = np.array([np.mean(r["nees"]) for r in rs if r["nees"]], float)
    if m.size < 2:
        return (float(m.mean()) if m.size else np.nan), np.nan, np.nan
    se = 1.96 * m.std(ddof=1) / np.sqrt(m.size)
    return float(m.mean()), float(m.mean() - se), float(m.mean() + se)


def _bound_cells(rs: list[dict]) -> str:
    """The median and largest per-recording contact bound and the median nail RMSE [mm] of ``rs`` (``--bound``),
    or nothing."""
    b = np.array([r["bound_rmse_m"] for r in rs if "bound_rmse_m" in r], float) * 1e3
    n = np.array([r["nail_rmse_m"] for r in rs if "nail_rmse_m" in r], float) * 1e3
    b, n = b[np.isfinite(b)], n[np.isfinite(n)]
    return f" {np.median(b):10.3f} mm {b.max():7.3f} mm {np.median(n):7.3f} mm" if b.size else ""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", choices=(*CAMPAIGNS, "all"), default="all")
    ap.add_argument("--objects", nargs="+", default=list(OBJECTS), choices=OBJECTS)
    ap.add_argument("--seeds", nargs="+", type=int, help="override the campaign's seeds")
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--grasps", type=int, default=None)
    ap.add_argument("--variants", nargs="+", default=list(RULES), choices=VARIANTS,
                    help="pad-direction rules and their error models, RULE[+RULE_ERROR] (default: surface paper)")
    ap.add_argument("--rule-angles", action="store_true",
                    help="also the paper rule's angles to the true pad directions, thumbless finger rows apart")
    ap.add_argument("--bound", action="store_true",
                    help="also the Cramér–Rao bound of the nails at the matched contacts per recording "
                         "(bench.bound.contact_bound; a lower bound on the expected mean square error of an "
                         "unbiased estimator told the offsets and pad directions)")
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
                    new = run_one(obj, seed, noise, a.rate, a.grasps, tuple(a.variants), a.rule_angles, a.bound)
                except DualgraspError as e:     # e.g. a weak handover: listed, left out of the table
                    failed.append(dict(object=obj, seed=seed, noise=noise, error=str(e)))
                    print(f"{name} {obj} seed {seed}: FAILED: {str(e)[:160]}", flush=True)
                    continue
                rows += new
                print(f"{name} {obj} seed {seed}: " + ", ".join(
                    f"{r['rule']} {1e3 * r['contact_rmse_m']:.3f} mm" for r in new)
                    + (f"; bound {1e3 * new[0]['bound_rmse_m']:.3f} mm" if a.bound and new else ""), flush=True)
        summary(rows, name, tuple(a.variants))
        if a.rule_angles and rows:
            angle_summary(rows)
        for f in failed:
            print(f"not in the table: {f['object']} seed {f['seed']} ({f['error'][:100]})")
        everything += rows
    if a.json:
        a.json.write_text(json.dumps(everything + failed, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
