"""``dualgrasp bench``: the accuracy and speed campaigns behind the README's figures, on Dask.

Dask is the ``bench`` extra (``pip install 'dualgrasp_fg[bench]'``); without it every campaign still runs
with ``--serial``, and the Dask runners stop with one line saying what to install.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Any

from ..bench import CAMPAIGNS, BenchError
from ._common import add_force, add_quiet, non_negative_int, positive_float, positive_int


def register(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="run the benchmark campaigns (paper, sweep, nees, honesty, bound, speed) on a Dask cluster",
        description="Run the benchmark campaigns and write, per campaign, NAME.csv (every trial), "
        "NAME_summary.csv, NAME.json and NAME.png in --out (NAME.partial.jsonl keeps the finished trials "
        "while a campaign runs). Trials run on a local Dask cluster (processes on "
        "127.0.0.1) unless --scheduler names an existing one, or serially with --serial. Dask is the bench "
        "extra: pip install 'dualgrasp_fg[bench]'.",
    )
    p.add_argument("--quick", action="store_true", help="the small version of each campaign (a few minutes)")
    p.add_argument("--campaign", action="append", metavar="NAME",
                   help=f"campaign to run, repeatable or comma-separated: {', '.join(CAMPAIGNS)} (default: all)")
    p.add_argument("--seed-offset", type=non_negative_int, default=0, metavar="K",
                   help="add K to every trial's seed: the same campaigns on other recordings (default: 0)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="use the Dask scheduler at ADDRESS (tcp://host:port)")
    p.add_argument("--scheduler-timeout", type=positive_float, default=10.0, metavar="S",
                   help="seconds to wait for --scheduler to answer (default: 10)")
    p.add_argument("--workers", type=positive_int, metavar="N", help="worker processes of the local cluster (default: cores)")
    p.add_argument("--serial", action="store_true", help="run the trials in this process, without Dask")
    p.add_argument("--out", default="dualgrasp-bench", help="output folder (default: dualgrasp-bench/)")
    add_force(p, "a campaign's earlier files in --out")
    add_quiet(p)
    p.set_defaults(func=run)


def _names(args) -> list[str]:
    names = []
    for item in args.campaign or [",".join(CAMPAIGNS)]:
        names += [n.strip() for n in item.split(",") if n.strip()]
    bad = [n for n in names if n not in CAMPAIGNS]
    if bad:
        raise BenchError(f"unknown campaign {bad[0]!r}; choose from {', '.join(CAMPAIGNS)}")
    return names


def _check_outputs(args, names: list[str]) -> None:
    """Before any trial runs: each campaign's files in ``--out`` are kept unless ``--force``."""
    from .._output import check_output

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BenchError(f"--out {out}: is a file, not a folder; choose another --out")
    if not out.is_dir():
        return  # made by the first campaign's writer
    for name in names:
        for file in (f"{name}.csv", f"{name}_summary.csv", f"{name}.json", f"{name}.png"):
            check_output(out / file, force=args.force)


def run(args) -> int:
    import contextlib

    from .. import bench
    from ..errors import DualgraspError

    names = _names(args)
    _check_outputs(args, names)
    if args.serial and args.scheduler:
        raise DualgraspError("--serial and --scheduler exclude each other; choose one")
    progress = not args.quiet and sys.stderr.isatty()
    command = "dualgrasp " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["bench"] else None
    ctx: contextlib.AbstractContextManager[Any]
    if args.serial:
        ctx = contextlib.nullcontext(None)
    elif args.scheduler:
        ctx = bench.connect(args.scheduler, timeout=args.scheduler_timeout)
    else:
        ctx = bench.local_client(args.workers)
    failed = 0
    with ctx as client:
        if client is not None and not args.quiet:
            print(f"dask: {client.scheduler.address}, {len(client.scheduler_info().get('workers', {}))} workers",
                  file=sys.stderr)
        for name in names:
            c = bench.campaign(name, quick=args.quick, seed_offset=args.seed_offset)
            partial = Path(args.out) / f"{name}.partial.jsonl"
            result = bench.run_campaign(c, client=client, progress=progress, partial=partial)
            partial.unlink(missing_ok=True)
            paths = bench.write_outputs(result, args.out, command=command)
            print(bench.format_summary(result))
            print(f"written: {', '.join(str(p) for p in paths.values())}\n")
            failed += len(result.failures)
    if failed and not args.quiet:
        print(f"dualgrasp bench: {failed} trial rows failed (see the 'error' column of the CSV files)", file=sys.stderr)
    return 1 if failed else 0
