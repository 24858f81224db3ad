"""``dualgrasp replay REC``: publish a recording over Lab Streaming Layer at its real rate."""

from __future__ import annotations

from ..readers import read_recording
from ._common import add_quiet, non_negative_float, positive_float


def register(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="publish a recording as LSL mocap + FSR streams at its real rate",
        description="Publish REC (HDF5, C3D, TSV, CSV) as two Lab Streaming Layer streams: type Mocap "
        "(54 channels L_THUMB_x ... R_WRIST_z, metres, NaN unseen) and type FSR (10 channels). Sample time "
        "stamps follow the recording's times on LSL's clock. Loopback only unless --network.",
    )
    p.add_argument("recording", metavar="REC", help="the recording to publish")
    p.add_argument("--layout", help="LAYOUT.toml for reading REC")
    p.add_argument("--name", default="dualgrasp", help="stream name prefix (streams NAME_mocap, NAME_fsr)")
    p.add_argument("--source-id", help="LSL source id prefix (default: a random one)")
    p.add_argument("--speed", type=positive_float, default=1.0, help="time scale, 2 = twice as fast (default 1)")
    p.add_argument("--chunk", type=positive_float, default=0.02, help="seconds between pushed chunks (default 0.02)")
    p.add_argument("--wait", type=non_negative_float, default=60.0,
                   help="seconds to wait for a receiver before starting (default 60; 0 = start at once)")
    p.add_argument("--network", action="store_true",
                   help="use liblsl's own network configuration instead of loopback only")
    add_quiet(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    from drivers import lsl

    lsl.configure(network=args.network)
    rec = read_recording(args.recording, args.layout)
    outlets = lsl.Outlets(rec.rate * args.speed, name=args.name, source_id=args.source_id,
                          with_fsr=rec.fsr is not None)
    if not args.quiet:
        print(f"replay: {rec.n_frames} frames, {rec.duration:.1f} s at {rec.rate:.0f} Hz as "
              f"{args.name}_mocap / {args.name}_fsr (source id {outlets.source_id})", file=sys.stderr, flush=True)
    bar = None
    if not args.quiet and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=rec.n_frames, desc="replay", unit="frame", leave=False)

    def on_chunk(i, total):
        if bar is not None:
            bar.n = i
            bar.refresh()

    try:
        rep = lsl.replay(rec, name=args.name, speed=args.speed, chunk_seconds=args.chunk, wait=args.wait,
                         on_chunk=on_chunk, outlets=outlets)
    finally:
        if bar is not None:
            bar.close()
        import time

        time.sleep(0.2)  # let receivers take the last chunk
        outlets.close()
    if not args.quiet:
        print(f"replay: {rep.frames} frames in {rep.wall_seconds:.2f} s wall for {rep.stream_seconds:.2f} s of "
              f"data, {rep.chunks} chunks, largest lag {rep.max_lag_s * 1e3:.1f} ms, end drift "
              f"{rep.end_drift_s * 1e3:.1f} ms", file=sys.stderr)
    return 0
