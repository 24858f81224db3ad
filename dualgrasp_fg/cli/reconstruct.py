"""``dualgrasp reconstruct REC --method {svd,graph} --out MODEL.json``: the whole pipeline on one recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ._common import FIGURE_EXTS, JSON_EXTS, add_force, add_quiet, outputs


def table_plane(text: str):
    """``"A,B,C,D"`` -> a normalised plane ``[4]`` (argparse type: a bad value is a usage error, exit 2)."""
    import numpy as np

    from ..errors import RecordingError
    from ..recording import normalise_plane

    parts = [p.strip() for p in text.split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not four numbers A,B,C,D (the table plane A x + B y + C z + D = 0, metres)"
        ) from None
    if len(values) != 4 or not np.all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(
            f"{text!r} must be four finite numbers A,B,C,D (the table plane A x + B y + C z + D = 0, metres), "
            f"got {len(values)}"
        )
    try:
        return normalise_plane(values, "--table-plane")
    except RecordingError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def register(sub) -> None:
    from ..pipeline import METHODS

    p = sub.add_parser(
        "reconstruct", help="the whole pipeline on one recording: condition, timeline, calibration, estimate, features",
        description="Reconstruct the object of one demonstration and write MODEL.json (format dualgrasp-model, "
        "version 1; positions in the object frame, the world frame at the first held frame). The recording's "
        "format is chosen by its extension (.h5, .c3d, .tsv, .csv, .xdf).",
    )
    p.add_argument("recording", metavar="REC", help="the recording to reconstruct")
    p.add_argument("--method", choices=METHODS, required=True,
                   help="svd: the paper's method (Section III); graph: the joint factor-graph smoothing solve")
    p.add_argument("--out", required=True, metavar="MODEL.json", help="where to write the model")
    p.add_argument("--layout", metavar="LAYOUT.toml", help="marker/FSR names of the gloves (default names otherwise)")
    p.add_argument("--calibration", metavar="CALIB_REC",
                   help="a table-touch calibration recording (its own calibration session, or the whole recording "
                   "as one); default: the session stored in REC, else the default offsets")
    p.add_argument("--table-plane", type=table_plane, metavar="A,B,C,D",
                   help="the table plane A x + B y + C z + D = 0 of the calibration (metres, world frame)")
    p.add_argument("--figure", metavar="FILE.png", help="also write a Fig. 8-like figure of the model")
    p.add_argument("--no-condition", action="store_true",
                   help="use the raw diode tracks (no outlier gating or gap filling)")
    p.add_argument("--drift", action="store_true",
                   help="graph only: model the hand's wobble inside a grasp (GraphParams.drift; off by default)")
    p.add_argument("--weak-handover", choices=("error", "longest", "bridge"), default=None,
                   help="graph only: what to do with a handover in which no frame shows three diodes of both hands, "
                        "when the motion prior would have to bridge more than 0.1 s (GraphParams.on_weak_handover): "
                        "stop with an error (default), solve the longest soundly linked run of grasps, or let the "
                        "motion prior bridge it")
    p.add_argument("--contact-direction", choices=("surface", "paper"), default=None,
                   help="graph only: where each pad's direction comes from (ContactUncertainty.direction): the "
                        "object's surface as every grasp's nails sample it (default), or the paper's rule from the "
                        "grasp's own geometry (what the svd method uses)")
    p.add_argument("--no-object-markers", action="store_true",
                   help="leave the markers fixed on the object out of the solve (NoiseParams.object_markers, "
                        "SVDParams.object_markers) and out of a kinematic timeline (KinematicParams.object_markers), "
                        "e.g. to score the model against them")
    # the grasp timeline's source (issue 17)
    p.add_argument("--timeline", choices=("fsr", "file", "kinematic"), default=None,
                   help="where the grasps come from: fsr (the FSR channels; the default where REC has them), "
                        "file (--grasps GRASPS.csv; implied by --grasps) or kinematic (the diodes alone: a holding "
                        "hand keeps its shape and carries the object, both hands move as one in a handover; the "
                        "default where REC has no FSR channels)"),
    p.add_argument("--grasps", metavar="GRASPS.csv",
                   help="a grasps file: CSV with the header hand,start_s,end_s,fingers (docs/formats.md)")
    add_force(p, "MODEL.json and the figure")
    add_quiet(p)
    p.set_defaults(func=run, check=lambda a: check(p, a))


def check(p: argparse.ArgumentParser, args) -> None:
    """Options that go together and the outputs, before anything is read (a refusal exits 2)."""
    if args.method != "graph" and (args.drift or args.weak_handover is not None or args.contact_direction):
        flags = " ".join(([] if not args.drift else ["--drift"])
                         + ([] if args.weak_handover is None else [f"--weak-handover {args.weak_handover}"])
                         + ([] if args.contact_direction is None else [f"--contact-direction {args.contact_direction}"]))
        p.error(f"{flags} {'is a parameter' if ' --' not in flags else 'are parameters'} of the graph method, "
                f"not of {args.method}; use --method graph {flags}")
    usage = _timeline_usage(args)
    if usage:
        p.error(usage)
    outputs(p, args, [("out", JSON_EXTS), ("figure", FIGURE_EXTS)],
            [args.recording, args.calibration, args.layout, args.grasps])


def _timeline_usage(args) -> str | None:
    """Why ``--timeline``/``--grasps`` do not go together (a usage error), or None."""
    if args.timeline == "file" and not args.grasps:
        return "--timeline file needs --grasps GRASPS.csv (the file to take the grasps from)"
    if args.timeline in ("fsr", "kinematic") and args.grasps:
        return (f"--grasps is the timeline of --timeline file; leave out --timeline {args.timeline} (or --grasps)")
    return None


def _timeline_source(args, rec) -> str:
    """``"fsr"``, ``"file"`` or ``"kinematic"``: as asked, else the file with --grasps, else the FSR channels where
    REC has them, else the diodes alone (with a note on stderr)."""
    from ..errors import DualgraspError

    if args.timeline == "fsr" and rec.fsr is None:
        raise DualgraspError(f"{args.recording}: has no FSR channels to find the grasps from; pass --timeline "
                             "kinematic (the diodes alone) or --timeline file --grasps GRASPS.csv (CSV hand,start_s,"
                             "end_s,fingers; docs/formats.md)")
    if args.timeline is not None:
        return args.timeline
    if args.grasps:
        return "file"
    if rec.fsr is not None:
        return "fsr"
    if not args.quiet:
        print(f"note: {args.recording} has no FSR channels: the grasps are found from the markers' motion "
              "(--timeline kinematic; give them with --grasps GRASPS.csv instead)", file=sys.stderr)
    return "kinematic"


def _calibration_session(path: str, layout: str | None):
    from ..readers import read_recording
    from ..recording import CalibrationSession

    cal = read_recording(path, layout)
    if cal.calibration is not None:
        return cal.calibration
    return CalibrationSession(t=cal.t, diodes=cal.diodes, fsr=cal.fsr, plane=None)


def run(args) -> int:
    from ..errors import DualgraspError
    from ..model import save_model
    from ..readers import read_recording

    out = Path(args.out)
    est_params: Any = None
    graph_fields: dict[str, Any] = {}
    if args.drift:
        graph_fields["drift"] = True
    if args.weak_handover is not None:
        graph_fields["on_weak_handover"] = args.weak_handover
    if args.contact_direction is not None:
        graph_fields["contact_direction"] = args.contact_direction
    if args.no_object_markers and args.method == "graph":
        graph_fields["object_markers"] = False
    elif args.no_object_markers:
        from ..estimate.svd import SVDParams

        est_params = SVDParams(object_markers=False)
    if graph_fields:
        from ..estimate.graph import GraphParams

        est_params = GraphParams().with_(**graph_fields)
    rec = read_recording(args.recording, args.layout)
    args.timeline = _timeline_source(args, rec)
    session = _calibration_session(args.calibration, args.layout) if args.calibration else None
    if args.table_plane is not None and session is None and rec.calibration is None:
        raise DualgraspError(
            f"--table-plane was given but {args.recording} has no calibration session; give the table-touch "
            "recording with --calibration CALIB_REC (or leave out --table-plane to use the default offsets)"
        )
    if not args.quiet:
        print(f"reconstructing {args.recording} ({rec.n_frames} frames, {rec.duration:.1f} s) with {args.method} ...",
              file=sys.stderr)
    result = _reconstruct_with_progress(args, rec, session, est_params)
    save_model(_with_timeline(with_fingerprint(result.model, rec), args.timeline, result.timeline), out)
    if args.figure:
        from ..plot import plot_model

        plot_model(result.model, args.figure)
    if not args.quiet:
        print("\n".join(_summary_lines(args, out, result)))
    return 0


def with_fingerprint(model, rec):
    """``model`` with ``meta["recording_fingerprint"]`` of the recording it was made from (for ``evaluate``)."""
    import dataclasses

    from ..io import recording_fingerprint

    return dataclasses.replace(model, meta={**dict(model.meta), "recording_fingerprint": recording_fingerprint(rec)})


def _with_timeline(model, source: str, timeline):
    """``model``; from a kinematic timeline, with ``meta["timeline"]`` saying so and each grasp's confidence."""
    import dataclasses

    if source != "kinematic":
        return model
    conf = [g.confidence for g in timeline.grasps]
    return dataclasses.replace(model, meta={**dict(model.meta), "timeline": {"source": "kinematic",
                                                                              "confidence": conf}})


