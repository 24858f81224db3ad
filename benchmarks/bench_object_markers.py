"""Markers on the object (issue 17, point 2): the final pose with and without the object markers' factors.

    .venv/bin/python benchmarks/bench_object_markers.py                          # bottle, 10 grasps, 120 Hz, seeds 20-29
    .venv/bin/python benchmarks/bench_object_markers.py --seeds 20 21 --markers 3 --json out.json

Each recording is ``drivers.sim.simulate(object, seed, rate, grasps=10)`` (default noise; ``--noise`` another
profile, for the diodes and the simulator's markers alike) with ``--markers``
markers fixed on the object, placed and seen by the simulator (``simulate(..., object_markers=N)``); with
``--source helper`` (implied by ``--marker-noise white``) :func:`add_object_markers` instead puts them
on the object's surface the way the simulator does (farthest-point sampling of the surface, 5 mm off it) and
sees them with the default profile's diode errors (white ``diode_sigma`` plus the Gauss-Markov slow part
``diode_bias_sigma``, ``diode_bias_tau``; ``--marker-noise white``: the white part only), every frame, without
occlusion, dropouts or outliers.

Every recording is reconstructed by the whole pipeline (conditioning, FSR timeline, calibration; features off)
four times: graph and svd, each with the markers (``NoiseParams.object_markers`` / ``SVDParams.object_markers``
on) and without (off; ``--use on`` / ``off``: one of them only; ``--marker-sigma MM`` or ``measured``: the graph's
``object_marker_sigma``, fixed or :func:`dualgrasp_fg.estimate._graph_markers.measured_marker_sigma` of the
recording). Printed per seed and summarised (median and worst over the seeds): the final pose's
position error (mm, at the contact centroid) and rotation error (deg), and the graph's final-pose NEES (6 dof;
an honest covariance gives 6 on average) with the rotation standard deviation its covariance expects. Target (issue 17): graph worst <= 0.5 mm and <= 0.3 deg with 3 markers.
Not a test: 40 reconstructions take a few minutes.

The Cramér–Rao bound (``--bound``, :mod:`dualgrasp_fg.bench.bound`): every row also gets the bound of its final
pose under the simulator's true error model — with the markers where the row's solve used them (each marker a
deterministic point in the object frame and a track of its own with the diodes' white and AR(1) slow error), without
them where not — over the model's own held frames: its position and rotation std (``crb_pos_mm``, ``crb_rot_deg``:
the RMS error an efficient unbiased estimator would make), the row's errors over them, and ``crb_whitened``
(``e^T CRB^-1 e``: 6 on average for an efficient estimator). Summarised per method: RMS error over RMS bound std,
the mean of ``crb_whitened``, and the bound's own worst over the seeds (``xi ~ N(0, CRB)`` per seed, drawn
:data:`DRAWS` times: its expected worst and the chance that all seeds meet the target). ``--bound-only``: the bound
alone, no reconstruction, over each recording's true held frames (the truth's first grasp start to last grasp end,
:func:`dualgrasp_fg.timeline.timeline_from_truth`); with ``--bound-marker-noise W,S`` (mm) the bound gives the
markers white ``W`` and slow ``S`` std per axis instead of the simulator's (the same sightings: a what-if);
``--bound-static``: the bound of an oracle told the frames in which the object rests (:func:`tie_static`);
``--from-json FILE``: the summary of an earlier run's rows (those of ``--seeds``) without running::

    .venv/bin/python benchmarks/bench_object_markers.py --seeds 20 21 ... --use on --bound
    .venv/bin/python benchmarks/bench_object_markers.py --bound-only --markers 6 --bound-marker-noise 0.4,0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim import simulate
from drivers.sim.markers import place_markers
from drivers.sim.noise import NOISE_PROFILES, get_profile
from drivers.sim.objects import OBJECTS
from dualgrasp_fg import evaluate as ev
from dualgrasp_fg.bench import bound as bd
from dualgrasp_fg.estimate._graph_markers import measured_marker_sigma
from dualgrasp_fg.estimate.graph import GraphParams
from dualgrasp_fg.estimate.svd import SVDParams
from dualgrasp_fg.geometry import hat, inverse_pose
from dualgrasp_fg.pipeline import reconstruct


def place_on_surface(object_name: str, n: int, seed: int) -> np.ndarray:
    """``[n, 3]`` well-spread markers on the object's surface (body frame, m), placed as the simulator places
    them (:func:`drivers.sim.markers.place_markers`) from the bench's own random stream."""
    return place_markers(OBJECTS[object_name], n, np.random.default_rng([seed, 11]))[0]


