"""``dualgrasp live``: reconstruct the object incrementally while the LSL streams arrive, and show it."""

from __future__ import annotations

import dataclasses

from ._common import (
    FIGURE_EXTS,
    H5_EXTS,
    JSON_EXTS,
    StopOnSignal,
    add_force,
    add_quiet,
    non_negative_float,
    outputs,
    positive_float,
)


def register(sub) -> None:
    p = sub.add_parser(
        "live",
        help="reconstruct incrementally from the LSL mocap + FSR streams and show the growing point cloud",
        description="Receive the Lab Streaming Layer streams of type Mocap and FSR, find contacts and grasps "
        "causally, solve the batch graph's model as a sliding-window smoother (estimate.live: --batch seconds of "
        "frames per window solve, older poses marginalised) as frames arrive, and show "
        "the growing contact point cloud: a PNG rewritten every --png-every seconds (--png) and, where the "
        "optional rerun-sdk is installed, an interactive 3D view (--rerun). Stops after --duration, after --idle "
        "seconds without data, or on Ctrl-C, then writes the final model (--out).",
    )
    p.add_argument("--name", help="use only streams named NAME or NAME_mocap / NAME_fsr")
    p.add_argument("--source-id", help="use only streams with this source id (or SOURCE_mocap / SOURCE_fsr)")
    p.add_argument("--layout", help="LAYOUT.toml naming the lab's marker and FSR channels")
    p.add_argument("--out", metavar="MODEL.json", help="write the final model here")
    p.add_argument("--record", metavar="FILE.h5", help="also write the received frames to this recording")
    add_force(p, "--out, --record, --png and --report")
    p.add_argument("--png", metavar="FILE.png", help="rewrite this figure of the growing model periodically")
    p.add_argument("--png-every", type=positive_float, default=5.0,
                   help="seconds between PNG rewrites (default 5; a rewrite takes ~0.7 s of the same thread)")
    p.add_argument("--rerun", action="store_true", help="show the point cloud in rerun (needs rerun-sdk)")
    p.add_argument("--duration", type=positive_float, help="seconds of stream to process (default: until it ends)")
    p.add_argument("--idle", type=non_negative_float, default=5.0, help="stop after this many seconds without data (default 5)")
    p.add_argument("--timeout", type=positive_float, default=30.0, help="seconds to wait for the streams (default 30)")
    p.add_argument("--batch", type=positive_float, default=0.1,
                   help="seconds of stream per window solve (default 0.1; longer: less overhead, more latency)")
    p.add_argument("--drift", action="store_true",
                   help="model the hand's drift inside a grasp (drift knots, as the batch graph with its drift on)")
    p.add_argument("--covariance", choices=("correlated", "white"), default="correlated",
                   help="the final pose's covariance: under the errors measured from the stream (time-correlated "
                   "diode errors, the hands' wobble; default, as the batch graph) or the white model's (cheaper)")
    p.add_argument("--fsr-on", type=positive_float, help="FSR contact threshold (default 0.3)")
    p.add_argument("--fsr-off", type=non_negative_float, help="FSR release threshold (default 0.15)")
    p.add_argument("--fsr-from", metavar="REC",
                   help="derive per-channel FSR thresholds from an earlier recording of the same gloves, by the batch "
                   "front end's rule (for gloves that report raw counts); overrides --fsr-on/--fsr-off")
    p.add_argument("--report", metavar="FILE.json", help="write timing (lag behind the stream over time) here")
    p.add_argument("--network", action="store_true",
                   help="use liblsl's own network configuration instead of loopback only")
    add_quiet(p)
    p.set_defaults(func=run, check=lambda a: check(p, a))


def check(p, args) -> None:
    """The FSR thresholds together and the outputs, before any stream is looked for (bad usage exits 2)."""
    from ..estimate.live import LiveParams

    on = LiveParams.fsr_on if args.fsr_on is None else args.fsr_on
    off = LiveParams.fsr_off if args.fsr_off is None else args.fsr_off
    if not on > off:
        p.error(f"--fsr-on {on:g} must be above --fsr-off {off:g} (the contact threshold above the release one)")
    outputs(p, args, [("out", JSON_EXTS), ("record", H5_EXTS), ("png", FIGURE_EXTS), ("report", JSON_EXTS)],
            [args.layout, args.fsr_from])


