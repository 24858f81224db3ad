"""``dualgrasp noise REC``: the recording's own motion-capture errors, measured from its rigid marker sets."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from ..readers import read_hdf5, read_recording, reader_extensions, reader_for
from ._common import add_quiet


def _cluster(text: str) -> tuple[str, list[str]]:
    """``NAME=M1,M2,M3`` -> ``(NAME, [M1, M2, M3])`` (argparse type: a bad one is a usage error, exit 2)."""
    name, sep, rest = text.partition("=")
    markers = [m.strip() for m in rest.split(",") if m.strip()]
    if not sep or not name.strip() or len(markers) < 3:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not NAME=M1,M2,M3: a cluster is a name, '=', and at least three marker names separated "
            "by commas (e.g. pillow=pillow_top,pillow_left,pillow_right)")
    return name.strip(), markers


def register(sub) -> None:
    p = sub.add_parser(
        "noise",
        help="the recording's own error statistics (white and slow parts, correlation time, outliers, gaps) "
             "from its rigid marker sets",
        description="Measure the motion-capture errors of a recording from its rigid marker sets: the gloves' "
        "back-of-hand diodes (BACK1..3), each hand's rigid diodes inside its grasps (with FSR), and any cluster "
        "named with --cluster. Each set's shape is fitted to every "
        "frame; the residuals give, per set and marker, the white error, the slowly varying error and its "
        "correlation time (a white + AR(1) fit to the autocovariance, corrected for the degrees of freedom the "
        "fit absorbs), the outlier rate, the gaps, and whether the set holds together (rigid). A calibration "
        "session's still frames (HDF5 recordings) give the same figures without a fit.",
    )
    p.add_argument("recording", metavar="REC", help="recording file (HDF5, C3D, Qualisys TSV, CSV, XDF)")
    p.add_argument("--layout", metavar="LAYOUT.toml", help="marker/FSR name mapping for the file")
    p.add_argument("--cluster", metavar="NAME=M1,M2,M3", type=_cluster, action="append", default=[],
                   help="a rigid cluster of markers, by the file's marker names (repeat for several)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    add_quiet(p)
    p.set_defaults(func=run)


def _driver_read(path: Path):
    """The glove reader of the file's format (``read(path, layout=...)``); None for HDF5 (no marker names)."""
    if path.suffix.lower() not in reader_extensions():
        return None
    read = reader_for(path)
    return None if read is read_hdf5 else read


def measure(path: str | Path, layout_path: str | Path | None = None,
            clusters: dict[str, list[str]] | None = None):
    """The :class:`~dualgrasp_fg.noise.NoiseReport` of a file: its gloves' sets (when the layout finds them)
    and the named clusters (read by marker name through the file's reader)."""
    from ..errors import ReaderError
    from ..layout import load_layout
    from ..noise import NoiseReport, marker_tracks, measure_recording, measure_tracks

    path = Path(path)
    clusters = clusters or {}
    try:
        rec = read_recording(path, layout_path)
    except ReaderError:
        if not clusters or not path.exists() or path.suffix.lower() not in reader_extensions():
            raise
        rec = None  # no glove in the file: the clusters alone
    read = _driver_read(path)
    names = [m for ms in clusters.values() for m in ms]
    if rec is not None:
        tracks: dict = {}
        if read is not None and names:
            layout = load_layout(layout_path) if layout_path else None
            _, tracks = marker_tracks(read, path, names, layout)
        report = measure_recording(rec, clusters, tracks)
    else:
        if read is None:  # pragma: no cover - an HDF5 file is read by the library itself, never lacks a glove
            raise ReaderError(f"{path}: the file holds no named markers to read the clusters from")
        layout = load_layout(layout_path) if layout_path else None
        t, tracks = marker_tracks(read, path, names, layout)
        report = measure_tracks(t, tracks, clusters)
        report = NoiseReport(source=report.source, frames=report.frames, rate_hz=report.rate_hz, sets=report.sets,
                             notes=("the layout finds no glove diodes in the file: the named clusters only",))
    if report.source != str(path):
        import dataclasses

        report = dataclasses.replace(report, source=str(path))
    return report


def _mm(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{1e3 * x:.3f}"


def _tau(f) -> str:
    if not math.isfinite(f.tau_s):
        return "-"
    return f">{f.tau_s:.2f}" if f.tau_limited else f"{f.tau_s:.3f}"


def _row(label: str, frames: str, f, outliers: float, gaps: str, verdict: str, speed: str = "") -> str:
    pct = "-" if not math.isfinite(outliers) else f"{100 * outliers:.1f}%"
    return (f"{label:<34}{frames:>7}{_mm(f.white_sigma_m):>9}{_mm(f.slow_sigma_m):>9}{_tau(f):>9}{pct:>9}"
            f"  {gaps:<28}{speed:>7}  {verdict}").rstrip()


def _print(report) -> None:
    print(f"recording   {report.source}")
    print(f"frames      {report.frames} at {report.rate_hz:.2f} Hz")
    print("units       white, slow: mm per axis (the marker's error, corrected for the fit); tau: s "
          "('>' = at least: longer than the lags fitted)")
    print("            speed r: correlation of a frame's residual size with the set's speed")
    print()
    print(f"{'set / marker':<34}{'frames':>7}{'white':>9}{'slow':>9}{'tau':>9}{'outliers':>9}  "
          f"{'gaps (n, median, longest)':<28}{'speed r':>7}  rigid")
    for s in (*report.sets, *report.calibration):
        verdict = {True: "yes", False: "NO", None: "-"}[s.rigid]
        n_gaps = sum(m.gaps.count for m in s.markers)
        longest = max((m.gaps.longest_s for m in s.markers), default=0.0)
        if s.figures is None:
            print(f"{s.name:<34}  {s.reason}")
            continue
        speed = "" if not math.isfinite(s.speed_correlation) else f"{s.speed_correlation:+.2f}"
        print(_row(f"{s.name} ({s.kind}, {len(s.markers)} markers)", str(s.frames_used), s.figures, s.outlier_rate,
                   f"{n_gaps}, longest {longest:.3f} s" if n_gaps else "none", verdict, speed))
        for m in s.markers:
            g = m.gaps
            print(_row(f"  {m.name}", "", m.pooled, m.outlier_rate,
                       f"{g.count}, {g.median_s:.3f}, {g.longest_s:.3f} s" if g.count else "none", ""))
        print(f"  {'verdict' if s.rigid is not None else 'note'}: {s.reason}")
    if any(s.residual_dof == 3 and s.kind != "still" for s in report.sets):
        print("note: a 3-marker set leaves 3 residual degrees of freedom per frame, all in the triangle's plane; its "
              "per-marker split assumes equal isotropic errors (its set figures are the reliable ones)")
    for n in report.notes:
        print(f"note: {n}")


def run(args) -> int:
    report = measure(args.recording, args.layout, dict(args.cluster))
    if args.json:
        print(json.dumps(report.to_dict(), indent=None))
    else:
        _print(report)
    return 0
