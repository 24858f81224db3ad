"""Benchmark campaigns: their definitions, their trials, and the serial and Dask runners.

A :class:`Campaign` is a list of independent *trials* (plain JSON-able dicts: object, seed, rate, ...) and the
name of the module-level function that runs one trial and returns rows of results. Because every trial is
seeded and independent, a campaign gives the same numbers run serially or spread over a Dask cluster
(:func:`run_campaign` with ``client=None`` or a ``distributed.Client``) — only wall times differ.

Campaigns (:func:`campaign`; ``quick=True`` gives a smaller version that finishes in minutes):

``paper``
    The paper's pose-error experiment (Section V-A): a bottle, >= 10 grasps, the default noise profile,
    10 seeds; worst and median final position and rotation errors of each method. The same seeds again with
    white diode noise only (the ``white`` preset: no slowly varying error, no hand wobble), svd and graph.
``sweep``
    Accuracy against the diode noise level (the default profile's sigma scaled) and against the sample rate
    (25 to 480 Hz).
``nees``
    Covariance honesty: the mean NEES of the final pose over >= 50 trials with its 95 % chi-square interval
    (:func:`dualgrasp_fg.evaluate.nees_interval`), with the graph told the simulated noise (``sigma`` 0.4 mm):
    white Gaussian diode noise only ("white"), and the same plus the hand's wobble ("gaussian"), each with
    and without the wobble knots; the realistic default profile with default parameters for contrast.
``honesty``
    The graph with nothing told: its final-pose covariance under the error model it measures from each recording
    (``NoiseParams.covariance="correlated"``), against the graph's own white-noise covariance on the same solves
    and the SVD baseline's accuracy: the default profile and the ``measured`` one (real mocap's diode errors), at
    120 Hz and 480 Hz (50 seeds from 2000 each).
``bound``
    The honesty campaign's trials (same seeds, profiles and rates) against the Cramér–Rao bound of the final pose
    under the simulator's true error model (:mod:`dualgrasp_fg.bench.bound`): each row gains the bound (its
    diagonal std, the centroid's position std, the rotation std), ``e^T CRB^-1 e`` of the method's final pose
    error and its final position and rotation errors over the bound's std; the bound's own time per trial.
``speed``
    Wall time and peak memory against recording length (30 s to 600 s at 480 Hz). Each reconstruction runs in
    a fresh Python process (``python -m dualgrasp_fg.bench --child``) so that its peak resident memory
    (``VmHWM`` of ``/proc/self/status``) is its own; the trials of this campaign run one at a time so that
    they do not share the CPU.

Where the trials come from: simulated recordings of ``drivers.sim.simulate``. The bench is not part of the
library core (``import dualgrasp_fg`` does not import it), so it is the one module of ``dualgrasp_fg/`` that
imports a driver: :func:`simulate_trial` imports ``drivers.sim`` explicitly when a trial runs (a trial's
``"simulator"`` key, ``"module:function"``, names another simulator). Dask (``distributed``) is the
``bench`` extra (``pip install 'dualgrasp_fg[bench]'``); only :func:`local_client` and :func:`connect` need it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..errors import DualgraspError

__all__ = [
    "CAMPAIGNS",
    "BenchError",
    "Campaign",
    "CampaignResult",
    "campaign",
    "subset",
    "run_campaign",
    "run_trials",
    "local_client",
    "connect",
    "machine_info",
    "accuracy_trial",
    "method_rows",
    "speed_trial",
    "simulate_trial",
    "TIMING_KEYS",
]

CAMPAIGNS: tuple[str, ...] = ("paper", "sweep", "nees", "honesty", "bound", "speed")

#: row keys that measure the machine rather than the method: they differ between runs, all else must not
TIMING_KEYS: frozenset[str] = frozenset({"seconds", "solver_seconds", "wall_s", "peak_rss_mb", "rss_before_mb",
                                         "rss_increase_mb", "worker", "crb_seconds",
                                         "sandwich_truth_seconds"})

METHODS = ("svd", "graph")

#: what to install for the Dask runners
BENCH_EXTRA = "pip install 'dualgrasp_fg[bench]'"


class BenchError(DualgraspError):
    """A campaign that cannot run: unknown name, unreachable scheduler, no simulator, no Dask."""


# -- campaign definitions ---------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Campaign:
    """A named list of independent trials and the function that runs each.

    - ``trials``: JSON-able dicts; each is passed whole to ``trial``.
    - ``trial``: ``"module:function"``, a module-level function ``f(spec) -> list[dict]`` (one row per method).
    - ``exclusive``: run one trial at a time (timing campaigns).
    - ``quick``: whether this is the quick variant.
    """

    name: str
    title: str
    trials: tuple[Mapping[str, Any], ...]
    trial: str = "dualgrasp_fg.bench:accuracy_trial"
    exclusive: bool = False
    quick: bool = False
    notes: str = ""


def _trials(base: Mapping[str, Any], **axes: Sequence[Any]) -> list[dict]:
    """The cross product of ``axes`` over ``base`` (in the order given)."""
    out = [dict(base)]
    for k, values in axes.items():
        out = [{**d, k: v} for d in out for v in values]
    return out


def campaign(name: str, quick: bool = False, seed_offset: int = 0) -> Campaign:
    """The campaign ``name`` (one of :data:`CAMPAIGNS`), full or ``quick``; ``seed_offset`` is added to every
    trial's seed: the same trials on recordings the campaign's figures were not measured on."""
    c = _campaign(name, quick)
    if not seed_offset:
        return c
    if int(seed_offset) != seed_offset or seed_offset < 0:
        raise BenchError(f"seed offset {seed_offset!r}: must be a whole number >= 0")
    trials = tuple(dict(t, seed=int(t["seed"]) + int(seed_offset)) for t in c.trials)
    return dataclasses.replace(c, trials=trials, title=f"{c.title} (seeds + {int(seed_offset)})")


def _campaign(name: str, quick: bool) -> Campaign:
    methods = list(METHODS)
    if name == "paper":
        seeds = range(4) if quick else range(10)
        rate = 60.0 if quick else 120.0
        base = dict(campaign="paper", object="bottle", grasps=10, noise="default", rate=rate,
                    methods=methods + ["graph+drift"])
        trials = _trials(base, seed=list(seeds))
        # the same recordings' demonstrations with white diode noise only (no slowly varying error, no wobble of
        # the hand inside a grasp): what the estimators reach when nothing the glove cannot see is in the data
        trials += _trials({**base, "noise": "white", "methods": methods}, seed=list(seeds))
        return Campaign("paper", "Final pose error, bottle, 10 grasps, default noise (paper Section V-A); "
                        "and with white diode noise only", tuple(trials), quick=quick)
    if name == "sweep":
        seeds = range(2) if quick else range(5)
        scales = (0.5, 1.0, 4.0) if quick else (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
        rates = (25.0, 120.0, 480.0) if quick else (25.0, 60.0, 120.0, 240.0, 480.0)
        noise_rate = 60.0 if quick else 120.0
        base = dict(campaign="sweep", object="bottle", grasps=10, noise="default", methods=methods)
        trials = _trials({**base, "axis": "noise", "rate": noise_rate}, noise_scale=list(scales), seed=list(seeds))
        trials += _trials({**base, "axis": "rate", "noise_scale": 1.0}, rate=list(rates),
                          seed=list(seeds[:1] if quick else seeds))
        return Campaign("sweep", f"Accuracy against diode noise level (x default sigma, {noise_rate:g} Hz) and sample rate",
                        tuple(trials), quick=quick)
    if name == "nees":
        n = 16 if quick else 60
        rate = 30.0 if quick else 120.0
        # the consistency test proper: the estimator told the simulated noise (the profiles' white diode noise,
        # 0.4 mm per axis), on data its model describes — rigid grasps (the default graph) on "white" (the
        # gaussian profile without the hand's wobble), the wobble knots (graph+drift) on "gaussian" (with it)
        told = {"sigma": 0.0004}
        base = dict(campaign="nees", object="bottle", grasps=10, rate=rate, graph_params=told)
        trials = _trials({**base, "noise": "white", "methods": ["graph", "graph+drift"]},
                         seed=list(range(1000, 1000 + n)))
        trials += _trials({**base, "noise": "gaussian", "methods": ["graph", "graph+drift"]},
                          seed=list(range(1000, 1000 + n)))
        # the realistic profile (bias, outliers, FSR noise) with every estimator as it comes, for contrast
        trials += _trials(dict(campaign="nees", object="bottle", grasps=10, rate=rate, noise="default",
                               methods=methods + ["graph+drift"]), seed=list(range(1000, 1000 + (4 if quick else 20))))
        return Campaign("nees", "Covariance honesty: mean NEES of the final pose, Gaussian noise only",
                        tuple(trials), quick=quick)
    if name == "honesty":
        n = 4 if quick else 50
        h_rates: tuple[float, ...] = (30.0,) if quick else (120.0, 480.0)
        trials = []
        for noise in ("default", "measured"):
            for rate in h_rates:
                base = dict(campaign="honesty", object="bottle", grasps=10, rate=rate, noise=noise, methods=methods)
                trials += _trials(base, seed=list(range(2000, 2000 + n)))
        return Campaign("honesty", "Covariance honesty and accuracy under the errors measured from each recording",
                        tuple(trials), quick=quick)
    if name == "bound":
        if quick:  # a few short trials: four grasps at 30 Hz
            trials = [dict(t, grasps=4) for t in campaign("honesty", quick=True).trials if t["seed"] < 2002]
        else:
            trials = [dict(t) for t in campaign("honesty").trials]
        trials = [{**t, "campaign": "bound"} for t in trials]
        return Campaign("bound", "The final pose against the Cramér–Rao bound of the simulator's true error model",
                        tuple(trials), trial="dualgrasp_fg.bench.bound:bound_trial", quick=quick)
    if name == "speed":
        durations = (15.0, 30.0) if quick else (30.0, 60.0, 120.0, 300.0, 600.0)
        base = dict(campaign="speed", object="bottle", noise="default", rate=480.0, seed=0, methods=methods,
                    launch_env=_launch_env())
        trials = _trials(base, duration=list(durations))
        return Campaign("speed", "Wall time and peak memory against recording length, 480 Hz",
                        tuple(trials), trial="dualgrasp_fg.bench:speed_trial", exclusive=True, quick=quick)
    raise BenchError(f"unknown campaign {name!r}; choose one of {', '.join(CAMPAIGNS)}")


def subset(c: Campaign, seeds: Sequence[int] | None = None, axis: str | None = None,
           keep: Callable[[Mapping[str, Any]], bool] | None = None, **overrides: Any) -> Campaign:
    """A smaller variant of ``c`` (for notebooks and tests): only the trials whose seed is in ``seeds``, whose
    ``axis`` (sweep) is ``axis`` and for which ``keep(trial)`` is true, with ``overrides`` (e.g. ``rate=60.0``)
    set in every trial except where that key is the trial's swept axis."""
    trials = [dict(t) for t in c.trials if (seeds is None or t.get("seed") in set(seeds))
              and (axis is None or t.get("axis") == axis) and (keep is None or keep(t))]
    for t in trials:
        for k, v in overrides.items():
            swept = {"noise": "noise_scale", "rate": "rate"}.get(t.get("axis", ""))
            if k != swept:
                t[k] = v
    return dataclasses.replace(c, trials=tuple(trials), quick=True,
                               notes=(c.notes + f" subset seeds={list(seeds) if seeds is not None else 'all'} "
                                      f"{overrides}").strip())