def run(args) -> int:
    import sys

    import numpy as np

    from drivers import lsl

    from ..estimate.live import LiveParams, LiveReconstructor
    from ..layout import load_layout

    lsl.configure(network=args.network)
    layout = load_layout(args.layout) if args.layout else None
    over = {"batch_seconds": args.batch}
    if args.fsr_on is not None:
        over["fsr_on"] = args.fsr_on
    if args.fsr_off is not None:
        over["fsr_off"] = args.fsr_off
    from ..estimate.graph import GraphParams

    over["graph"] = GraphParams().with_(drift=bool(args.drift), covariance=args.covariance)
    params = dataclasses.replace(LiveParams(), **over)
    if args.fsr_from:
        from ..readers import read_recording

        params = params.with_thresholds_of(read_recording(args.fsr_from, args.layout))
        if not args.quiet:
            on, off = params.thresholds()
            print(f"FSR thresholds from {args.fsr_from}: on {np.array2string(on, precision=3)}, "
                  f"off {np.array2string(off, precision=3)}", file=sys.stderr)
    viewer = _Rerun() if args.rerun else None
    signals = StopOnSignal()  # a signal while waiting for the streams stops at once; later, after the last block
    src = lsl.LslSource(name=args.name, source_id=args.source_id, layout=layout, timeout=args.timeout)
    live = LiveReconstructor(rate=src.rate if src.rate > 0 else 480.0, params=params)
    if not args.quiet:
        print(f"live: receiving {src.mocap_info['name']!r} and {(src.fsr_info or {}).get('name')!r} at "
              f"{src.rate:.0f} Hz", file=sys.stderr, flush=True)
    log = _receive(args, src, live, viewer, signals, _Log(latency=params.latency_frames / live.rate))
    model = _finish(args, live, viewer, log)
    report = _report(live, model, log, params)
    if args.report:
        import json

        from .._output import write_text
        from ..model import jsonable

        write_text(args.report, json.dumps(jsonable(report), indent=1), "the timing report")
    if not args.quiet:
        _print_summary(args, live, model, report)
    return signals.exit_status("live", args.record)


@dataclasses.dataclass
class _Log:
    """What the receiving loop measured: the stream's first time stamp, the lag and the PNG rewrite times."""

    latency: float  # [s] the front end's fixed latency (its look-ahead), not counted as lag
    t0: float | None = None  # [s] LSL clock of the first frame
    lag: list[tuple[float, float]] = dataclasses.field(default_factory=list)  # (stream s, s behind the clock)
    png_seconds: list[float] = dataclasses.field(default_factory=list)


def _receive(args, src, live, viewer, signals: StopOnSignal, log: _Log) -> _Log:
    """Push every block of the streams into ``live`` (and ``--record``), logging the lag and showing snapshots."""
    import time

    from drivers import lsl

    writer = None
    last_png = last_log = time.monotonic()
    try:
        for b in src.blocks(duration=args.duration, idle=args.idle, stop=signals.event):
            signals.streaming()
            if log.t0 is None:
                log.t0 = float(b.t[0])
                if args.record:
                    from ..io import RecordingWriter

                    writer = RecordingWriter(args.record, meta={"source": "dualgrasp live", "lsl_t0": repr(log.t0)},
                                             rate=src.rate, overwrite=True)  # checked before connecting
            if writer is not None:
                writer.append(b.t - log.t0, b.diodes, b.fsr)
            live.push(b.t - log.t0, b.diodes, b.fsr)
            now = time.monotonic()
            if now - last_log >= 0.5 and live.stats.frames_processed:
                # how far the processed frames are behind the stream, beyond the front end's fixed latency
                behind = lsl.local_clock() - (log.t0 + live.processed_time) - log.latency
                log.lag.append((live.processed_time, behind))
                last_log = now
            if (args.png or viewer) and now - last_png >= args.png_every:
                snap = live.snapshot()
                if args.png:
                    log.png_seconds.append(_write_png(snap, args.png))
                if viewer is not None:
                    viewer.show(snap)
                last_png = time.monotonic()
    finally:
        src.close()
        if writer is not None:
            writer.close()
    return log


def _finish(args, live, viewer, log: _Log):
    """The final model (with its features where they can be extracted), shown and written."""
    import sys

    from ..errors import DualgraspError, StreamError
    from ..model import save_model

    if log.t0 is None:
        raise StreamError("live: no frame arrived from the streams")
    model = live.finish()
    try:
        from ..features import extract_features

        model = extract_features(model)
    except (ImportError, DualgraspError) as exc:
        if not args.quiet:
            print(f"live: features not extracted ({exc})", file=sys.stderr)
    if args.png:
        log.png_seconds.append(_write_png(model, args.png))
    if viewer is not None:
        viewer.show(model)
    if args.out:
        save_model(model, args.out)
    return model


