"""Gauss-Newton iterations against recording length, with the diode sets moved with their grasp's frames (the
default, ``estimate._graph_retract``) and added as before (``--compare``), on the synthetic chain of
``tests/test_graph.py`` (60 Hz, 60 % of the sightings lost, twice the motion: long chains drift in their initial
guess). Prints one line per (length, update): iterations, convergence, final cost, CPU seconds, and the final pose's
difference from the first update's in units of its white standard deviation.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_convergence.py --durations 8 32 64 --seeds 0 1 --compare
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dualgrasp_fg.estimate import _graph_retract as retract
from dualgrasp_fg.estimate.graph import GraphParams, NoiseParams, estimate_graph
from dualgrasp_fg.geometry import se3_log
from tests.test_graph import OFFSETS, synthetic


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--durations", type=float, nargs="+", default=[8.0, 32.0, 64.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--compare", action="store_true", help="also the additive update")
    a = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    params = GraphParams(noise=NoiseParams(covariance="white"))
    for seed in a.seeds:
        for dur in a.durations:
            rec, tl, _ = synthetic(seed=seed, rate=60.0, duration=dur, n_grasps=int(dur // 2), dropout=0.6, motion=2.0)
            ref = None
            for ride in ((True, False) if a.compare else (True,)):
                retract.RIDE = ride
                c0 = time.process_time()
                m = estimate_graph(rec, tl, OFFSETS, params)
                cpu = time.process_time() - c0
                ref = ref or m
                xi = se3_log(np.linalg.inv(ref.world_T_object[-1:]) @ m.world_T_object[-1:])[0]
                d = float(np.abs(xi / np.sqrt(np.diag(np.asarray(ref.covariance[-1])))).max())
                print(f"seed {seed} {dur:5.0f} s update={'ride' if ride else 'add'}: iterations {m.solver.iterations} "
                      f"converged {m.solver.converged} cost {m.solver.final_error:.4f} cpu {cpu:.1f} s "
                      f"final pose vs first {d:.2e} sigma", flush=True)
    retract.RIDE = True


if __name__ == "__main__":
    main()