# -- trials -------------------------------------------------------------------------------------------------
def _resolve(path: str) -> Callable:
    mod, _, fn = path.partition(":")
    try:
        return getattr(importlib.import_module(mod), fn)
    except (ModuleNotFoundError, AttributeError) as exc:
        raise BenchError(f"cannot find {path!r} ({exc}); is the project installed (`make install`)?") from None


#: noise presets of the campaigns, used only where the simulator has no profile of that name (its own
#: ``NOISE_PROFILES`` win): the profile to start from and the fields set on top of it. ``gaussian``: white Gaussian diode noise of the default sigma (0.4 mm per axis) and
#: nothing else — no bias, occlusion, dropouts, outliers, hand drift or FSR noise — the case in which an
#: honest covariance must give NEES ~ chi-square(6).
NOISE_PRESETS: dict[str, dict[str, Any]] = {
    "gaussian": {"noise": "noise-free", "diode_sigma": 0.0004},
    # the simulator's "gaussian" profile without the hand's wobble inside a grasp: white diode noise the only
    # error of anything (occlusion and dropouts stay: which diodes are seen is not noise)
    "white": {"noise": "gaussian", "hand_drift": 0.0},
}


def _simulator(spec: Mapping[str, Any]) -> tuple[str, Callable, Mapping[str, Any] | None]:
    """``(name, simulate, NOISE_PROFILES or None)`` of the trial's simulator: ``drivers.sim`` unless the
    trial's ``"simulator"`` names another (``"module:function"``)."""
    if "simulator" not in spec:
        try:
            import drivers.sim as sim
        except ModuleNotFoundError as exc:
            raise BenchError(f"cannot import the simulator drivers.sim ({exc}); is the project installed "
                             "(`make install`)?") from None
        return "drivers.sim:simulate", sim.simulate, getattr(sim, "NOISE_PROFILES", None)
    sim_path = str(spec["simulator"])
    simulate = _resolve(sim_path)
    return sim_path, simulate, getattr(importlib.import_module(sim_path.partition(":")[0]), "NOISE_PROFILES", None)


