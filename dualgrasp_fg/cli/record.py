"""``dualgrasp record --out FILE.h5``: record the LSL mocap and FSR streams to a native recording."""

from __future__ import annotations

from ._common import H5_EXTS, StopOnSignal, add_quiet, non_negative_float, outputs, positive_float


def register(sub) -> None:
    p = sub.add_parser(
        "record",
        help="record the LSL mocap + FSR streams to HDF5",
        description="Resolve the Lab Streaming Layer streams of type Mocap and FSR, pull them with LSL's clock "
        "synchronisation, align the FSR readings to the mocap frames and write them to FILE.h5 in chunks (a "
        "killed recorder leaves a readable file missing at most the last second). Stops after --duration "
        "seconds, after --idle seconds without data, or on Ctrl-C / SIGTERM.",
    )
    p.add_argument("--out", required=True, metavar="FILE.h5", help="the recording to write")
    p.add_argument("--force", action="store_true", help="overwrite FILE.h5 if it exists")
    p.add_argument("--duration", type=positive_float, help="seconds of data to record (default: until the stream ends)")
    p.add_argument("--name", help="record only streams named NAME or NAME_mocap / NAME_fsr")
    p.add_argument("--source-id", help="record only streams with this source id (or SOURCE_mocap / SOURCE_fsr)")
    p.add_argument("--layout", help="LAYOUT.toml naming the lab's marker and FSR channels")
    p.add_argument("--no-fsr", action="store_true", help="record the mocap stream only")
    p.add_argument("--timeout", type=positive_float, default=30.0, help="seconds to wait for the streams (default 30)")
    p.add_argument("--idle", type=non_negative_float, default=10.0,
                   help="stop after this many seconds without data (default 10; 0 = never)")
    p.add_argument("--dejitter", action="store_true", help="smooth time stamps (LSL proc_dejitter)")
    p.add_argument("--network", action="store_true",
                   help="use liblsl's own network configuration instead of loopback only")
    add_quiet(p)
    p.set_defaults(func=run, check=lambda a: outputs(p, a, [("out", H5_EXTS)], [a.layout]))


def run(args) -> int:
    import sys

    from drivers import lsl

    from ..layout import load_layout

    lsl.configure(network=args.network)
    layout = load_layout(args.layout) if args.layout else None
    signals = StopOnSignal()  # a signal while waiting for the streams stops at once; later, after the last block
    bar = None
    if not args.quiet and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(desc="record", unit="frame", leave=False)

    def on_block(n):
        signals.streaming()
        if bar is not None:
            bar.n = n
            bar.refresh()

    try:
        rep = lsl.record(args.out, duration=args.duration, name=args.name, source_id=args.source_id,
                         layout=layout, with_fsr=not args.no_fsr, timeout=args.timeout, idle=args.idle,
                         dejitter=args.dejitter, stop=signals.event, on_block=on_block, overwrite=args.force)
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        print(f"record: {rep.frames} frames, {rep.stream_seconds:.2f} s to {rep.path} "
              f"(late/lost intervals: {rep.late_frames}, FSR held: {rep.fsr_held}, "
              f"time corrections: {', '.join(f'{k} {v * 1e3:.3f} ms' for k, v in rep.time_corrections.items())})",
              file=sys.stderr)
    return signals.exit_status("record", rep.path)
