"""Where does a live window's time go? CPU time per part of the window solve, in ms per window (= per 0.1 s of data).

    PYTHONPATH=$PWD nice -n 10 .venv/bin/python benchmarks/bench_live_profile.py [--object bottle] [--seed 0] \
        [--rate 960] [--seconds 15]

Simulates ``drivers.sim.simulate(object, seed, duration=60, rate)`` (the recording of ``bench_live.py``), feeds its
first ``--seconds`` to the live estimator directly (48 frames at a time, its own FSR front end, no LSL, no
``finish()``) under cProfile with the thread's CPU clock (``time.thread_time``), and prints the cumulative CPU
time of each part: the Gauss-Newton builds, line-search costs and factorisations, the marginalisation, the
correlated errors' propagation and its pieces, the window input, the front end. cProfile adds its own overhead
(some 10-20 %, more on code of many small numpy calls than on a few large ones); the machine's load average is
printed before and after (CPU times rise with it too).

``--coarse``: no profiler; each part's function is wrapped with a thread-CPU timer instead (the same parts, without
cProfile's per-call overhead), and the window solves' own mean (``LiveStats.update_cpu_seconds_mean``) is printed.
``--plain``: no instrumentation at all, that mean and the busy CPU alone (what a run without any sees).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

#: (label, file, function, caller file or None, caller function): cumulative time of the function (as called there);
#: ``a|b``: either name (the larger; ``system`` builds through ``_system``, older checkouts have ``system`` alone)
PARTS = [
    ("window solve, total", "live.py", "_solve_window", None, None),
    ("  Gauss-Newton: information and gradient", "_live_window.py", "system|_system", None, None),
    ("  Gauss-Newton: line-search costs", "_live_window.py", "cost", None, None),
    ("  Gauss-Newton: factorisation and step", "_live_window.py", "spd_solve", "_live_window.py", "solve"),
    ("  Gauss-Newton: (dense path) factorisation and step", "_live_window.py", "_spd_solve", "_live_window.py", "solve"),
    ("  marginalisation, ended diodes' covariances", "live.py", "_marginalise_window", None, None),
    ("  error propagation, total", "_live_errors.py", "window", None, None),
    ("    rows of H^-1 and sighting maps", "_live_errors.py", "window_terms", None, None),
    ("    the diodes' slow part", "_live_errors.py", "_slow", None, None),
    ("      of which the Toeplitz pass", "_live_errors.py", "_toeplitz", None, None),
    ("    the wobble", "_live_errors.py", "_wobble", None, None),
    ("  window input, initial poses", "live.py", "_window_input", None, None),
    ("FSR front end", "_live_front.py", "push", None, None),
    ("per-frame bookkeeping", "live.py", "_frame", None, None),
]


def _part(stats: dict, file: str, name: str, cfile: str | None, cname: str | None) -> float:
    best = 0.0
    for (f, _, fn), v in stats.items():
        if not (f.endswith(file) and fn in name.split("|")):
            continue
        if cfile is None:
            best = max(best, v[3])
        else:
            best = max(best, sum(cv[3] for (cf, _, cfn), cv in v[4].items() if cf.endswith(cfile) and cfn == cname))
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--object", default="bottle")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=960.0)
    ap.add_argument("--seconds", type=float, default=15.0, help="seconds of the recording fed (default 15)")
    ap.add_argument("--coarse", action="store_true", help="thread-CPU timers on the parts instead of cProfile")
    ap.add_argument("--plain", action="store_true", help="no instrumentation: the window solves' own CPU figures")
    a = ap.parse_args(argv)
    if a.coarse or a.plain:
        return _coarse(a)
    from drivers.sim import simulate
    from dualgrasp_fg.estimate.live import LiveReconstructor

    rec = simulate(a.object, seed=a.seed, duration=60.0, rate=a.rate)
    n = min(rec.n_frames, int(round(a.seconds * rec.rate)))
    live = LiveReconstructor(rate=rec.rate)
    prof = cProfile.Profile(time.thread_time)
    load = os.getloadavg()
    prof.enable()
    for s in range(0, n, 48):
        live.push(rec.t[s:s + 48], rec.diodes[s:s + 48], rec.fsr[s:s + 48])
    prof.disable()
    st = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    w = max(live.stats.updates, 1)
    print(f"{a.object} seed {a.seed}, {a.rate:g} Hz, first {n / rec.rate:g} s: {live.stats.updates} windows, "
          f"at most {live.stats.window_dofs_max} unknowns; load average {load[0]:.2f} -> {os.getloadavg()[0]:.2f}")
    for label, *where in PARTS:
        v = _part(st, *where)
        if v or "dense" not in label:
            print(f"{label:55s} {v:7.2f} s CPU  {1e3 * v / w:7.1f} ms per window")
    return 0


def _coarse(a) -> int:
    """The parts' thread CPU time from timers wrapped around their functions (no profiler; a part named with a
    caller is timed wherever it is called, and a call nested in one of the same part is not counted twice)."""
    import functools
    import importlib

    from drivers.sim import simulate
    from dualgrasp_fg.estimate.live import LiveReconstructor

    spent: dict[str, float] = {}
    depth: dict[str, int] = {}
    undo = []
    for label, file, name, _, _ in PARTS:
        if "dense" in label or a.plain:
            continue
        mod = importlib.import_module("dualgrasp_fg.estimate." + file[:-3])
        found = [(c, nm) for nm in name.split("|") for c in vars(mod).values()
                 if isinstance(c, type) and c.__module__ == mod.__name__ and nm in vars(c)]
        found += [(mod, nm) for nm in name.split("|") if callable(vars(mod).get(nm))]
        for owner, nm in found:
            f = vars(owner)[nm]

            def timed(*args, _f=f, _label=label, **kw):
                d = depth.get(_label, 0)
                depth[_label] = d + 1
                c = time.thread_time()
                try:
                    return _f(*args, **kw)
                finally:
                    depth[_label] = d
                    if d == 0:
                        spent[_label] = spent.get(_label, 0.0) + time.thread_time() - c

            setattr(owner, nm, functools.wraps(f)(timed))
            undo.append((owner, nm, f))
    try:
        rec = simulate(a.object, seed=a.seed, duration=60.0, rate=a.rate)
        n = min(rec.n_frames, int(round(a.seconds * rec.rate)))
        live = LiveReconstructor(rate=rec.rate)
        load = os.getloadavg()
        for s in range(0, n, 48):
            live.push(rec.t[s:s + 48], rec.diodes[s:s + 48], rec.fsr[s:s + 48])
    finally:
        for owner, name, f in undo:
            setattr(owner, name, f)
    st = live.stats
    w = max(st.updates, 1)
    print(f"{a.object} seed {a.seed}, {a.rate:g} Hz, first {n / rec.rate:g} s: {st.updates} windows, at most "
          f"{st.window_dofs_max} unknowns; load average {load[0]:.2f} -> {os.getloadavg()[0]:.2f}; "
          f"{'no instrumentation' if a.plain else 'no profiler'}: "
          f"window solves {1e3 * st.update_cpu_seconds_mean:.1f} ms CPU mean per window, busy CPU "
          f"{st.busy_cpu_seconds:.2f} s")
    for label, *_ in PARTS:
        if label in spent:
            print(f"{label:55s} {spent[label]:7.2f} s CPU  {1e3 * spent[label] / w:7.1f} ms per window")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