def add_object_markers(rec, markers_body: np.ndarray, seed: int, noise: str = "default", slow: bool = True):
    """``rec`` with markers fixed on the object at ``markers_body`` ``[M, 3]`` (body frame): seen every frame at
    ``world_T_object @ m`` plus the profile's diode errors (white and first-order Gauss-Markov, stationary from
    the first frame; ``slow=False``: the white part only), named ``OBJ1..OBJ<M>`` in the layout, their places in
    ``truth.object_markers``."""
    prof = get_profile(noise)
    if not slow:
        prof = dataclasses.replace(prof, diode_bias_sigma=0.0)
    rng = np.random.default_rng([seed, 12])
    T = np.asarray(rec.truth.world_T_object, dtype=np.float64)
    z = np.einsum("tij,mj->tmi", T[:, :3, :3], markers_body) + T[:, None, :3, 3]
    dt = float(np.median(np.diff(rec.t)))
    phi = float(np.exp(-dt / prof.diode_bias_tau))
    drive = rng.standard_normal(z.shape) * prof.diode_bias_sigma * np.sqrt(1 - phi * phi)
    drive[0] = rng.standard_normal(z.shape[1:]) * prof.diode_bias_sigma          # stationary start
    slow = lfilter([1.0], [1.0, -phi], drive, axis=0)
    z = z + slow + prof.diode_sigma * rng.standard_normal(z.shape)
    names = tuple((f"OBJ{j + 1}",) for j in range(markers_body.shape[0]))
    return dataclasses.replace(rec, layout=dataclasses.replace(rec.layout, object_markers=names), object_markers=z,
                               truth=dataclasses.replace(rec.truth, object_markers=np.asarray(markers_body)))


def recording(object_name: str, seed: int, rate: float, grasps: int, n_markers: int, source: str,
              slow: bool = True, noise: str = "default"):
    """The simulated recording with its object markers, and where they came from (``"sim"`` or ``"helper"``):
    the simulator's own unless asked otherwise or for white-only marker errors, which only the helper makes.
    ``noise``: the simulator's profile (diodes and the simulator's markers alike)."""
    if source == "sim" and not slow:
        raise SystemExit("--marker-noise white needs --source helper (the simulator's markers have the slow part)")
    if source == "sim" or (source == "auto" and slow):
        return simulate(object_name, seed=seed, rate=rate, grasps=grasps, noise=noise, object_markers=n_markers), "sim"
    rec = simulate(object_name, seed=seed, rate=rate, grasps=grasps, noise=noise)
    return add_object_markers(rec, place_on_surface(object_name, n_markers, seed), seed, slow=slow), "helper"


#: draws of the bound's worst over the seeds
DRAWS = 4000
#: issue 17's target for the graph's worst final-pose error with 3 markers: mm, deg
TARGET = (0.5, 0.3)


def run_one(rec, method: str, use_markers: bool, marker_sigma=None):
    """``(row, reconstruction)`` of one method on one recording, markers on or off; ``marker_sigma``: the graph's
    ``object_marker_sigma`` (m; None: its default)."""
    params = (GraphParams().with_(object_markers=use_markers, object_marker_sigma=marker_sigma) if method == "graph"
              else SVDParams(object_markers=use_markers))
    t0 = time.perf_counter()
    r = reconstruct(rec, method, features=False, estimator_params=params)
    m = ev.evaluate(r.model, rec)
    cov = r.model.covariance
    rot_sd = (float(np.degrees(np.sqrt(np.trace(np.asarray(cov[-1])[:3, :3])))) if cov is not None else None)
    return {"method": method, "markers": use_markers, "seconds": time.perf_counter() - t0,
            "pos_mm": 1e3 * m["final_position_error_m"], "rot_deg": m["final_rotation_error_deg"],
            "nees": m.get("final_pose_nees"), "rot_sd_deg": rot_sd}, r


