"""``dualgrasp export MODEL.json --format {grasps-yaml,glb,ply} --out FILE``: models a robot or a viewer can use."""

from __future__ import annotations

import sys
from pathlib import Path

from ._common import add_force, add_quiet, outputs


def register(sub) -> None:
    from ..export import FORMATS

    p = sub.add_parser(
        "export", help="pre-grasp hypotheses for planners (grasps-yaml) or a 3-D scene for viewers (glb, ply)",
        description="Export a model: grasps-yaml writes each grasp's pose, approach direction, GOBB and contact "
        "points as pre-grasp hypotheses (moveit_msgs/Grasp field names; metres; quaternions x y z w; object "
        "frame); glb and ply write a 3-D scene of contacts (spheres), GOBBs (boxes) and approach vectors "
        "(arrows). Formats: docs/formats.md.",
    )
    p.add_argument("model", metavar="MODEL.json", help="a model written by dualgrasp reconstruct")
    p.add_argument("--format", choices=tuple(FORMATS), default=None,
                   help="what to write (default: from the extension of --out: .yaml/.yml, .glb, .ply)")
    p.add_argument("--out", required=True, metavar="FILE", help="where to write it")
    p.add_argument("--frame-id", default="object", metavar="NAME",
                   help="grasps-yaml: the object frame's name in header.frame_id (default: object)")
    add_force(p, "--out")
    add_quiet(p)
    p.set_defaults(func=run, check=lambda a: check(p, a))


def check(p, args) -> None:
    """The output, before the model is read: its extension (exit 2), folder, existence and the input (exit 1)."""
    from ..export import FORMATS

    exts = FORMATS[args.format] if args.format else tuple(e for v in FORMATS.values() for e in v)
    outputs(p, args, [("out", exts)], [args.model])


def run(args) -> int:
    from ..export import ExportParams, export_model, format_of
    from ..model import load_model

    out = Path(args.out)
    fmt = format_of(out, args.format)
    model = load_model(args.model)
    export_model(model, out, fmt, ExportParams(frame_id=args.frame_id))
    if not args.quiet:
        n = sum(g.approach is not None for g in model.grasps)
        print(f"{out}: {fmt}, {len(model.grasps)} grasps ({n} with an approach vector), "
              f"{sum(g.gobb is not None for g in model.grasps)} GOBBs", file=sys.stdout)
    return 0
