"""Markers on the object (issue 17, point 2): the final pose with and without the object markers' factors.

    .venv/bin/python benchmarks/bench_object_markers.py                          # bottle, 10 grasps, 120 Hz, seeds 20-29
    .venv/bin/python benchmarks/bench_object_markers.py --seeds 20 21 --markers 3 --json out.json

Each recording is ``drivers.sim.simulate(object, seed, rate, grasps=10)`` (default noise) with ``--markers``
markers fixed on the object, placed and seen by the simulator (``simulate(..., object_markers=N)``); with
``--source helper`` (implied by ``--marker-noise white``) :func:`add_object_markers` instead puts them
on the object's surface the way the simulator does (farthest-point sampling of the surface, 5 mm off it) and
sees them with the default profile's diode errors (white ``diode_sigma`` plus the Gauss-Markov slow part
``diode_bias_sigma``, ``diode_bias_tau``; ``--marker-noise white``: the white part only), every frame, without
occlusion, dropouts or outliers.

Every recording is reconstructed by the whole pipeline (conditioning, FSR timeline, calibration; features off)
four times: graph and svd, each with the markers (``NoiseParams.object_markers`` / ``SVDParams.object_markers``
on) and without (off). Printed per seed and summarised (median and worst over the seeds): the final pose's
position error (mm, at the contact centroid) and rotation error (deg), and the graph's final-pose NEES (6 dof;
an honest covariance gives 6 on average) with the rotation standard deviation its covariance expects. Target (issue 17): graph worst <= 0.5 mm and <= 0.3 deg with 3 markers.
Not a test: 40 reconstructions take a few minutes.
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
from drivers.sim.noise import get_profile
from drivers.sim.objects import OBJECTS
from dualgrasp_fg import evaluate as ev
from dualgrasp_fg.estimate.graph import GraphParams
from dualgrasp_fg.estimate.svd import SVDParams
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
              slow: bool = True):
    """The simulated recording with its object markers, and where they came from (``"sim"`` or ``"helper"``):
    the simulator's own unless asked otherwise or for white-only marker errors, which only the helper makes."""
    if source == "sim" and not slow:
        raise SystemExit("--marker-noise white needs --source helper (the simulator's markers have the slow part)")
    if source == "sim" or (source == "auto" and slow):
        return simulate(object_name, seed=seed, rate=rate, grasps=grasps, object_markers=n_markers), "sim"
    rec = simulate(object_name, seed=seed, rate=rate, grasps=grasps)
    return add_object_markers(rec, place_on_surface(object_name, n_markers, seed), seed, slow=slow), "helper"


def run_one(rec, method: str, use_markers: bool) -> dict:
    params = (GraphParams().with_(object_markers=use_markers) if method == "graph"
              else SVDParams(object_markers=use_markers))
    t0 = time.perf_counter()
    r = reconstruct(rec, method, features=False, estimator_params=params)
    m = ev.evaluate(r.model, rec)
    cov = r.model.covariance
    rot_sd = (float(np.degrees(np.sqrt(np.trace(np.asarray(cov[-1])[:3, :3])))) if cov is not None else None)
    return {"method": method, "markers": use_markers, "seconds": time.perf_counter() - t0,
            "pos_mm": 1e3 * m["final_position_error_m"], "rot_deg": m["final_rotation_error_deg"],
            "nees": m.get("final_pose_nees"), "rot_sd_deg": rot_sd}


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="bottle")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(20, 30)))
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--grasps", type=int, default=10)
    ap.add_argument("--markers", type=int, default=3)
    ap.add_argument("--source", choices=("auto", "sim", "helper"), default="auto")
    ap.add_argument("--methods", default="graph,svd")
    ap.add_argument("--marker-noise", choices=("default", "white"), default="default",
                    help="the helper's marker errors: the profile's white and slow parts, or the white part only")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    rows = []
    for seed in a.seeds:
        rec, src = recording(a.object, seed, a.rate, a.grasps, a.markers, a.source, a.marker_noise == "default")
        for method in a.methods.split(","):
            for use in (True, False):
                row = {"seed": seed, "source": src, **run_one(rec, method, use)}
                rows.append(row)
                nees = "" if row["nees"] is None else f" NEES {row['nees']:.2f} rot sd {row['rot_sd_deg']:.3f} deg"
                print(f"seed {seed} ({src}) {method:5s} markers {'on ' if use else 'off'}: {row['pos_mm']:.3f} mm "
                      f"{row['rot_deg']:.3f} deg{nees} ({row['seconds']:.1f} s)", flush=True)
    print()
    for line in summary(rows):
        print(line)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