def tie_static(prob: bd.BoundProblem, rec, first: int, last: int) -> tuple[bd.BoundProblem, int]:
    """``(problem, n)``: ``prob`` with one pose unknown for each run of frames over which the true object does not
    move (``n`` frames join their predecessor's pose): the bound of an estimator told where the object rests
    (on the table before the first lift and after the last put-down), which may then average those frames'
    sightings. An oracle's bound, below the per-frame one; not a bound for an estimator not told it."""
    W = np.asarray(rec.truth.world_T_object, float)[first:last + 1]
    moved = np.r_[0, np.any(np.diff(W, axis=0) != 0, axis=(1, 2)).astype(int)]
    g = np.cumsum(moved)
    return dataclasses.replace(prob, pose=g[prob.tick - first] - 1, n_pose=int(g[-1]), final=int(g[-1]) - 1), \
        int(np.sum(moved[1:] == 0))


def bound_of(rec, first: int, last: int, markers: bool, marker_noise=None, static: bool = False) -> dict:
    """The CRB columns of the final pose of frames ``first..last``: ``crb_pos_mm``, ``crb_rot_deg`` (the bound's
    RMS errors), the 6x6 bound ``crb`` and ``crb_map`` (the 3x6 map from the pose error to the position error at
    the true contacts' centroid, where ``pos_mm`` is taken). ``static``: the oracle bound of :func:`tie_static`."""
    W0 = np.asarray(rec.truth.world_T_object, float)[first]
    c = W0[:3, :3] @ ev.true_contact_centroid(rec.truth) + W0[:3, 3]
    A = np.hstack([-hat(c), np.eye(3)])
    t0 = time.perf_counter()
    prob, info = bd.bound_problem(rec, first, last, markers=markers, marker_noise=marker_noise)
    tied = 0
    if static:
        prob, tied = tie_static(prob, rec, first, last)
    P = bd.crb_sparse(prob)
    return {"crb_pos_mm": 1e3 * float(np.sqrt(np.trace(A @ P @ A.T))),
            "crb_rot_deg": float(np.degrees(np.sqrt(np.trace(P[:3, :3])))), "crb_seconds": time.perf_counter() - t0,
            "crb_marker_sightings": info["marker_sightings"], "crb_static_frames": tied, "crb": P.tolist(),
            "crb_map": A.tolist()}


def against_bound(row: dict, crb: dict, model, rec) -> dict:
    """The row's errors over the bound's std and ``crb_whitened`` (``e^T CRB^-1 e`` of its final pose)."""
    W = np.asarray(rec.truth.world_T_object, float)
    first, last = int(model.frames[0]), int(model.frames[-1])
    T_true = W[last] @ inverse_pose(W[first])
    P = np.asarray(crb["crb"])
    return {**crb, "pos_over_crb": row["pos_mm"] / crb["crb_pos_mm"], "rot_over_crb": row["rot_deg"] / crb["crb_rot_deg"],
            "crb_whitened": ev._pose_nees(np.asarray(model.world_T_object, float)[-1], T_true, P)}


def bound_worst(rows: list[dict], draws: int = DRAWS, seed: int = 0) -> dict:
    """The bound's worst final-pose error over the rows' seeds: per draw, each seed's error ``xi ~ N(0, CRB)``
    (its position error at the contacts' centroid, its rotation angle), the largest over the seeds; the mean of
    that worst over the draws and the fraction of draws in which every seed meets :data:`TARGET`."""
    rng = np.random.default_rng(seed)
    pos, rot = [], []
    for r in rows:
        xi = rng.standard_normal((draws, 6)) @ np.linalg.cholesky(np.asarray(r["crb"])).T
        pos.append(1e3 * np.linalg.norm(xi @ np.asarray(r["crb_map"]).T, axis=1))
        rot.append(np.degrees(np.linalg.norm(xi[:, :3], axis=1)))
    wp, wr = np.max(pos, axis=0), np.max(rot, axis=0)
    return {"worst_pos_mm": float(wp.mean()), "worst_rot_deg": float(wr.mean()),
            "p_pos": float(np.mean(wp <= TARGET[0])), "p_rot": float(np.mean(wr <= TARGET[1])),
            "p_both": float(np.mean((wp <= TARGET[0]) & (wr <= TARGET[1])))}


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(np.asarray(x, float)))))


