"""How fast the simulator makes recordings (issue 3: 120 s of two-hand data at 480 Hz in under 10 s).

    .venv/bin/python benchmarks/bench_sim.py                       # 120 s at 480 Hz, drill, 3 repeats
    .venv/bin/python benchmarks/bench_sim.py --durations 30 120 600 --object bottle --repeat 1

Prints one line per duration: frames, grasps, the best and the median wall time of ``simulate`` (with the
calibration session), and the time without the calibration session. Not a test: numbers depend on the
machine and its load.

    .venv/bin/python benchmarks/bench_sim.py --stats               # what the default profile does, per object

prints, per object (seeds 0-4, 10 grasps, 120 Hz), the fraction of nail / back-of-hand / wrist samples lost
while the object is held, the fraction of grasp frames with at least 3 rigid diodes of the grasping hand
seen, the RMS sighting error per axis (outliers excluded), the fraction of outlier samples (> 15 mm off), and
the F1 of thresholded FSR (at 2 x FSR_THRESHOLD) against the true contacts.

    .venv/bin/python benchmarks/bench_sim.py --paper [--rate 120] [--seeds 0-9] [--method svd] [--set k=v ...]

the paper's experiment (Section V-A: a bottle explored with 10 grasps, 10 runs): the final-pose error of the
reconstruction (``pipeline.reconstruct`` then ``evaluate.evaluate``: ``final_position_error_m``,
``final_rotation_error_deg``) per seed, with the median and the worst, to compare with the paper's worst
5 mm / 7 deg for its SVD method on a real bottle. ``--set`` overrides simulator parameters (e.g.
``--set hand_drift_model=brownian``).

    .venv/bin/python benchmarks/bench_sim.py --calib [--seeds 0-199]

the front end's glove-calibration error (``calibration.calibrate`` against the true offsets) on the
table-touch sessions of ``--seeds`` (default 0-9), default noise, for four protocols: 3 and 6 presses per
finger made finger by finger, 6 and 12 (the recommended protocol) in rounds of thumb-to-little presses. Per
protocol: the worst finger of both hands per session (``offset_error_m``; median and worst over the seeds),
the rms error and the share beyond 0.5 mm over all fingers, and the session's length.

    .venv/bin/python benchmarks/bench_sim.py --coverage

exploration coverage: per object, in how many of the demonstrations of seeds 0-19 (10 grasps) every part
has at least 2 grasps, and the smallest count per seed.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from drivers.sim import FSR_THRESHOLD, simulate


def stats(noise: str, rate: float = 120.0, seeds=range(5)) -> None:
    print(f"noise {noise}, {rate:g} Hz, seeds {list(seeds)}, 10 grasps")
    print(f"{'object':>8} {'lost_nail':>9} {'lost_back':>9} {'lost_wrist':>10} {'grasp>=3':>8} {'rms_mm':>7} "
          f"{'outlier':>8} {'fsr_f1':>7}")
    for name in ("bottle", "orange", "book", "hammer", "drill", "phone"):
        acc = {k: [] for k in ("nail", "back", "wrist", "g3", "rms", "out", "f1")}
        for seed in seeds:
            rec = simulate(name, seed=seed, rate=rate, noise=noise, calibration=False)
            tr = rec.truth
            world = np.einsum("thij,thkj->thki", tr.world_T_hand[..., :3, :3], tr.hand_diodes) + \
                tr.world_T_hand[:, :, None, :3, 3]
            held = np.zeros(rec.n_frames, bool)
            held[tr.grasps[0].start:tr.grasps[-1].end] = True
            v = rec.visible[held]
            acc["nail"].append(1 - v[..., :5].mean())
            acc["back"].append(1 - v[..., 5:8].mean())
            acc["wrist"].append(1 - v[..., 8].mean())
            acc["g3"].append(np.mean(np.concatenate(
                [rec.visible[g.start:g.end, g.hand, :8].sum(axis=1) >= 3 for g in tr.grasps])))
            err = np.linalg.norm(rec.diodes - world, axis=-1)[rec.visible]
            acc["rms"].append(np.sqrt(np.mean(err[err < 0.01] ** 2) / 3) * 1e3)
            acc["out"].append(np.mean(err > 0.015))
            on = rec.fsr > 2 * FSR_THRESHOLD
            acc["f1"].append(2 * np.sum(on & tr.contact) / (on.sum() + tr.contact.sum()))
        m = {k: float(np.mean(x)) for k, x in acc.items()}
        print(f"{name:>8} {m['nail']:9.3f} {m['back']:9.3f} {m['wrist']:10.3f} {m['g3']:8.3f} {m['rms']:7.3f} "
              f"{m['out']:8.4f} {m['f1']:7.4f}")


def _value(text: str):
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def paper(rate: float, seeds, method: str, noise: str, overrides: dict, obj: str = "bottle") -> None:
    from dualgrasp_fg.evaluate import evaluate
    from dualgrasp_fg.pipeline import reconstruct

    print(f"{obj}, 10 grasps, noise {noise} {overrides or ''}, {rate:g} Hz, method {method}, seeds {list(seeds)}")
    pos, rot = [], []
    for seed in seeds:
        rec = simulate(obj, seed=seed, rate=rate, grasps=10, noise=noise, **overrides)
        try:
            m = evaluate(reconstruct(rec, method, features=False).model, rec)
        except Exception as exc:
            print(f"  seed {seed:3d}: failed: {type(exc).__name__}: {exc}")
            continue
        pos.append(m["final_position_error_m"] * 1e3)
        rot.append(m["final_rotation_error_deg"])
        print(f"  seed {seed:3d}: {pos[-1]:8.2f} mm {rot[-1]:8.2f} deg")
    if pos:
        print(f"median {np.median(pos):.2f} mm {np.median(rot):.2f} deg; worst {max(pos):.2f} mm {max(rot):.2f} deg "
              f"({len(pos)}/{len(list(seeds))} runs; the paper's worst over 10 runs: 5 mm, 7 deg)")


def calib(seeds=range(10), protocols=((3, False), (6, False), (6, True), (12, True))) -> None:
    """The glove calibration's offset error per finger, for (presses per finger, in rounds) protocols."""
    from dualgrasp_fg.calibration import calibrate

    for n, rounds in protocols:
        worst, fingers, length = [], [], 0.0
        for seed in seeds:
            rec = simulate("bottle", seed=seed, rate=120.0, grasps=1, noise="default", calibration_presses=n,
                           calibration_interleaved=rounds)
            err = np.abs(calibrate(rec.calibration).offsets - rec.truth.diode_offsets).ravel() * 1e3
            worst.append(err.max())
            fingers.extend(err)
            length = float(rec.calibration.t[-1])
        f = np.asarray(fingers)
        print(f"{n:2d} presses per finger, {'in rounds     ' if rounds else 'finger by finger'} (session {length:5.1f} s): "
              f"worst finger {np.median(worst):.3f} mm median, {max(worst):.3f} mm worst over {len(worst)} seeds; "
              f"{f.size} fingers: rms {np.sqrt(np.mean(f ** 2)):.3f} mm, {100 * np.mean(f > 0.5):.2f} % beyond 0.5 mm; "
              f"sessions with a finger beyond 0.5 mm: {sum(w > 0.5 for w in worst)}/{len(worst)}")


