"""``dualgrasp evaluate MODEL.json --truth REC.h5``: a model's metrics against simulated ground truth."""

from __future__ import annotations

import json

from ._common import add_quiet


def register(sub) -> None:
    p = sub.add_parser(
        "evaluate", help="metrics of a model against a simulated recording's ground truth",
        description="Compare MODEL.json with the ground truth of the simulated recording it was made from "
        "(the truth re-expressed in the model's object frame, the world frame at its first held frame). "
        "Prints a table, or one JSON object with --json (the keys of the CONTRACT; null where a metric "
        "does not apply). The front-end metrics come from the model file (its grasps' frame ranges, the "
        "calibration offsets it used) and, for contact F1, the front end's default contact detection on REC.",
    )
    p.add_argument("model", metavar="MODEL.json")
    p.add_argument("--truth", required=True, metavar="REC.h5", help="the simulated recording, with its ground truth")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    add_quiet(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluate import evaluate, metrics_table
    from ..model import load_model
    from ..readers import read_recording

    model = load_model(args.model)
    rec = read_recording(args.truth)
    m = evaluate(model, rec)
    if args.json:
        print(json.dumps(m))
    else:
        print(f"{args.model} ({model.method}) against {args.truth}")
        print(metrics_table({model.method: m}))
    return 0