def simulate_trial(spec: Mapping[str, Any]):
    """The simulated recording of one trial.

    ``spec`` keys: ``object``, ``seed``, ``rate``, ``grasps``, ``duration`` (optional), ``noise`` (a profile
    name of the simulator or of :data:`NOISE_PRESETS`), ``noise_scale`` (optional: the diode noise — white
    sigma and slowly varying bias — multiplied by it; occlusion, dropouts, outliers and the FSR stay as in the
    profile) and ``simulator`` (optional, ``"module:function"``; default ``drivers.sim:simulate``).
    """
    sim_path, simulate, profiles = _simulator(spec)
    noise = spec.get("noise", "default")
    over: dict[str, Any] = {}
    if noise in NOISE_PRESETS and noise not in (profiles or {}):  # the simulator's own profile wins
        over = {k: v for k, v in NOISE_PRESETS[noise].items() if k != "noise"}
        noise = NOISE_PRESETS[noise]["noise"]
    scale = spec.get("noise_scale")
    if scale is not None and float(scale) != 1.0:
        if profiles is None or noise not in profiles:
            raise BenchError(f"{sim_path}: no noise profile {noise!r} to scale")
        p = profiles[noise]
        over["diode_sigma"] = float(over.get("diode_sigma", p.diode_sigma)) * float(scale)
        over["diode_bias_sigma"] = float(over.get("diode_bias_sigma", p.diode_bias_sigma)) * float(scale)
    kw = dict(object_name=spec.get("object", "bottle"), seed=int(spec["seed"]), rate=float(spec.get("rate", 480.0)),
              noise=noise, **over)
    if spec.get("grasps") is not None:
        kw["grasps"] = int(spec["grasps"])
    if spec.get("duration") is not None:
        kw["duration"] = float(spec["duration"])
    return simulate(**kw)


