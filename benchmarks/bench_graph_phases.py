"""Where the graph estimator's time goes: the estimator alone on saved inputs, per phase (issues 16 and 19).

    .venv/bin/python benchmarks/bench_graph_phases.py save inputs.pkl --duration 120
    .venv/bin/python benchmarks/bench_graph_phases.py run inputs.pkl --out answers.npz [--profile run.prof]
        [--peak-of sandwich_covariances]
    .venv/bin/python benchmarks/bench_graph_phases.py compare a.npz b.npz

``save`` simulates the speed campaign's trial (``dualgrasp_fg.bench.campaign("speed")``: bottle, default noise,
480 Hz, seed 0) of that length and runs the pipeline's stages before the estimator (conditioning, the FSR
timeline, the calibration), then pickles what :func:`~dualgrasp_fg.estimate.graph.estimate_graph` is given, so
that ``run`` can time the estimator alone, repeatedly. ``run`` prints, per phase, the wall time and the process's
CPU time (all threads: the estimator's two workers included; more robust than wall time on a shared machine),
and the machine's ``uptime``; with ``--profile`` it runs under cProfile and writes the statistics (cProfile sees
the calling thread only). ``--out`` keeps the answers: the final pose and its covariance, the diode sets' and the
contacts' covariances, the iterations. ``--peak-of NAME`` (a phase the estimator calls from its own thread)
prints the process's peak memory (``VmHWM``, Linux) before that phase's first call and during that call alone
(the peak is reset on entering it through ``/proc/self/clear_refs``). ``compare`` prints the largest relative
difference of each.

Not a test: 120 s takes tens of seconds.
"""

from __future__ import annotations

import argparse
import contextlib
import copyreg
import functools
import os
import pickle
import sys
import time
import types
import warnings

import numpy as np

#: (module, attribute) of the functions timed as phases; nested phases are counted in their parents as well
PHASES = (
    ("dualgrasp_fg.estimate.graph", "_setup"),
    ("dualgrasp_fg.estimate.graph", "initial_guess"),
    ("dualgrasp_fg.estimate.graph", "build_problem"),
    ("dualgrasp_fg.estimate.graph", "_solve"),
    ("dualgrasp_fg.estimate._graph_core", "linearize"),
    ("dualgrasp_fg.estimate._graph_core", "solve_step"),
    ("dualgrasp_fg.estimate._graph_core", "total_cost"),
    ("dualgrasp_fg.estimate._graph_core", "apply_step"),
    ("dualgrasp_fg.estimate.graph", "_outlier_gate"),
    ("dualgrasp_fg.estimate.graph", "covariances"),
    ("dualgrasp_fg.estimate.graph", "correlated_covariances"),
    ("dualgrasp_fg.estimate._graph_errors", "estimate_error_model"),
    ("dualgrasp_fg.estimate._graph_errors", "diode_figures"),
    ("dualgrasp_fg.estimate._graph_errors", "wobble_figures"),
    ("dualgrasp_fg.estimate._graph_errors", "sandwich_covariances"),
    ("dualgrasp_fg.estimate._graph_sandwich", "_sum_halves"),
    ("dualgrasp_fg.estimate._graph_sandwich", "_segments"),
    ("dualgrasp_fg.estimate._graph_sandwich", "_sum_segments"),
    ("dualgrasp_fg.estimate._graph_sandwich", "band_sandwich"),
    ("dualgrasp_fg.estimate.graph", "grasp_models"),
    ("dualgrasp_fg.estimate.graph", "marginal_groups"),
)


def _proxy(d: dict):
    return types.MappingProxyType(d)


