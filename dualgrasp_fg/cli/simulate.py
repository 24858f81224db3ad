"""``dualgrasp simulate``: a simulated two-hand exploration with ground truth, written as HDF5."""

from __future__ import annotations

from pathlib import Path

from ..errors import DualgraspError
from ._common import add_quiet


def register(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="a simulated dual-hand demonstration with ground truth (HDF5)",
        description="Simulate a person exploring an object with both gloved hands (PhaseSpace diodes + FSR), "
        "with its ground truth and a table-touch calibration session, and write it as a native HDF5 recording.",
    )
    p.add_argument("--object", required=True, metavar="NAME",
                   help="bottle, orange, book, hammer, drill or phone")
    p.add_argument("--seed", type=int, required=True, metavar="N", help="random seed (same seed, same data)")
    p.add_argument("--rate", type=float, default=480.0, metavar="HZ", help="frames per second (default 480)")
    p.add_argument("--grasps", type=int, default=None, metavar="K",
                   help="number of grasps, alternating hands (default 10, or as many as fit in --duration)")
    p.add_argument("--noise", default="default", metavar="PROFILE",
                   help="noise profile: default, low, high, gaussian or noise-free (default: default)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="length of the recording in seconds")
    p.add_argument("--no-calibration", action="store_true", help="leave out the table-touch calibration session")
    p.add_argument("--out", required=True, metavar="FILE.h5", help="output file (HDF5)")
    add_quiet(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..io import save_recording

    try:
        from drivers.sim import simulate
    except ImportError as exc:  # pragma: no cover - broken installation
        raise DualgraspError(f"the simulator (drivers.sim) cannot be imported ({exc}); reinstall dualgrasp_fg") from None
    out = Path(args.out)
    if out.suffix.lower() not in (".h5", ".hdf5"):
        raise DualgraspError(f"{out}: the simulator writes HDF5; give a file name ending in .h5")
    if not out.parent.exists():
        raise DualgraspError(f"{out}: folder {out.parent} does not exist; create it first")
    rec = simulate(args.object, seed=args.seed, rate=args.rate, grasps=args.grasps, noise=args.noise,
                   duration=args.duration, calibration=not args.no_calibration)
    save_recording(rec, out)
    tr = rec.truth
    if not args.quiet and tr is not None:  # a simulated recording always has its truth
        parts = sorted({g.part for g in tr.grasps})
        print(f"{out}: {rec.n_frames} frames at {rec.rate:g} Hz ({rec.duration:.1f} s), object {tr.object_name}, "
              f"{len(tr.grasps)} grasps on {', '.join(parts)}, noise {rec.meta['noise']}, "
              f"{100 * (1 - rec.visible.mean()):.1f} % of diode samples unseen")
    return 0