def _flat_spec(spec: Mapping[str, Any]) -> dict:
    return {k: (json.dumps(v, sort_keys=True) if isinstance(v, Mapping) else v) for k, v in spec.items()
            if k not in ("methods", "simulator")}


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".replace("\n", " ")[:400]


def accuracy_trial(spec: Mapping[str, Any]) -> list[dict]:
    """Simulate one recording and reconstruct it with every method of ``spec["methods"]``; one row each.

    A row is the flattened spec, ``method``, every metric of :func:`dualgrasp_fg.evaluate.evaluate`, the
    number of grasps estimated, and ``error`` (None, or the one-line reason the method failed).
    """
    return method_rows(spec)


def method_rows(spec: Mapping[str, Any], extra: Callable[[Any, Any, dict], dict] | None = None) -> list[dict]:
    """:func:`accuracy_trial`'s rows, each with ``extra(rec, reconstruction, row)``'s columns added where given (a
    campaign's own figures of each model, e.g. the ``bound`` campaign's). A failure of ``extra`` keeps the row's
    metrics and names itself in ``error``."""
    from ..evaluate import METRIC_KEYS

    base = _flat_spec(spec)
    rows = []
    try:
        rec = simulate_trial(spec)
    except Exception as exc:  # a trial that cannot be simulated is a failed row per method, not a dead campaign
        return [{**base, "method": m, **{k: None for k in METRIC_KEYS}, "error": "simulate: " + _error_text(exc)}
                for m in spec.get("methods", METHODS)]
    timeline = None
    if spec.get("timeline") == "truth":
        from ..timeline import timeline_from_truth

        timeline = timeline_from_truth(rec)
    for method in spec.get("methods", METHODS):
        row = {**base, "method": method, "frames": rec.n_frames}
        try:
            r = _method_row(spec, rec, method, timeline, row)
        except Exception as exc:
            row.update({k: None for k in METRIC_KEYS})
            row["error"] = _error_text(exc)
            rows.append(row)
            continue
        if extra is not None:
            try:
                row.update(extra(rec, r, row))
            except Exception as exc:
                row["error"] = _error_text(exc)
        rows.append(row)
    return rows


