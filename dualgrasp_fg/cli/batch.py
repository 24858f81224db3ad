"""``dualgrasp batch DIR_OR_GLOB... --method {svd,graph} --out OUTDIR``: a lab's recordings on Dask, resumable.

The work is :func:`dualgrasp_fg.batch.reconstruct_many`; this module parses, checks, starts the cluster and
reports. Exit status 0 when every recording has its model (made now or earlier), 1 when some failed (each
listed on stderr with its one-line error, all in OUTDIR/summary.csv) or the batch could not start, 2 on bad
usage.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from typing import Any

from ._common import add_quiet, positive_float, positive_int


def register(sub) -> None:
    from ..pipeline import METHODS

    p = sub.add_parser(
        "batch", help="every recording of a folder (or glob) reconstructed on a Dask cluster, resumable",
        description="Reconstruct every recording of the folders, files or glob patterns given (a folder: its "
        "files of a known extension; quote a pattern such as 'data/**/*.c3d' to let it reach into subfolders) "
        "into OUTDIR/<recording stem>/MODEL.json, and write OUTDIR/summary.csv (one row per recording: status, "
        "time, final pose, errors against the truth where the recording has one, warnings, error). A recording "
        "whose folder already holds its finished model is skipped, so an interrupted batch is resumed by "
        "running it again; a recording that fails is listed with its error and the others go on. Runs on a "
        "local Dask cluster (worker processes on 127.0.0.1) unless --scheduler names an existing one (its "
        "workers must see the same files), or in this process with --serial. Dask is the bench extra: "
        "pip install 'dualgrasp_fg[bench]'. Exit status: 0 every recording has its model, 1 some failed.",
    )
    p.add_argument("sources", nargs="+", metavar="DIR_OR_GLOB", help="folders, recordings or glob patterns")
    p.add_argument("--method", choices=METHODS, required=True,
                   help="svd: the paper's method (Section III); graph: the joint factor-graph smoothing solve")
    p.add_argument("--out", required=True, metavar="OUTDIR",
                   help="output folder (created if missing): OUTDIR/<stem>/MODEL.json and OUTDIR/summary.csv")
    p.add_argument("--layout", metavar="LAYOUT.toml", help="marker/FSR names of the gloves, for every recording")
    p.add_argument("--scheduler", metavar="ADDRESS", help="use the Dask scheduler at ADDRESS (tcp://host:port)")
    p.add_argument("--scheduler-timeout", type=positive_float, default=10.0, metavar="S",
                   help="seconds to wait for --scheduler to answer (default: 10)")
    p.add_argument("--workers", type=positive_int, metavar="N",
                   help="worker processes of the local cluster (default: the cores; fewer for long graph solves, "
                        "which take several GiB each)")
    p.add_argument("--serial", action="store_true", help="reconstruct in this process, one after the other, without Dask")
    p.add_argument("--force", action="store_true",
                   help="reconstruct every recording again, replacing the models in OUTDIR (summary.csv is "
                        "rewritten on every run)")
    add_quiet(p)
    p.set_defaults(func=run, check=lambda a: check(p, a))


def check(p: argparse.ArgumentParser, args) -> None:
    """Options that exclude each other (usage errors, exit 2)."""
    if args.serial and (args.scheduler or args.workers):
        p.error(f"--serial runs in this process; leave out {'--scheduler' if args.scheduler else '--workers'}")
    if args.scheduler and args.workers:
        p.error("--workers sizes the local cluster; an existing --scheduler has its own workers")


def _client(args) -> contextlib.AbstractContextManager[Any]:
    from .. import batch

    if args.serial:
        return contextlib.nullcontext(None)
    if args.scheduler:
        return batch.connect(args.scheduler, timeout=args.scheduler_timeout)
    return batch.local_client(args.workers)


def run(args) -> int:
    from pathlib import Path

    from .. import batch

    out = Path(args.out)
    found = batch.find_recordings(args.sources, exclude=out.resolve())  # before the cluster starts
    batch.output_folders(found, out)
    batch.prepare_out_folder(out)
    layout = None
    if args.layout:  # read once, before the cluster starts
        from ..layout import load_layout

        layout = load_layout(args.layout)
    show = not args.quiet and sys.stderr.isatty()

    def report(r: batch.BatchResult) -> None:
        if r.status == "failed":  # the error names the file already where the library raised it
            where = "" if r.recording in (r.error or "") else f"{r.recording}: "
            print(f"failed: {where}{r.error}", file=sys.stderr)

    with _client(args) as client:
        if client is not None and not args.quiet:
            print(f"dask: {client.scheduler.address}, {len(client.scheduler_info().get('workers', {}))} workers; "
                  f"{len(found)} recordings", file=sys.stderr)
        results = batch.reconstruct_many(found, out, args.method, client, layout=layout, force=args.force,
                                         progress=show, on_result=report)
    n = batch.count_statuses(results)
    print(f"{len(results)} recordings: {n['ok']} reconstructed, {n['skipped']} skipped (finished earlier), "
          f"{n['failed']} failed; summary: {out / batch.SUMMARY_NAME}")
    return 1 if n["failed"] else 0