def _save(path: str, duration: float) -> None:
    from dualgrasp_fg import calibration as cal
    from dualgrasp_fg import timeline as tl
    from dualgrasp_fg.bench import campaign
    from dualgrasp_fg.bench.campaigns import simulate_trial
    from dualgrasp_fg.condition import condition_recording
    from dualgrasp_fg.estimate.graph import GraphParams
    from dualgrasp_fg.pipeline import calibrated_offset_std

    trials = {float(t["duration"]): t for t in campaign("speed").trials}
    spec = trials.get(duration, {**trials[max(trials)], "duration": duration})
    rec = simulate_trial(spec)
    crec, report = condition_recording(rec)
    timeline = tl.build_timeline(crec, tl.detect_contacts(crec))
    calib = cal.calibrate(rec.calibration) if rec.calibration is not None else None
    offsets = calib.offsets if calib is not None else cal.DEFAULT_OFFSETS
    gp = GraphParams()
    if calib is not None:
        gp = gp.with_(offset_std=calibrated_offset_std(calib))
    # a Recording's meta is a read-only mapping: pickled as the mapping of a dict
    copyreg.pickle(types.MappingProxyType, lambda m: (_proxy, (dict(m),)))
    with open(path, "wb") as f:
        pickle.dump({"rec": crec, "timeline": timeline, "offsets": offsets, "params": gp,
                     "filled": report.filled, "spec": {k: v for k, v in spec.items() if k != "launch_env"}}, f,
                    protocol=pickle.HIGHEST_PROTOCOL)
    print(f"saved {path}: {crec.n_frames} frames, {len(timeline.grasps)} grasps")


class _Timer:
    """Wall and process CPU time per wrapped function (re-entrant calls counted once)."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._depth: dict[str, int] = {}

    def wrap(self, name: str, fn):
        @functools.wraps(fn)
        def inner(*a, **k):
            d = self._depth.get(name, 0)
            self._depth[name] = d + 1
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                return fn(*a, **k)
            finally:
                self._depth[name] = d
                if d == 0:
                    self.wall[name] = self.wall.get(name, 0.0) + time.perf_counter() - w0
                    self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - c0
                    self.calls[name] = self.calls.get(name, 0) + 1
        return inner


@contextlib.contextmanager
def _phases(timer: _Timer):
    import importlib

    saved = []
    for mod_name, attr in PHASES:
        mod = importlib.import_module(mod_name)
        if not hasattr(mod, attr):
            continue
        fn = getattr(mod, attr)
        saved.append((mod, attr, fn))
        setattr(mod, attr, timer.wrap(attr, fn))
    try:
        yield
    finally:
        for mod, attr, fn in saved:
            setattr(mod, attr, fn)


def _answers(model) -> dict:
    """The figures compared between two runs."""
    out = {"final_T": np.asarray(model.world_T_object[-1]), "final_cov": np.asarray(model.covariance[-1]),
           "iterations": np.array(model.solver.iterations), "final_error": np.array(model.solver.final_error)}
    for gi, g in enumerate(model.grasps):
        out[f"grasp{gi}_diodes"] = np.asarray(g.diodes_object)
        out[f"grasp{gi}_contacts"] = np.asarray(g.contacts)
        for name in ("diodes_cov", "contact_cov", "center_cov"):
            if getattr(g, name) is not None:
                out[f"grasp{gi}_{name}"] = np.asarray(getattr(g, name))
    em = model.meta.get("error_model")
    if em:
        out["error_model"] = np.array([em[k] for k in ("white_m", "slow_m", "tau_s", "wobble_rad", "wobble_tau_s")])
    return out


#: phases that run in the estimator's worker threads (their peak memory cannot be taken alone)
_THREADED = ("_sum_segments",)


def _vm_hwm_mib() -> float:
    """The process's peak resident memory so far [MiB] (``VmHWM``)."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024


class _Peak:
    """The peak memory before a phase's first call and during that call alone (``VmHWM`` reset on entering it)."""

    def __init__(self) -> None:
        self.before = self.during = 0.0
        self.calls = 0

    def wrap(self, fn):
        @functools.wraps(fn)
        def inner(*a, **k):
            self.calls += 1
            if self.calls > 1:                   # the first call's figures only (a reset would mix the calls)
                return fn(*a, **k)
            self.before = _vm_hwm_mib()
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            try:
                return fn(*a, **k)
            finally:
                self.during = _vm_hwm_mib()
        return inner