def _method_row(spec, rec, method: str, timeline, row: dict):
    """Reconstruct ``rec`` with ``method`` and fill ``row`` with its metrics; the reconstruction."""
    from ..evaluate import evaluate
    from ..pipeline import method_and_params, reconstruct

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        base_method, est_params = method_and_params(method)
        if base_method == "graph" and spec.get("graph_params"):
            # the trial sets some of the graph's parameters (e.g. the noise it is told)
            from ..estimate.graph import GraphParams

            est_params = (est_params or GraphParams()).with_(**dict(spec["graph_params"]))
        r = reconstruct(rec, base_method, timeline=timeline, estimator_params=est_params)
    row["warnings"] = len(caught)
    m = evaluate(r.model, rec, timeline=r.timeline, calibration_offsets=r.offsets if r.calibration is not None else None,
                 contacts=r.timeline.contacts)
    m.pop("method", None)
    row.update(m)
    row.update(_error_model_columns(r.model, rec, r.timeline))
    row.update(n_grasps=len(r.model.grasps), n_true_grasps=len(rec.truth.grasps),
               iterations=int(r.model.solver.iterations), solver_seconds=_fin(r.model.solver.seconds),
               error=None)
    return r


def _error_model_columns(model, rec, timeline) -> dict:
    """A graph model's measured error model (``meta["error_model"]``) and the final pose's NEES under the graph's
    own white-noise covariance beside the default correlated one (empty for other models)."""
    import numpy as np

    from ..evaluate import evaluate

    em = (model.meta or {}).get("error_model")
    if not em:
        return {}
    out = {"em_white_mm": em["white_m"] * 1e3, "em_slow_mm": em["slow_m"] * 1e3, "em_tau_s": em["tau_s"],
           "em_wobble_mrad": em["wobble_rad"] * 1e3, "em_wobble_tau_s": em["wobble_tau_s"]}
    white = em.get("white_final_covariance")
    if white is not None:
        cov = np.array(model.covariance, copy=True)
        cov[-1] = np.asarray(white, float)
        out["final_pose_nees_white"] = evaluate(dataclasses.replace(model, covariance=cov), rec,
                                                timeline=timeline)["final_pose_nees"]
    return out


