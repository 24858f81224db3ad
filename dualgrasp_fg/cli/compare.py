"""``dualgrasp compare REC [--methods svd,graph]``: several estimators on one recording, side by side."""

from __future__ import annotations

import argparse
import json
import sys

from ._common import add_quiet


def register(sub) -> None:
    p = sub.add_parser(
        "compare", help="run several methods on one recording and print their metrics side by side",
        description="Reconstruct REC with each method. With ground truth (a simulated recording) prints every "
        "metric side by side; without it, the solver statistics and the final object pose of each method.",
    )
    p.add_argument("recording", metavar="REC", help="recording (HDF5, C3D, TSV, CSV, XDF by extension)")
    p.add_argument("--methods", default="svd,graph", type=_methods_option,
                   help="comma-separated methods or variants: svd, graph, graph+drift, graph+white, graph+diodes "
                   "(default: svd,graph)")
    p.add_argument("--layout", metavar="LAYOUT.toml", help="marker/FSR names of the gloves")
    p.add_argument("--json", action="store_true", help="print one JSON object {method: metrics}")
    add_quiet(p)
    p.set_defaults(func=run)


def _methods_option(text: str) -> list[str]:
    """``--methods``' argparse type: an unknown method is a usage error (exit 2)."""
    from ..errors import DualgraspError

    try:
        return parse_methods(text)
    except DualgraspError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_methods(text: str) -> list[str]:
    from ..errors import DualgraspError
    from ..pipeline import METHODS, VARIANTS

    methods = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS and m not in VARIANTS]
    if not methods or bad:
        raise DualgraspError(f"--methods {text!r}: choose among {', '.join((*METHODS, *VARIANTS))} (comma-separated)")
    return methods


def compare(rec, methods, quiet: bool = True) -> dict:
    """``{method: (Reconstruction, metrics or None)}`` for every method on ``rec``."""
    from ..evaluate import evaluate
    from ..pipeline import method_and_params, reconstruct
    from ._common import progress

    out = {}
    for method in progress(methods, total=len(methods), desc="methods", quiet=quiet):
        base, params = method_and_params(method)
        r = reconstruct(rec, base, estimator_params=params)
        m = None
        if rec.truth is not None:
            m = evaluate(r.model, rec, timeline=r.timeline, calibration_offsets=r.offsets if r.calibration is not None else None, contacts=r.timeline.contacts)
        out[method] = (r, m)
    return out


def solver_table(results: dict) -> str:
    """Solver statistics and final pose of each method (for a recording without ground truth)."""
    import numpy as np

    from ..evaluate import rotation_angle_deg, text_table

    rows = [["", *results]]

    def row(label, f):
        rows.append([label, *(f(r) for r, _ in results.values())])

    row("grasps", lambda r: str(len(r.model.grasps)))
    row("held frames", lambda r: str(len(r.model.frames)))
    row("iterations", lambda r: str(r.model.solver.iterations))
    row("final error", lambda r: f"{r.model.solver.final_error:.4g}")
    row("converged", lambda r: "yes" if r.model.solver.converged else "no")
    row("solver time [s]", lambda r: f"{r.model.solver.seconds:.2f}")
    row("pipeline time [s]", lambda r: f"{float(r.model.meta.get('pipeline_seconds', np.nan)):.2f}")
    row("final position x,y,z [m]", lambda r: ",".join(f"{v:.4f}" for v in r.model.final_world_T_object[:3, 3]))
    row("final rotation angle [deg]",
        lambda r: f"{float(rotation_angle_deg(np.eye(3), r.model.final_world_T_object[:3, :3])):.2f}")
    row("contact points", lambda r: str(len(r.model.contact_cloud()[0])))
    row("bodies", lambda r: str(len(r.model.bodies)))
    text = text_table(rows)
    names = list(results)
    if len(names) >= 2:
        a, b = (results[n][0].model.final_world_T_object for n in names[:2])
        text += (f"\nfinal pose, {names[0]} against {names[1]}: {np.linalg.norm(a[:3, 3] - b[:3, 3]) * 1e3:.2f} mm, "
                 f"{float(rotation_angle_deg(a[:3, :3], b[:3, :3])):.3f} deg apart")
    return text


def run(args) -> int:
    from ..evaluate import metrics_table
    from ..readers import read_recording

    methods = parse_methods(args.methods) if isinstance(args.methods, str) else args.methods
    rec = read_recording(args.recording, args.layout)
    results = compare(rec, methods, quiet=args.quiet or not sys.stderr.isatty())
    if args.json:
        if rec.truth is not None:
            print(json.dumps({m: met for m, (_, met) in results.items()}))
        else:
            from ..model import jsonable

            print(json.dumps({m: jsonable(r.model.to_dict()["solver"]) for m, (r, _) in results.items()}))
        return 0
    if rec.truth is not None:
        print(f"{args.recording}: metrics against the ground truth")
        print(metrics_table({m: met for m, (_, met) in results.items()}))
    else:
        print(f"{args.recording}: no ground truth; solver statistics and final poses")
        print(solver_table(results))
    return 0