def bound_summary(rows: list[dict]) -> list[str]:
    """Per method and markers on/off with bound columns: RMS error over RMS bound std, mean ``crb_whitened``, and
    the bound's own worst over the seeds (:func:`bound_worst`)."""
    out = []
    keys = sorted({(r["method"], r["markers"]) for r in rows if "crb_pos_mm" in r}, key=str)
    for method, use in keys:
        sel = [r for r in rows if r["method"] == method and r["markers"] == use and "crb_pos_mm" in r]
        w = bound_worst(sel)
        line = (f"{method:5s} markers {'on ' if use else 'off'}: bound RMS {_rms([r['crb_pos_mm'] for r in sel]):.3f} mm "
                f"{_rms([r['crb_rot_deg'] for r in sel]):.3f} deg; bound's worst of {len(sel)} seeds {w['worst_pos_mm']:.3f} "
                f"mm {w['worst_rot_deg']:.3f} deg, P(worst <= {TARGET[0]} mm) {w['p_pos']:.3f}, P(<= {TARGET[1]} deg) "
                f"{w['p_rot']:.3f}, both {w['p_both']:.3f}")
        if "pos_mm" in sel[0]:
            line += (f"; RMS error / RMS bound: position {_rms([r['pos_mm'] for r in sel]) / _rms([r['crb_pos_mm'] for r in sel]):.2f}"
                     f" rotation {_rms([r['rot_deg'] for r in sel]) / _rms([r['crb_rot_deg'] for r in sel]):.2f}, "
                     f"mean e^T CRB^-1 e {np.mean([r['crb_whitened'] for r in sel]):.2f} (6: efficient)")
        out.append(line)
    return out


def summary(rows: list[dict]) -> list[str]:
    out = []
    for method in ("graph", "svd"):
        for use in (True, False):
            sel = [r for r in rows if r["method"] == method and r["markers"] == use]
            if not sel:
                continue
            p = np.array([r["pos_mm"] for r in sel])
            a = np.array([r["rot_deg"] for r in sel])
            line = (f"{method:5s} markers {'on ' if use else 'off'}: position median {np.median(p):.3f} worst "
                    f"{p.max():.3f} mm, rotation median {np.median(a):.3f} worst {a.max():.3f} deg")
            nees = [r["nees"] for r in sel if r["nees"] is not None]
            if nees:
                sd = np.median([r["rot_sd_deg"] for r in sel])
                line += (f", NEES mean {np.mean(nees):.2f} median {np.median(nees):.2f} (6 dof); the covariance's "
                         f"rotation sd (sqrt of its trace) median {sd:.3f} deg")
            out.append(line + f"  [{len(sel)} seeds]")
    return out


def _noise_mm(text: str):
    try:
        w, sl = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WHITE,SLOW in mm (e.g. 0.4,0), got {text!r}") from None
    if w <= 0 or sl < 0:
        raise argparse.ArgumentTypeError(f"the white std must be > 0 and the slow one >= 0 mm, got {text!r}")
    return 1e-3 * w, 1e-3 * sl