def _fin(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _rss_now_mb() -> float | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


def _peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB.

    On Linux, ``VmHWM`` of ``/proc/self/status``: it belongs to the address space, which ``execve`` makes
    anew — unlike ``getrusage().ru_maxrss``, which Linux carries across ``execve`` from the forking parent
    (a child of a big worker would report the worker's peak).
    """
    import resource

    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20


def _child_main() -> int:
    """``python -m dualgrasp_fg.bench --child``: one timed reconstruction of a saved recording.

    Reads ``{"path": ..., "method": ...}`` as JSON on stdin, writes one JSON object on stdout: wall time,
    peak RSS of this process, RSS just before the reconstruction, and the accuracy metrics.
    """
    job = json.loads(sys.stdin.read())
    from ..evaluate import evaluate
    from ..io import load_recording
    from ..pipeline import method_and_params, reconstruct

    warnings.simplefilter("ignore")  # the parent reads stdout; warnings are counted by the accuracy campaigns
    rec = load_recording(job["path"])
    before = _rss_now_mb()
    base_method, est_params = method_and_params(job["method"])
    t0 = time.perf_counter()
    r = reconstruct(rec, base_method, estimator_params=est_params)
    wall = time.perf_counter() - t0
    peak = _peak_rss_mb()
    m = evaluate(r.model, rec)
    out = {"wall_s": wall, "peak_rss_mb": peak, "rss_before_mb": before,
           "rss_increase_mb": None if before is None else peak - before,
           "solver_seconds": _fin(r.model.solver.seconds), "iterations": int(r.model.solver.iterations),
           "converged": bool(r.model.solver.converged), "final_position_error_m": m["final_position_error_m"],
           "final_rotation_error_deg": m["final_rotation_error_deg"], "n_grasps": len(r.model.grasps)}
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


#: environment variables a Dask nanny sets in its workers (``distributed.nanny.pre-spawn-environ``: one BLAS
#: thread, an aggressive ``malloc`` trim) that would otherwise pass to the timed child process, where they
#: slow the solve (fewer BLAS threads, memory handed back to the system and requested again)
_NANNY_ENV = ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


#: the launching process's values of :data:`_NANNY_ENV`, taken when this module is first imported: a
#: ``LocalCluster`` started in this process writes the nanny's values into ``os.environ`` of the *parent* too,
#: and ``dualgrasp bench`` defines its campaigns after starting the cluster
_ENV_AT_IMPORT = {k: os.environ.get(k) for k in _NANNY_ENV}


def _launch_env() -> dict[str, str | None]:
    """The launching process's values of :data:`_NANNY_ENV` (as at this module's import, before any local
    Dask cluster changed them), carried in the speed trials' specs."""
    return dict(_ENV_AT_IMPORT)


def _child_env(spec: Mapping[str, Any]) -> dict[str, str]:
    """The timed child's environment: the worker's, with the nanny's settings replaced by the values of the
    process that defined the campaign (``spec["launch_env"]``), so that a reconstruction is timed as a user's
    shell would run it."""
    env = {**os.environ, "MPLBACKEND": "Agg"}
    orig = spec.get("launch_env")
    if orig is not None:
        for k in _NANNY_ENV:
            if orig.get(k) is None:
                env.pop(k, None)
            else:
                env[k] = str(orig[k])
    return env


def speed_trial(spec: Mapping[str, Any]) -> list[dict]:
    """Simulate one recording, save it, and time each method's reconstruction in a fresh process (whose
    environment is the launching shell's as far as threads and ``malloc`` go: :func:`_child_env`)."""
    from ..io import save_recording

    base = _flat_spec(spec)
    methods = spec.get("methods", METHODS)
    try:
        t0 = time.perf_counter()
        rec = simulate_trial(spec)
        sim_s = time.perf_counter() - t0
    except Exception as exc:
        return [{**base, "method": m, "error": "simulate: " + _error_text(exc)} for m in methods]
    rows = []
    with tempfile.TemporaryDirectory(prefix="dualgrasp-bench-") as tmp:
        path = Path(tmp) / "trial.h5"
        save_recording(rec, path)
        for method in methods:
            row = {**base, "method": method, "frames": rec.n_frames, "simulate_s": sim_s}
            proc = subprocess.run(
                [sys.executable, "-m", "dualgrasp_fg.bench", "--child"],
                input=json.dumps({"path": str(path), "method": method}), capture_output=True, text=True,
                env=_child_env(spec),
            )
            if proc.returncode == 0:
                row.update(json.loads(proc.stdout.strip().splitlines()[-1]), error=None)
            else:
                last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
                row["error"] = f"child exit {proc.returncode}: {last}"[:400]
            rows.append(row)
    return rows


# -- running ------------------------------------------------------------------------------------------------
def _distributed():
    """The ``distributed`` module, or a :class:`BenchError` that says how to install it."""
    try:
        import distributed
    except ImportError:
        raise BenchError(f"the Dask runners need Dask, which is not installed: {BENCH_EXTRA} "
                         "(or run the trials in this process with --serial)") from None
    return distributed


@contextlib.contextmanager
def local_client(workers: int | None = None) -> Iterator[Any]:
    """A Dask ``Client`` on a fresh ``LocalCluster`` of ``workers`` single-threaded processes on 127.0.0.1.

    No dashboard is served; everything listens on loopback only.
    """
    dd = _distributed()
    Client, LocalCluster = dd.Client, dd.LocalCluster

    n = workers or max(1, os.cpu_count() or 1)
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, silence_logs=40) as cluster, Client(cluster) as client:
        yield client


@contextlib.contextmanager
def connect(address: str, timeout: float = 10.0) -> Iterator[Any]:
    """A Dask ``Client`` on an existing scheduler at ``address`` (``tcp://host:port``)."""
    Client = _distributed().Client
    try:
        client = Client(address, timeout=timeout)
    except (OSError, TimeoutError) as exc:
        raise BenchError(f"cannot reach the Dask scheduler at {address} ({exc}); start one (`dask scheduler`, "
                         "`dask worker ADDRESS`) or leave out --scheduler to use a local cluster") from None
    try:
        yield client
    finally:
        client.close()


