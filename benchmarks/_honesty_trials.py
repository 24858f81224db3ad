"""What the per-trial scripts on the honesty campaign's recordings share (``bench_error_model_told.py``,
``bench_wobble_pivot.py``): their command line and the loop over profiles and seeds."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path


def parser(doc: str, seeds: tuple[int, int]) -> argparse.ArgumentParser:
    """``--rate``, ``--seeds FIRST STOP``, ``--profiles``, ``--json`` (each trial's row appended as JSON lines)."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--seeds", type=int, nargs=2, default=seeds, metavar=("FIRST", "STOP"))
    ap.add_argument("--profiles", nargs="+", default=["default", "measured"])
    ap.add_argument("--json", type=Path, help="append each trial's row to this JSON-lines file")
    return ap


def rows(one: Callable[[str, float, int], dict], a: argparse.Namespace, profile: str) -> list[dict]:
    """``one(profile, rate, seed)`` for each seed of ``a``, each row appended to ``a.json`` as it comes."""
    out = []
    for seed in range(*a.seeds):
        out.append(one(profile, a.rate, seed))
        if a.json:
            with a.json.open("a") as fh:
                fh.write(json.dumps(out[-1]) + "\n")
    return out
