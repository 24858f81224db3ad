"""Speed and accuracy of the front end (track conditioning, contacts, timeline, calibration).

    .venv/bin/python benchmarks/bench_frontend.py [--duration 120] [--rate 480] [--object drill] [--seed 0]

Simulates one recording (default: 120 s at 480 Hz, the size the pipeline must handle in seconds), then times
each stage and reports its accuracy against the simulator's truth. It also times the filterpy reference
(``ConditionParams(backend="filterpy")``, one diode at a time) on a slice and extrapolates it to the whole
recording, to show what the batched implementation saves. Not a test: numbers depend on the machine's load.

    .venv/bin/python benchmarks/bench_frontend.py --gate-survey [--rates 25 50 120] [--seeds 0 1 2]

The outlier gate over objects (drill, bottle, book, phone), seeds and rates (60 s recordings, default noise), with
the hand-shape check and without it (``ConditionParams(shape_gate=0)``, the Kalman gate alone): the share of the
simulator's outliers (sightings more than 1 cm off the truth) rejected and of the good sightings rejected, per
rate over all recordings, and the shape check's threshold.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--rate", type=float, default=480.0)
    ap.add_argument("--object", default="drill")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reference-frames", type=int, default=4000, help="frames of the filterpy reference slice")
    ap.add_argument("--gate-survey", action="store_true", help="the outlier gate with and without the shape check")
    ap.add_argument("--rates", type=float, nargs="+", default=[25.0, 50.0, 120.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    a = ap.parse_args(argv)
    if a.gate_survey:
        return gate_survey(a.rates, a.seeds)

    from drivers.sim import simulate
    from dualgrasp_fg import Recording
    from dualgrasp_fg.calibration import calibrate, offset_error_m
    from dualgrasp_fg.condition import ConditionParams, condition_recording
    from dualgrasp_fg.timeline import build_timeline, contact_f1, detect_contacts, grasp_boundary_error_s, match_grasps

    t0 = time.perf_counter()
    rec = simulate(a.object, seed=a.seed, rate=a.rate, duration=a.duration, noise="default")
    t_sim = time.perf_counter() - t0
    T = rec.n_frames
    tr = rec.truth
    world = np.einsum("thij,thdj->thdi", tr.world_T_hand[..., :3, :3], tr.hand_diodes) + tr.world_T_hand[:, :, None, :3, 3]
    print(f"recording: {a.object} seed {a.seed}, {T} frames ({rec.duration:.1f} s at {rec.rate:.0f} Hz), "
          f"{int(rec.visible.sum())} sightings; simulated in {t_sim:.1f} s")

    cond_rec, rep = condition_recording(rec)  # warm-up (imports)
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        cond_rec, rep = condition_recording(rec)
        runs.append(time.perf_counter() - t0)
    vis = rec.visible
    out = vis & (np.linalg.norm(rec.diodes - world, axis=-1) > 0.01)
    f = rep.filled
    z = np.abs(cond_rec.diodes[f] - world[f]) / rep.fill_std_m[f][:, None]
    print(f"condition_recording (numpy, batched): {min(runs):.2f} s best of 3 ({', '.join(f'{r:.2f}' for r in runs)})")
    print(f"  {rep.summary()}")
    print(f"  outliers (> 1 cm off the truth): {int(out.sum())}, rejected {100 * (rep.rejected & out).sum() / max(1, out.sum()):.1f} %; "
          f"good sightings rejected {100 * (rep.rejected & vis & ~out).sum() / (vis & ~out).sum():.4f} %")
    print(f"  filled within 3 sigma of the truth (all axes): {100 * np.mean(np.all(z <= 3, axis=1)):.2f} % of {int(f.sum())}")

    n_ref = min(a.reference_frames, T)
    sub = Recording(t=rec.t[:n_ref], diodes=rec.diodes[:n_ref], fsr=None)
    p = ConditionParams(noise_m=rep.noise_m, jerk_std_m_s3=rep.jerk_std_m_s3, accel_std_m_s2=rep.accel_std_m_s2,
                        velocity_std_m_s=rep.velocity_std_m_s)
    t0 = time.perf_counter()
    ref, rr = condition_recording(sub, dataclasses.replace(p, backend="filterpy"))
    t_ref = time.perf_counter() - t0
    t0 = time.perf_counter()
    fast, rf = condition_recording(sub, p)
    t_fast = time.perf_counter() - t0
    same = np.array_equal(rr.rejected, rf.rejected) and np.array_equal(rr.filled, rf.filled)
    diff = float(np.nanmax(np.abs(ref.diodes - fast.diodes)))
    print(f"filterpy reference on the first {n_ref} frames: {t_ref:.1f} s (numpy {t_fast:.2f} s); "
          f"extrapolated to the whole recording: {t_ref * T / n_ref:.0f} s; same decisions: {same}, "
          f"largest difference {diff:.1e} m")

    t0 = time.perf_counter()
    c = detect_contacts(rec)
    t_c = time.perf_counter() - t0
    t0 = time.perf_counter()
    tl = build_timeline(rec, c)
    t_tl = time.perf_counter() - t0
    m = match_grasps(tl, rec)
    fr = np.abs(np.r_[m.start_error_s, m.end_error_s]) * rec.rate
    print(f"detect_contacts: {t_c:.3f} s, contact F1 {contact_f1(c, rec):.4f}")
    print(f"build_timeline: {t_tl:.4f} s, {len(tl.grasps)} grasps ({len(tr.grasps)} true, missed {len(m.missed)}, "
          f"spurious {len(m.spurious)}); boundary error mean {1e3 * grasp_boundary_error_s(tl, rec):.2f} ms, "
          f"{100 * np.mean(np.round(fr) <= 2):.0f} % within 2 frames, max {fr.max():.0f} frames")
    t0 = time.perf_counter()
    cal = calibrate(rec.calibration)
    t_cal = time.perf_counter() - t0
    err = np.abs(cal.offsets - tr.diode_offsets)
    print(f"calibrate: {t_cal:.3f} s, offset error max {1e3 * offset_error_m(cal, rec):.2f} mm, mean {1e3 * err.mean():.2f} mm")
    print(f"front end total (condition + contacts + timeline + calibration): {min(runs) + t_c + t_tl + t_cal:.2f} s")
    return 0


def gate_survey(rates, seeds, objects=("drill", "bottle", "book", "phone"), duration=60.0) -> int:
    from drivers.sim import simulate
    from dualgrasp_fg.condition import ConditionParams, condition_recording

    print(f"objects {', '.join(objects)}; seeds {seeds}; {duration:g} s, default noise")
    print(f"{'rate_hz':>7} {'check':>6} {'outliers':>8} {'rejected_%':>10} {'good_rejected_%':>15} {'threshold_mm':>12}")
    for rate in rates:
        tot = {sg: np.zeros(4) for sg in (4.0, 0.0)}
        thr = []
        for obj in objects:
            for seed in seeds:
                rec = simulate(obj, seed=seed, rate=rate, duration=duration, noise="default")
                tr = rec.truth
                world = (np.einsum("thij,thdj->thdi", tr.world_T_hand[..., :3, :3], tr.hand_diodes)
                         + tr.world_T_hand[:, :, None, :3, 3])
                vis = rec.visible
                out = vis & (np.linalg.norm(rec.diodes - world, axis=-1) > 0.01)
                good = vis & ~out
                for sg in tot:
                    _, rep = condition_recording(rec, ConditionParams(shape_gate=sg))
                    tot[sg] += [out.sum(), (rep.rejected & out).sum(), good.sum(), (rep.rejected & good).sum()]
                    if sg > 0:
                        thr.append(rep.shape_threshold_m)
        for sg, (n_out, n_rej, n_good, n_false) in tot.items():
            th = f"{1e3 * np.median(thr):.2f}" if sg > 0 else "-"
            print(f"{rate:7.0f} {'on' if sg > 0 else 'off':>6} {int(n_out):8d} {100 * n_rej / max(1, n_out):10.1f} "
                  f"{100 * n_false / n_good:15.4f} {th:>12}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
