"""``dualgrasp evaluate MODEL.json --truth REC.h5``: a model's metrics against simulated ground truth."""

from __future__ import annotations

import json
import sys

from ._common import add_quiet


def register(sub) -> None:
    p = sub.add_parser(
        "evaluate", help="metrics of a model against a simulated recording's ground truth",
        description="Compare MODEL.json with the ground truth of the simulated recording it was made from "
        "(the truth re-expressed in the model's object frame, the world frame at its first held frame). "
        "Prints a table, or one JSON object with --json (the keys of the CONTRACT; null where a metric "
        "does not apply). The front-end metrics come from the model file (its grasps' frame ranges, the "
        "calibration offsets it used) and, for contact F1, the front end's default contact detection on REC. "
        "REC must be the model's own recording (by content fingerprint where the model stores one, else by "
        "its meta source); --any-truth scores against another one with a warning.",
    )
    p.add_argument("model", metavar="MODEL.json")
    p.add_argument("--truth", required=True, metavar="REC.h5", help="the simulated recording, with its ground truth")
    p.add_argument("--any-truth", action="store_true",
                   help="score against REC even if it is not the recording the model was made from (a warning)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    add_quiet(p)
    p.set_defaults(func=run)


def provenance_problem(model, rec, truth_path: str) -> str | None:
    """Why ``rec`` (read from ``truth_path``) is not the recording ``model`` was made from; None if it is
    (or if the model records nothing to tell).

    The content fingerprint (``meta["recording_fingerprint"]``, written by ``reconstruct``) decides where the
    model has one; otherwise the model's ``meta["source"]`` must be the truth file (same resolved file) or the
    source stored inside it (``meta["origin"]``, e.g. ``sim:drill:seed4``).
    """
    from .._output import same_file
    from ..io import recording_fingerprint

    fp = model.meta.get("recording_fingerprint")
    if fp:
        got = recording_fingerprint(rec)
        return None if got == fp else f"its data (fingerprint {got}) are not the model's recording (fingerprint {fp})"
    source = str(model.meta.get("source") or "")
    if not source:
        return None
    known = {str(rec.meta.get("source", "")), str(rec.meta.get("origin", ""))}
    if source in known or same_file(source, truth_path):
        return None
    return f"the model was made from {source!r}, not from this recording ({', '.join(sorted(k for k in known if k))})"


def run(args) -> int:
    from ..errors import EvaluationError
    from ..evaluate import evaluate, metrics_table
    from ..model import load_model
    from ..readers import read_recording

    model = load_model(args.model)
    rec = read_recording(args.truth)
    problem = provenance_problem(model, rec, args.truth)
    if problem is not None:
        if not args.any_truth:
            raise EvaluationError(f"--truth {args.truth}: {problem}; give the model's own recording, or pass "
                                  "--any-truth to score it anyway")
        print(f"dualgrasp evaluate: warning: --truth {args.truth}: {problem} (scored anyway: --any-truth)",
              file=sys.stderr)
    m = evaluate(model, rec)
    if args.json:
        print(json.dumps(m))
    else:
        print(f"{args.model} ({model.method}) against {args.truth}")
        print(metrics_table({model.method: m}))
    return 0
