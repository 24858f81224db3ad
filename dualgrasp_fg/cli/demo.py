"""``dualgrasp demo``: a simulated two-hand exploration of a drill, reconstructed by both estimators.

Writes to ``--out`` (default ``dualgrasp-demo/``): the simulated recording ``demo.h5`` (with its ground truth),
one ``MODEL_<method>.json`` per method, their Fig. 8-like figures ``figure_<method>.png`` and the metrics side
by side ``metrics.json``; prints the comparison against the ground truth.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ._common import add_force, add_quiet, choice_of, non_negative_int

#: the default exploration: a drill (two bodies: handle and core), as `dualgrasp simulate` would make it
DEMO = {"object": "drill", "seed": 4, "rate": 120.0, "grasps": 10, "noise": "default"}


#: the files a demo writes into its folder
FILES = ("demo.h5", "MODEL_svd.json", "MODEL_graph.json", "figure_svd.png", "figure_graph.png", "metrics.json")


def register(sub) -> None:
    from drivers.sim import OBJECTS

    p = sub.add_parser(
        "demo", help="simulate a default exploration, reconstruct it with svd and graph, compare",
        description="Simulate a two-hand exploration of a drill (handle and core), reconstruct it with the "
        "paper's SVD method and the factor graph, print their metrics against the ground truth side by side, "
        "and write the recording, the models (MODEL.json) and the Fig. 8-like figures to --out.",
    )
    p.add_argument("--out", default="dualgrasp-demo", help="output folder (default: dualgrasp-demo/)")
    p.add_argument("--seed", type=non_negative_int, default=DEMO["seed"],
                   help=f"simulation seed, an integer >= 0 (default: {DEMO['seed']})")
    p.add_argument("--object", default=DEMO["object"], type=choice_of(OBJECTS, "object"),
                   help=f"simulated object: {', '.join(OBJECTS)} (default: {DEMO['object']})")
    add_force(p, "the files of an earlier demo in --out")
    add_quiet(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from .._output import write_text
    from ..errors import DualgraspError
    from ..evaluate import metrics_table
    from ..io import save_recording
    from ..model import jsonable, save_model
    from .compare import compare
    from .reconstruct import with_fingerprint

    try:
        from drivers.sim import simulate
    except ImportError as exc:
        raise DualgraspError(f"the simulator (drivers.sim) is not available in this installation ({exc})") from None
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DualgraspError(f"--out {out}: cannot create the output folder ({exc.strerror})") from None
    from .._output import check_output

    for name in FILES:  # an earlier demo's files are kept unless --force
        check_output(out / name, force=args.force)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    spec = {**DEMO, "seed": args.seed, "object": args.object}
    t0 = time.perf_counter()
    say(f"simulating a {spec['object']} exploration (seed {spec['seed']}, {spec['grasps']} grasps, "
        f"{spec['rate']:g} Hz, {spec['noise']} noise) ...")
    rec = simulate(object_name=spec["object"], seed=spec["seed"], rate=spec["rate"], grasps=spec["grasps"],
                   noise=spec["noise"])
    rec_path = save_recording(rec, out / "demo.h5")
    n_true = len(rec.truth.grasps) if rec.truth is not None else 0
    say(f"  {rec.n_frames} frames, {rec.duration:.1f} s, {n_true} true grasps -> {rec_path}")
    results = compare(rec, ["svd", "graph"], quiet=args.quiet or not sys.stderr.isatty())
    written = [rec_path]
    for method, (r, _) in results.items():
        written.append(save_model(with_fingerprint(r.model, rec), out / f"MODEL_{method}.json"))
        try:
            from ..plot import plot_model
        except ImportError:
            say("  (dualgrasp_fg.plot is not available: no figure)")
        else:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            fig = plot_model(r.model, path=out / f"figure_{method}.png")
            plt.close(fig)
            written.append(out / f"figure_{method}.png")
    metrics = {m: met for m, (_, met) in results.items()}
    write_text(out / "metrics.json", json.dumps(jsonable(metrics), indent=1), "the metrics")
    written.append(out / "metrics.json")
    print(f"{spec['object']} exploration, seed {spec['seed']}: {n_true} grasps, "
          f"{rec.duration:.1f} s at {rec.rate:.0f} Hz; errors against the ground truth")
    print(metrics_table(metrics))
    print(f"written to {out}/: {', '.join(p.name for p in written)} ({time.perf_counter() - t0:.1f} s)")
    print(f"next: dualgrasp evaluate {out / 'MODEL_graph.json'} --truth {rec_path}")
    return 0
