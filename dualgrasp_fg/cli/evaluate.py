"""``dualgrasp evaluate MODEL.json --truth REC.h5``: a model's metrics against simulated ground truth;
``--truth-markers REC``: against the object markers of a recording (real ground truth,
:mod:`dualgrasp_fg.evaluate_markers`)."""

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
        "its meta source); --any-truth scores against another one with a warning. --truth-markers REC instead "
        "scores the pose metrics against the markers fixed on the object in REC (named by the layout's [object] "
        "section; a model whose solve did not use them), with the reference's own noise.",
    )
    p.add_argument("model", metavar="MODEL.json")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--truth", metavar="REC.h5", help="the simulated recording, with its ground truth")
    which.add_argument("--truth-markers", metavar="REC",
                       help="a recording (any format) whose object carries markers: the object's motion from them is "
                       "the reference of the pose metrics")
    p.add_argument("--layout", metavar="LAYOUT.toml",
                   help="marker names for REC (its [object] section names the object's markers)")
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
    by_markers = args.truth_markers is not None
    truth_path = args.truth_markers if by_markers else args.truth
    option = "--truth-markers" if by_markers else "--truth"
    rec = read_recording(truth_path, args.layout)
    problem = provenance_problem(model, rec, truth_path)
    if problem is not None:
        if not args.any_truth:
            raise EvaluationError(f"{option} {truth_path}: {problem}; give the model's own recording, or pass "
                                  "--any-truth to score it anyway")
        print(f"dualgrasp evaluate: warning: {option} {truth_path}: {problem} (scored anyway: --any-truth)",
              file=sys.stderr)
    if by_markers:
        from ..evaluate_markers import evaluate_against_markers

        m = evaluate_against_markers(model, rec)
    else:
        m = evaluate(model, rec)
    if args.json:
        print(json.dumps(m))
        return 0
    print(f"{args.model} ({model.method}) against {'the object markers of ' if by_markers else ''}{truth_path}")
    print(metrics_table({model.method: m}))
    if by_markers:
        def mm(key: str) -> str:
            return "-" if m[key] is None else f"{1e3 * m[key]:.3f} mm"

        rot = m["truth_markers_reference_rotation_deg"]
        print(f"reference: {m['truth_markers']} object markers, fit residual RMS {mm('truth_markers_fit_rms_m')} "
              f"(noise {mm('truth_markers_sigma_m')} per axis), expected reference error "
              f"{mm('truth_markers_reference_position_m')} / {'-' if rot is None else f'{rot:.3f}'} deg; "
              f"{100 * m['truth_markers_frames_fraction']:.1f} % of the held frames, {m['truth_markers_rejected']} "
              f"sightings rejected as outliers, final pose at t={m['truth_markers_final_t']:.3f} s")
    return 0
