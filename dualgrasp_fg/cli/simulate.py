"""``dualgrasp simulate``: a simulated two-hand exploration with ground truth, written as HDF5."""

from __future__ import annotations

from pathlib import Path

from ..errors import DualgraspError
from ._common import (
    H5_EXTS,
    _number,
    add_force,
    add_quiet,
    choice_of,
    non_negative_int,
    outputs,
    positive_float,
    positive_int,
)

#: ``--object-markers``: as many as :data:`drivers.sim.markers.MAX_OBJECT_MARKERS` (not imported: it loads the simulator)
_marker_count = _number(int, lambda v: 0 <= v <= 32, "an integer in 0..32")


def register(sub) -> None:
    from drivers.sim import NOISE_PROFILES, OBJECTS

    p = sub.add_parser(
        "simulate",
        help="a simulated dual-hand demonstration with ground truth (HDF5)",
        description="Simulate a person exploring an object with both gloved hands (PhaseSpace diodes + FSR), "
        "with its ground truth and a table-touch calibration session, and write it as a native HDF5 recording.",
    )
    p.add_argument("--object", required=True, metavar="NAME", type=choice_of(OBJECTS, "object"),
                   help=", ".join(OBJECTS))
    p.add_argument("--seed", type=non_negative_int, required=True, metavar="N",
                   help="random seed, an integer >= 0 (same seed, same data)")
    p.add_argument("--rate", type=positive_float, default=480.0, metavar="HZ", help="frames per second (default 480)")
    p.add_argument("--grasps", type=positive_int, default=None, metavar="K",
                   help="number of grasps, alternating hands (default 10, or as many as fit in --duration)")
    p.add_argument("--noise", default="default", metavar="PROFILE", type=choice_of(NOISE_PROFILES, "noise profile"),
                   help=f"noise profile: {', '.join(NOISE_PROFILES)} (default: default)")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="length of the recording in seconds")
    p.add_argument("--no-calibration", action="store_true", help="leave out the table-touch calibration session")
    p.add_argument("--object-markers", type=_marker_count, default=0, metavar="N",
                   help="markers fixed on the object, OBJ1..OBJN, well spread over its surface and seen through the "
                   "diodes' capture model (default 0: none; the gloves' data are the same either way)")
    p.add_argument("--out", required=True, metavar="FILE.h5", help="output file (HDF5)")
    add_force(p, "FILE.h5")
    add_quiet(p)
    p.set_defaults(func=run, check=lambda a: outputs(p, a, [("out", H5_EXTS)], []))


def run(args) -> int:
    from ..io import save_recording

    try:
        from drivers.sim import simulate
    except ImportError as exc:  # pragma: no cover - broken installation
        raise DualgraspError(f"the simulator (drivers.sim) cannot be imported ({exc}); reinstall dualgrasp_fg") from None
    out = Path(args.out)
    rec = simulate(args.object, seed=args.seed, rate=args.rate, grasps=args.grasps, noise=args.noise,
                   duration=args.duration, calibration=not args.no_calibration, object_markers=args.object_markers)
    save_recording(rec, out)
    tr = rec.truth
    if not args.quiet and tr is not None:  # a simulated recording always has its truth
        parts = sorted({g.part for g in tr.grasps})
        print(f"{out}: {rec.n_frames} frames at {rec.rate:g} Hz ({rec.duration:.1f} s), object {tr.object_name}, "
              f"{len(tr.grasps)} grasps on {', '.join(parts)}, noise {rec.meta['noise']}, "
              f"{100 * (1 - rec.visible.mean()):.1f} % of diode samples unseen"
              + (f", {args.object_markers} object markers" if args.object_markers else ""))
    return 0