def _print_row(row: dict) -> None:
    text = f"seed {row['seed']} ({row['source']}) {row['method']:5s} markers {'on ' if row['markers'] else 'off'}:"
    if "pos_mm" in row:
        text += f" {row['pos_mm']:.3f} mm {row['rot_deg']:.3f} deg"
        if row["nees"] is not None:
            text += f" NEES {row['nees']:.2f} rot sd {row['rot_sd_deg']:.3f} deg"
    if "crb_pos_mm" in row:
        text += f"; bound {row['crb_pos_mm']:.3f} mm {row['crb_rot_deg']:.3f} deg"
        if "pos_over_crb" in row:
            text += (f", error/bound {row['pos_over_crb']:.2f} {row['rot_over_crb']:.2f}, "
                     f"e^T CRB^-1 e {row['crb_whitened']:.2f}")
    print(text + (f" ({row['seconds']:.1f} s)" if "seconds" in row else ""), flush=True)


def seed_rows(a, seed: int) -> list[dict]:
    """The rows of one seed: each method with markers on and/or off (with the bound's columns if asked), or the
    bound alone (``--bound-only``)."""
    from dualgrasp_fg.timeline import timeline_from_truth

    rec, src = recording(a.object, seed, a.rate, a.grasps, a.markers, a.source, a.marker_noise == "default",
                         a.noise)
    uses = {"both": (True, False), "on": (True,), "off": (False,)}[a.use]
    rows = []
    if a.bound_only:
        g = timeline_from_truth(rec).grasps
        for use in uses:
            rows.append({"seed": seed, "source": src, "method": "bound", "markers": use,
                         **bound_of(rec, g[0].start, g[-1].end - 1, use, a.bound_marker_noise, a.bound_static)})
            _print_row(rows[-1])
        return rows
    for method in a.methods.split(","):
        for use in uses:
            sm = a.marker_sigma
            if sm == "measured":                 # the markers' own error, over the whole recording
                sm = measured_marker_sigma(rec, GraphParams(), 0, rec.n_frames)
            row, r = run_one(rec, method, use, sm)
            row["marker_sigma_mm"] = None if sm is None else 1e3 * sm
            row = {"seed": seed, "source": src, **row}
            if a.bound:
                crb = bound_of(rec, int(r.model.frames[0]), int(r.model.frames[-1]), use, a.bound_marker_noise,
                               a.bound_static)
                row.update(against_bound(row, crb, r.model, rec))
            rows.append(row)
            _print_row(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="bottle")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(20, 30)))
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--grasps", type=int, default=10)
    ap.add_argument("--markers", type=int, default=3)
    ap.add_argument("--source", choices=("auto", "sim", "helper"), default="auto")
    ap.add_argument("--noise", choices=sorted(NOISE_PROFILES), default="default",
                    help="the simulator's noise profile (default: default)")
    ap.add_argument("--methods", default="graph,svd")
    ap.add_argument("--use", choices=("both", "on", "off"), default="both",
                    help="solve with the markers, without, or both (default)")
    ap.add_argument("--marker-noise", choices=("default", "white"), default="default",
                    help="the helper's marker errors: the profile's white and slow parts, or the white part only")
    ap.add_argument("--bound", action="store_true", help="each row's Cramér–Rao bound and its error against it")
    ap.add_argument("--bound-only", action="store_true", help="the bound alone over the true held frames")
    ap.add_argument("--bound-marker-noise", type=_noise_mm, metavar="WHITE,SLOW",
                    help="mm: the markers' white and slow std per axis the bound assumes (default: the simulator's)")
    ap.add_argument("--bound-static", action="store_true",
                    help="the oracle bound of an estimator told the frames the object rests in (tie_static)")
    ap.add_argument("--marker-sigma", type=lambda x: x if x == "measured" else 1e-3 * float(x), metavar="MM",
                    help="the graph's object_marker_sigma in mm, or 'measured': the markers' own error "
                         "(measured_marker_sigma; default: the graph's default, the diodes' sigma)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--from-json", type=Path, metavar="FILE",
                    help="summarise the rows an earlier --json wrote (those of --seeds) instead of running")
    a = ap.parse_args(argv)
    if a.from_json:
        rows = [r for r in json.loads(a.from_json.read_text()) if r["seed"] in set(a.seeds)]
    else:
        rows = [row for seed in a.seeds for row in seed_rows(a, seed)]
    print()
    for line in summary([r for r in rows if "pos_mm" in r]) + bound_summary(rows):
        print(line)
    if a.json and not a.from_json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