def coverage(seeds=range(20), grasps: int = 10) -> None:
    import collections

    from drivers.sim import OBJECTS, ScenarioParams
    from drivers.sim.scenario import plan_demonstration

    for name, obj in OBJECTS.items():
        mins = []
        for seed in seeds:
            plan = plan_demonstration(obj, grasps, ScenarioParams(), seed)
            c = collections.Counter(g.part for g in plan.grasps)
            mins.append(min(c.get(p, 0) for p in obj.grasped_parts))
        print(f"{name:>7}: every part >= 2 grasps in {sum(m >= 2 for m in mins)}/{len(mins)}; fewest per seed {mins}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--durations", type=float, nargs="+", default=[120.0], help="recording lengths in seconds")
    p.add_argument("--rate", type=float, default=480.0)
    p.add_argument("--object", default="drill")
    p.add_argument("--noise", default="default")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--stats", action="store_true", help="print what the noise profile does, per object")
    p.add_argument("--paper", action="store_true", help="the paper's bottle experiment: final-pose errors")
    p.add_argument("--method", default="svd")
    p.add_argument("--seeds", default="0-9", help="a range a-b or a comma list")
    p.add_argument("--set", nargs="*", default=[], metavar="K=V", help="simulator parameter overrides")
    p.add_argument("--calib", action="store_true",
                   help="glove-calibration error per protocol (3 or 6 presses finger by finger, 6 or 12 in rounds) over --seeds")
    p.add_argument("--coverage", action="store_true", help="grasps per part over seeds 0-19")
    args = p.parse_args(argv)
    if args.coverage:
        coverage()
        return 0
    if "-" in args.seeds:
        a, b = (int(x) for x in args.seeds.split("-"))
        seeds = range(a, b + 1)
    else:
        seeds = [int(x) for x in args.seeds.split(",")]
    if args.calib:
        calib(seeds)
        return 0
    if args.paper:
        over = dict((k, _value(v)) for k, _, v in (kv.partition("=") for kv in args.set))
        rate = 120.0 if "--rate" not in (argv or sys.argv) else args.rate
        paper(rate, seeds, args.method, args.noise, over)
        return 0
    if args.stats:
        stats(args.noise)
        return 0
    simulate(args.object, seed=0, rate=60.0, grasps=2)  # warm up imports and caches
    print(f"object {args.object}, {args.rate:g} Hz, noise {args.noise}, {args.repeat} repeat(s)")
    print(f"{'duration_s':>10} {'frames':>8} {'grasps':>6} {'best_s':>8} {'median_s':>8} {'no_calib_s':>10}")
    for d in args.durations:
        times = []
        for r in range(args.repeat):
            t0 = time.perf_counter()
            rec = simulate(args.object, seed=r, rate=args.rate, duration=d, noise=args.noise)
            times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        simulate(args.object, seed=0, rate=args.rate, duration=d, noise=args.noise, calibration=False)
        nocal = time.perf_counter() - t0
        print(f"{d:10.0f} {rec.n_frames:8d} {len(rec.truth.grasps):6d} {min(times):8.2f} "
              f"{statistics.median(times):8.2f} {nocal:10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