def _run(path: str, out: str | None, profile: str | None, peak_of: str | None = None) -> None:
    import importlib

    from dualgrasp_fg.estimate.graph import estimate_graph

    with open(path, "rb") as f:
        job = pickle.load(f)
    peak = _Peak()
    if peak_of:
        where = [(m, a) for m, a in PHASES if a == peak_of and a not in _THREADED]
        if not where:
            raise SystemExit(f"--peak-of: {peak_of!r} is not a phase called from the estimator's thread "
                             f"({', '.join(a for _, a in PHASES if a not in _THREADED)})")
        mod = importlib.import_module(where[0][0])
        setattr(mod, peak_of, peak.wrap(getattr(mod, peak_of)))
    timer = _Timer()
    warnings.simplefilter("ignore")
    print("uptime before:", os.popen("uptime").read().strip(), flush=True)
    w0, c0 = time.perf_counter(), time.process_time()
    with _phases(timer):
        if profile:
            import cProfile

            pr = cProfile.Profile()
            pr.enable()
        model = estimate_graph(job["rec"], job["timeline"], job["offsets"], job["params"], filled=job["filled"])
        if profile:
            pr.disable()
            pr.dump_stats(profile)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    print(f"estimator: wall {wall:.2f} s, cpu {cpu:.2f} s, iterations {model.solver.iterations}, "
          f"solver.seconds {model.solver.seconds:.2f}")
    for name in timer.wall:
        print(f"  {name:28s} wall {timer.wall[name]:7.2f} s  cpu {timer.cpu[name]:7.2f} s  calls {timer.calls[name]}")
    print("uptime after:", os.popen("uptime").read().strip(), flush=True)
    if peak_of:
        print(f"peak memory before {peak_of}: {peak.before:.0f} MiB; during it: {peak.during:.0f} MiB")
    if out:
        np.savez(out, **_answers(model))


def _compare(a: str, b: str) -> None:
    A, B = np.load(a), np.load(b)
    worst = 0.0
    for k in sorted(set(A.files) | set(B.files)):
        if k not in A.files or k not in B.files:
            print(f"{k}: only in {'first' if k in A.files else 'second'}")
            continue
        x, y = A[k].astype(float), B[k].astype(float)
        if x.shape != y.shape:
            print(f"{k}: shapes {x.shape} and {y.shape}")
            continue
        fx, fy = np.isfinite(x), np.isfinite(y)
        if not np.array_equal(fx, fy):
            print(f"{k}: finite in different places ({int((fx != fy).sum())} entries)")
            worst = np.inf
            continue
        scale = max(float(np.abs(x[fx]).max(initial=0)), 1e-300)
        rel = float(np.abs(x[fx] - y[fx]).max(initial=0)) / scale
        worst = max(worst, rel) if not k.startswith("iter") else worst
        if rel > 1e-12 or k == "iterations":
            print(f"{k}: max relative difference {rel:.3g}" + (f" ({x} vs {y})" if x.size == 1 else ""))
    print(f"largest relative difference (of the largest entry): {worst:.3g} over {len(A.files)} arrays")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("save")
    s.add_argument("path")
    s.add_argument("--duration", type=float, default=120.0)
    r = sub.add_parser("run")
    r.add_argument("path")
    r.add_argument("--out")
    r.add_argument("--profile")
    r.add_argument("--peak-of", help="a phase whose own peak memory to print (VmHWM, Linux)")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = ap.parse_args(argv)
    if args.cmd == "save":
        _save(args.path, args.duration)
    elif args.cmd == "run":
        _run(args.path, args.out, args.profile, args.peak_of)
    else:
        _compare(args.a, args.b)
    return 0


if __name__ == "__main__":
    sys.exit(main())
