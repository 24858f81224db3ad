"""The features (issue 7) on the real estimators' models: clustering ARI, GOBB containment, body-axis error.

    .venv/bin/python benchmarks/bench_features.py                                  # 6 objects, seeds 0-4, both methods
    .venv/bin/python benchmarks/bench_features.py --objects drill --seeds 0 1 --methods graph --diagnose
    .venv/bin/python benchmarks/bench_features.py --set colocation_m=0 --set merge_slabs=False \
        --set assign_partial=False --set axis_source=centers --set margin_sigma=0           # the paper's behaviour

For each object and seed: ``drivers.sim.simulate(object, seed, rate, noise="default")`` (10 grasps), then
``pipeline.reconstruct(rec, method, features=False)`` — the estimator's model, cached in ``--cache`` (a pickle
per recording and method under a digest of the estimating code, so that the features can be re-run with other
parameters without re-estimating) —
then ``features.extract_features(model, FeatureParams(**--set))`` and ``evaluate.evaluate``. Printed per
object and method: the mean and the worst ``clustering_ari`` and ``gobb_containment`` (true contact points)
over the seeds, and the mean / max angle between a body's axis and the true axis of the cylindrical part most
of its grasps hold (bodies of >= 3 grasps), plus the fraction of matched grasps that end up unclustered.
Also: "ARI seen", the same ARI over only the grasps that reached the features with at least one contact point
(a grasp whose nails were never seen has nothing to be clustered by); "assigned / wrong", how many grasps
the second pass (``FeatureParams.assign_partial``) placed and how many of them landed in a body whose other
grasps are mostly on another part; "slab bodies", how many bodies the plate rule
(``FeatureParams.merge_slabs``, step 3a) made, over all seeds; the number of bodies per seed, and the smallest
share of the matched grasps in the largest body (for the one-body objects: bottle, orange, book; the orange
and the book are one true part each, and an ARI against a single part is 1 when one body holds every matched
grasp and 0 for anything else, so its mean over the seeds is the share of seeds that come out whole), and the
mean approach spread (``features.approach_spread_deg``, RMS angle to the mean approach) of the bodies of >= 3
grasps by their majority part (the paper: consistent on the drill's handle, spread on its core).

``--diagnose`` prints, per recording, every matched grasp: its true part, the number of contact points it
reached the features with, whether it has a direction, and its body (``-`` unclustered; ``*`` marks a grasp
given its body by the second pass, with its rule), then the parts split across bodies and the bodies that join parts,
and the groups of grasps the plate rule joined.

Not a test: the cache makes a rerun cheap, the first run estimates 2 x 30 recordings (a few minutes).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
import pickle
import statistics
import sys
import time
from pathlib import Path

import numpy as np

_CODE_DIGEST: str | None = None


def _code_digest() -> str:
    """A digest of the sources the cached models depend on (the library but the features, plot and metrics,
    and the simulator), so that a cache never serves models made by other code."""
    global _CODE_DIGEST
    if _CODE_DIGEST is None:
        import hashlib

        import drivers.sim
        import dualgrasp_fg

        h = hashlib.sha256()
        for root in (Path(dualgrasp_fg.__file__).parent, Path(drivers.sim.__file__).parent):
            for f in sorted(root.rglob("*.py")):
                if f.name not in ("plot.py", "evaluate.py") and "features" not in f.relative_to(root).parts[:1]:
                    h.update(f.read_bytes())
        _CODE_DIGEST = h.hexdigest()[:12]
    return _CODE_DIGEST


def _model(obj: str, seed: int, rate: float, method: str, cache: Path):
    import drivers.sim as sim
    from dualgrasp_fg.pipeline import reconstruct

    rec = sim.simulate(obj, seed=seed, rate=rate, noise="default")
    path = cache / _code_digest() / f"{obj}-{seed}-{rate:g}-{method}.pkl"
    if path.exists():
        with open(path, "rb") as fh:
            return rec, pickle.load(fh)
    model = reconstruct(rec, method, features=False).model
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(model, fh)
    return rec, model


def _part_axes(rec, t0: int) -> dict[str, np.ndarray]:
    from drivers.sim import OBJECTS
    from drivers.sim.objects import Cylinder

    R0 = rec.truth.world_T_object[t0][:3, :3]
    return {p.part: R0 @ p.R[:, 2] for p in OBJECTS[rec.truth.object_name].primitives if isinstance(p, Cylinder)}


def _angle_deg(a, b) -> float:
    c = abs(float(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(min(1.0, c)))


def _one(rec, fm, diagnose: bool, label: str) -> dict:
    from dualgrasp_fg.evaluate import evaluate, match_grasps
    from dualgrasp_fg.features import atom_rows

    ev = evaluate(fm, rec)
    matches = match_grasps(fm, rec)
    part = {g.id: rec.truth.grasps[matches[g.id]].part for g in fm.grasps if g.id in matches}
    axes = _part_axes(rec, int(fm.frames[0]))
    errs = []
    for b in fm.bodies:
        ps = [part[i] for i in b.grasps if i in part]
        if len(b.grasps) < 3 or not ps or b.axis is None:
            continue
        major = max(sorted(set(ps)), key=ps.count)
        if major in axes:
            errs.append(_angle_deg(b.axis, axes[major]))
    unclustered = [g.id for g in fm.grasps if g.id in part and g.body is None]
    assigned = set(fm.meta.get("features_assigned", []))
    rules = dict((int(i), r) for i, r in fm.meta.get("features_assignment", []))
    # a grasp the second pass placed is wrong when its true part is not the majority of its body's grasps that
    # eq. 12 clustered (or, in a body the pass made, the part of its anchor)
    wrong = []
    for gid in assigned:
        g = fm.grasps[gid]
        members = fm.bodies[g.body].grasps
        others = [part[i] for i in members if i in part and i not in assigned]
        if not others:  # a body the pass made: its anchor (the fully observed grasp eq. 12 left alone)
            others = [part[i] for i in members if i in part and rules.get(i) == "anchor"]
        if rules.get(gid) == "anchor":
            continue
        if gid in part and (not others or max(sorted(set(others)), key=others.count) != part[gid]):
            wrong.append(gid)
    # ARI over the grasps that reached the features with at least one contact point
    from dualgrasp_fg.features import adjusted_rand_index, body_labels

    seen = [g.id for g in fm.grasps if g.id in part and len(atom_rows(g)) > 0]
    labels = dict(zip([g.id for g in fm.grasps], body_labels(fm)))
    ari_seen = adjusted_rand_index([labels[i] for i in seen], [part[i] for i in seen]) if len(seen) >= 2 else None
    sizes = sorted((len([i for i in b.grasps if i in part]) for b in fm.bodies), reverse=True)
    largest = sizes[0] / len(part) if sizes and part else 0.0
    if diagnose:
        print(f"  {label}: ARI {ev['clustering_ari']}, containment {ev['gobb_containment']}")
        for g in fm.grasps:
            if g.id not in part:
                print(f"    grasp {g.id:2d} ({g.hand_name}) unmatched")
                continue
            n = len(atom_rows(g))
            mark = (f"* ({rules.get(g.id, '?')}{', WRONG' if g.id in wrong else ''})" if g.id in assigned else "")
            print(f"    grasp {g.id:2d} ({g.hand_name:5s}) part {part[g.id]:8s} contacts {n} "
                  f"dir {'y' if g.direction is not None else 'n'} body {'-' if g.body is None else g.body}{mark}")
        by_part: dict[str, set] = {}
        by_body: dict[int, set] = {}
        for g in fm.grasps:
            if g.id in part and g.body is not None:
                by_part.setdefault(part[g.id], set()).add(g.body)
                by_body.setdefault(g.body, set()).add(part[g.id])
        print("    split parts:", {k: sorted(v) for k, v in by_part.items() if len(v) > 1},
              " merged bodies:", {k: sorted(v) for k, v in by_body.items() if len(v) > 1})
        for s in fm.meta.get("features_slabs", []):
            print(f"    slab body {s['body']}: joined {s['groups']} (thickness {s['thickness_m'] * 1000:.1f} mm, "
                  f"residual {s['max_residual_m'] * 1000:.1f} mm, angle {s['max_angle_deg']:.1f} deg)")
    # approach spread (features.approach_spread_deg) per true part, for the bodies of >= 3 grasps
    from dualgrasp_fg.features import approach_spread_deg

    spread = {}
    for bid, deg in approach_spread_deg(fm).items():
        ps = [part[i] for i in fm.bodies[bid].grasps if i in part]
        if len(fm.bodies[bid].grasps) >= 3 and ps:
            spread.setdefault(max(sorted(set(ps)), key=ps.count), []).append(deg)
    return {"ari": ev["clustering_ari"], "ari_seen": ari_seen, "approach_spread": spread, "containment": ev["gobb_containment"],
            "axis_errors": errs, "unclustered": len(unclustered), "matched": len(part), "bodies": len(fm.bodies),
            "assigned": len(assigned), "wrong": len(wrong), "largest_body": largest,
            "slabs": len(fm.meta.get("features_slabs", []))}


def _parse_set(items) -> dict:
    out = {}
    for s in items or []:
        k, _, v = s.partition("=")
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", nargs="+", default=["drill", "hammer", "phone", "bottle", "orange", "book"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--methods", nargs="+", default=["svd", "graph"])
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/dualgrasp-bench-features"))
    ap.add_argument("--set", action="append", metavar="K=V", help="a FeatureParams field (repeatable)")
    ap.add_argument("--diagnose", action="store_true")
    ap.add_argument("--json", action="store_true", help="also print every result as one JSON line")
    args = ap.parse_args(argv)

    from dualgrasp_fg.errors import EstimationError
    from dualgrasp_fg.features import FeatureParams, extract_features

    params = FeatureParams(**_parse_set(args.set))
    print(f"# FeatureParams: {dataclasses.asdict(params)}")
    print(f"# rate {args.rate:g} Hz, default noise, 10 grasps, seeds {args.seeds}")
    rows = []
    t_all = time.perf_counter()
    for method in args.methods:
        for obj in args.objects:
            res = []
            failed = []
            for seed in args.seeds:
                try:
                    rec, model = _model(obj, seed, args.rate, method, args.cache)
                except EstimationError as exc:  # e.g. the graph's weak-handover error: no model to extract from
                    failed.append(seed)
                    print(f"# {method} {obj} seed {seed}: no model: {str(exc)[:300]}")
                    continue
                fm = extract_features(model, params)
                r = _one(rec, fm, args.diagnose, f"{method} {obj} seed {seed}")
                res.append(r)
                if args.json:
                    print(json.dumps({"method": method, "object": obj, "seed": seed, **r}))
            by_seed = {k: r for k, r in zip([x for x in args.seeds if x not in failed], res)}
            aris = [r["ari"] for r in res if r["ari"] is not None]
            seen = [r["ari_seen"] for r in res if r["ari_seen"] is not None]
            conts = [r["containment"] for r in res if r["containment"] is not None]
            errs = [e for r in res for e in r["axis_errors"]]
            unc = sum(r["unclustered"] for r in res) / max(1, sum(r["matched"] for r in res))
            rows.append((method, obj,
                         f"{statistics.mean(aris):.3f} ({min(aris):.3f})" if aris else "-",
                         f"{statistics.mean(seen):.3f} ({min(seen):.3f})" if seen else "-",
                         f"{statistics.mean(conts):.3f} ({min(conts):.3f})" if conts else "-",
                         f"{statistics.mean(errs):.1f} / {max(errs):.1f} (n={len(errs)})" if errs else "-",
                         f"{unc:.2f}",
                         f"{sum(r['assigned'] for r in res)} / {sum(r['wrong'] for r in res)}",
                         str(sum(r["slabs"] for r in res)),
                         " ".join(str(by_seed[k]["bodies"]) if k in by_seed else "x" for k in args.seeds),
                         f"{min(r['largest_body'] for r in res):.2f}" if res else "-",
                         " ".join(str(k) for k in failed) or "-",
                         " ".join(f"{k} {statistics.mean(v):.0f}" for k, v in sorted(
                             {k: [d for r in res for d in r["approach_spread"].get(k, [])] for k in
                              {k for r in res for k in r["approach_spread"]}}.items()))))
    head = ("method", "object", "ARI mean (worst)", "ARI seen", "containment mean (worst)",
            "axis err deg mean / max", "unclustered", "assigned / wrong", "slab bodies",
            "bodies per seed (x: no model)",
            "largest body (min)",
            "seeds without a model", "approach spread deg (mean per part)")
    w = [max(len(str(r[i])) for r in rows + [head]) for i in range(len(head))]
    for r in [head] + rows:
        print("  ".join(str(c).ljust(w[i]) for i, c in enumerate(r)))
    print(f"# {time.perf_counter() - t_all:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