def _report(live, model, log: _Log, params) -> dict:
    """The run's timing (``--report``): solve load, window sizes and the lag behind the stream over time."""
    import numpy as np

    st = live.stats
    lags = np.array([x[1] for x in log.lag]) if log.lag else np.zeros(1)
    times = np.array([x[0] for x in log.lag]) if log.lag else np.zeros(1)
    slope = float(np.polyfit(times, lags, 1)[0]) if len(log.lag) >= 3 else float("nan")
    return {
        "frames": st.frames_in, "held_frames": st.held_frames, "grasps": len(model.grasps),
        "stream_seconds": float(live.processed_time), "busy_seconds": st.busy_seconds,
        "busy_fraction": st.busy_seconds / max(float(live.processed_time), 1e-9),
        "updates": st.updates, "update_seconds_mean": st.update_seconds_mean,
        "update_seconds_max": st.update_seconds_max, "window_poses_max": st.window_poses_max,
        "busy_cpu_seconds": st.busy_cpu_seconds, "update_cpu_seconds_mean": st.update_cpu_seconds_mean,
        "update_cpu_seconds_max": st.update_cpu_seconds_max, "finish_cpu_seconds": st.finish_cpu_seconds,
        "window_dofs_max": st.window_dofs_max, "iterations_mean": st.iterations_mean,
        "batch_seconds": params.batch_seconds,
        "lag_seconds_max": float(lags.max()), "lag_seconds_median": float(np.median(lags)),
        "lag_seconds_last": float(lags[-1]), "lag_slope_s_per_s": slope,
        "front_end_latency_s": log.latency,
        "png_seconds_mean": float(np.mean(log.png_seconds)) if log.png_seconds else None,
        "lag_log": log.lag, "problems": list(st.problems),
    }


def _print_summary(args, live, model, report: dict) -> None:
    import sys

    st = live.stats
    print(f"live: {st.frames_in} frames, {len(model.grasps)} grasps, solve busy {report['busy_fraction']:.0%} of "
          f"real time; behind the stream by {report['lag_seconds_median'] * 1e3:.0f} ms (median), "
          f"{report['lag_seconds_max'] * 1e3:.0f} ms (max), trend {report['lag_slope_s_per_s'] * 1e3:+.2f} ms/s"
          + (f"; model {args.out}" if args.out else ""), file=sys.stderr)
    em = (model.meta or {}).get("error_model")
    if em:
        print(f"live: errors ({em['source']}): diodes white {1e3 * em['white_m']:.3f} mm, slow {1e3 * em['slow_m']:.3f} "
              f"mm (tau {em['tau_s']:.2f} s), hand wobble {1e3 * em['wobble_rad']:.1f} mrad (tau "
              f"{em['wobble_tau_s']:.2f} s), in the final pose's covariance", file=sys.stderr)
        for n in em.get("notes") or ():
            print(f"live: errors: {n}", file=sys.stderr)
    for p in st.problems:
        print(f"live: note: {p}", file=sys.stderr)


def _write_png(model, path) -> float:
    """Rewrite ``path`` atomically (a viewer never sees half a file); returns the seconds it took."""
    import time

    t = time.perf_counter()
    try:
        from ..plot import plot_model
    except ImportError:
        return float("nan")
    fig = plot_model(model, path, title=f"live: {len(model.grasps)} grasps, t = {model.t[-1] if len(model.t) else 0:.1f} s")
    del fig
    return time.perf_counter() - t


class _Rerun:
    """The optional rerun-sdk viewer (``pip install dualgrasp_fg[viewer]``)."""

    def __init__(self):
        from ..errors import DualgraspError

        try:
            import rerun as rr
        except ImportError:
            raise DualgraspError("--rerun needs the optional rerun-sdk: pip install 'dualgrasp_fg[viewer]'") from None
        self.rr = rr
        rr.init("dualgrasp live", spawn=True)

    def show(self, model) -> None:
        import numpy as np

        pts, ids = model.contact_cloud()
        if len(pts):
            self.rr.log("object/contacts", self.rr.Points3D(pts, class_ids=ids, radii=0.003))
        if len(model.t):
            T = np.asarray(model.world_T_object[-1])
            self.rr.log("world/object", self.rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