def run_trials(fn: str | Callable, trials: Sequence[Mapping[str, Any]], *, client=None, progress: bool = False,
               exclusive: bool = False, desc: str = "",
               on_result: Callable[[int, list[dict]], None] | None = None) -> list[list[dict]]:
    """Run ``fn(trial)`` for every trial, serially (``client=None``) or on a Dask client; results in trial order.

    ``fn`` is a callable or ``"module:function"``; ``exclusive`` keeps at most one trial in flight;
    ``on_result(index, rows)`` is called as each trial finishes (e.g. to keep partial results of a long run).
    """
    f = _resolve(fn) if isinstance(fn, str) else fn
    trials = [dict(t) for t in trials]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(trials), desc=desc or "trials", leave=False, file=sys.stderr)
    results: list[list[dict] | None] = [None] * len(trials)

    def done(i: int, rows: list[dict]) -> None:
        results[i] = rows
        if on_result is not None:
            on_result(i, rows)
        if bar is not None:
            bar.update(1)

    try:
        if client is None:
            for i, t in enumerate(trials):
                done(i, f(t))
        else:
            import uuid

            from distributed import as_completed

            run = uuid.uuid4().hex[:8]  # a fresh key per run: never a cached result of an earlier run
            keys = [f"{getattr(f, '__name__', 'trial')}-{desc}-{i}-{_spec_token(t)}-{run}" for i, t in enumerate(trials)]
            if exclusive:
                for i, t in enumerate(trials):
                    done(i, client.submit(f, t, key=keys[i], pure=False).result())
            else:
                futs = {client.submit(f, t, key=keys[i], pure=False): i for i, t in enumerate(trials)}
                for fut in as_completed(futs):
                    done(futs[fut], fut.result())
    finally:
        if bar is not None:
            bar.close()
    return [r for r in results if r is not None]


def _spec_token(spec: Mapping) -> str:
    import hashlib

    return hashlib.sha1(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:10]


@dataclasses.dataclass(frozen=True)
class CampaignResult:
    """What :func:`run_campaign` produced: every row, the summary rows, and where and how long it ran."""

    campaign: Campaign
    rows: tuple[dict, ...]
    summary: tuple[dict, ...]
    seconds: float
    executor: str
    machine: Mapping[str, Any]

    @property
    def failures(self) -> list[dict]:
        return [r for r in self.rows if r.get("error")]


def run_campaign(c: Campaign, *, client=None, progress: bool = False,
                 partial: str | Path | None = None) -> CampaignResult:
    """Run every trial of ``c`` (serially, or on ``client``) and summarise it.

    ``partial``: a JSON-lines file to which each trial's rows are appended as it finishes, so that a long
    campaign that is stopped keeps what it measured.
    """
    from ..model import jsonable
    from .report import summarize

    t0 = time.perf_counter()
    on_result = None
    if partial is not None:
        partial = Path(partial)
        partial.parent.mkdir(parents=True, exist_ok=True)
        partial.write_text("")

        def on_result(i, rows):
            with partial.open("a") as fh:
                for r in rows:
                    fh.write(json.dumps(jsonable({"trial": i, **r})) + "\n")

    nested = run_trials(c.trial, c.trials, client=client, progress=progress, exclusive=c.exclusive, desc=c.name,
                        on_result=on_result)
    rows = tuple(r for rs in nested for r in rs)
    executor = "serial" if client is None else f"dask {getattr(client, 'scheduler', None) and client.scheduler.address}"
    return CampaignResult(c, rows, tuple(summarize(c.name, rows)), time.perf_counter() - t0, executor, machine_info())


def machine_info() -> dict:
    """The machine a campaign ran on: CPU model, cores, memory, Python, library versions."""
    cpu = platform.processor() or ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 2**20, 1)
    vers = {}
    for mod in ("numpy", "scipy", "distributed"):
        with contextlib.suppress(Exception):
            vers[mod] = importlib.import_module(mod).__version__
    with contextlib.suppress(Exception):
        from importlib.metadata import version

        vers["gtsam"] = version("gtsam")
    from .. import __version__

    commit = None
    with contextlib.suppress(Exception):
        root = Path(__file__).resolve().parents[2]
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=5).stdout.strip() or None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        if commit and dirty:
            commit += " (with uncommitted changes)"
    return {"cpu": cpu, "git_commit": commit, "cores": os.cpu_count(), "memory_gib": mem, "python": platform.python_version(),
            "platform": platform.platform(), "dualgrasp_fg": __version__, **vers}