def _reconstruct_with_progress(args, rec, session, est_params):
    """:func:`dualgrasp_fg.pipeline.reconstruct`, with a bar of its stages on a terminal."""
    from ..pipeline import reconstruct

    bar = None
    if not args.quiet and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=5, desc=args.method, unit="stage", leave=False)

    def on_stage(name: str) -> None:
        if bar is not None:
            bar.set_description(f"{args.method}: {name}")
            bar.update(1)

    timeline = None
    if args.timeline == "kinematic":
        from ..timeline_kinematic import KinematicParams, kinematic_timeline

        kp = KinematicParams(object_markers=not args.no_object_markers)
        timeline = lambda r: kinematic_timeline(r, kp)  # noqa: E731
    try:
        return reconstruct(rec, args.method, condition=not args.no_condition, calibration_session=session,
                           table_plane=args.table_plane, progress=on_stage, estimator_params=est_params,
                           grasps=args.grasps, timeline=timeline)
    finally:
        if bar is not None:
            bar.close()


def _summary_lines(args, out: Path, result) -> list[str]:
    """What ``reconstruct`` prints: the model's size, its final pose, the calibration and every note."""
    import numpy as np

    from ..geometry import rotation_angle

    model = result.model
    T = model.final_world_T_object
    n_contacts = len(model.contact_cloud()[0])
    carried = model.solver.extra.get("carried_frames")
    lines = [
        f"{out}: {model.method} model, {len(model.grasps)} grasps, {n_contacts} contact points, "
        f"{len(model.bodies)} bodies, {len(model.frames)} held frames",
        f"final pose (t={model.t[-1]:.3f} s): position {np.array2string(T[:3, 3], precision=4)} m, "
        f"rotation {np.degrees(float(rotation_angle(T[:3, :3]))):.2f} deg from the first held frame",
        f"calibration: {'table-touch session' if result.calibration is not None else 'default offsets'}; "
        f"estimator {model.solver.seconds:.2f} s, pipeline {float(model.meta.get('pipeline_seconds', float('nan'))):.2f} s"
        + (f"; {carried} frames carried (too few diodes)" if carried else ""),
    ]
    em = (model.meta or {}).get("error_model")
    if em:
        lines.append(f"errors ({em['source']}): diodes white {1e3 * em['white_m']:.3f} mm, slow "
                     f"{1e3 * em['slow_m']:.3f} mm (tau {em['tau_s']:.2f} s), hand wobble {1e3 * em['wobble_rad']:.1f} "
                     f"mrad (tau {em['wobble_tau_s']:.2f} s), in the final pose's covariance")
        lines += [f"errors: {n}" for n in em.get("notes") or ()]
    if args.timeline == "kinematic":
        conf = [g.confidence for g in result.timeline.grasps if g.confidence is not None]
        lines.append(f"timeline: kinematic (from the markers' motion), {len(result.timeline.grasps)} grasps"
                     + (f", confidence {min(conf):.2f}-{max(conf):.2f}" if conf else ""))
    for problem in result.timeline.problems:
        lines.append(f"timeline: {problem}")
    for note in (result.calibration.notes if result.calibration is not None else ()):
        lines.append(f"calibration: {note}")
    for note in model.solver.extra.get("notes") or ():
        lines.append(f"{model.method}: {note}")
    if args.figure:
        lines.append(f"figure: {args.figure}")
    return lines
