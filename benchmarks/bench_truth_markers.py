"""Markers on the object as ground truth (issue 17): ``evaluate --truth-markers`` against the simulator's truth.

    .venv/bin/python benchmarks/bench_truth_markers.py                                  # the defaults below
    .venv/bin/python benchmarks/bench_truth_markers.py --objects bottle drill --seeds 0 1 --markers 3 6
    .venv/bin/python benchmarks/bench_truth_markers.py --json out.json                  # every row

For each object x seed x noise profile x marker count: ``simulate(object, seed, rate, grasps,
noise=profile, object_markers=M)``, an SVD reconstruction (made without the markers: held out), then the pose
metrics twice — against the simulator's truth (``evaluate``) and against the markers
(``evaluate_against_markers``). Per row: the reference's expected RMS error (propagated marker noise,
``truth_markers_reference_*``), its actual RMS error against the truth over the model's frames
(``reference_poses`` vs ``truth_in_object_frame``, at the same error point), and the differences of the final
pose errors. Printed per (profile, M): the medians of the expected and actual reference errors, the largest
``|final error (markers) - final error (truth)|`` in units of the expected error — the position error taken at
the point ``evaluate`` uses (the true contacts' centroid, ``point=``), and in brackets at the default point
(the model's own contacts' centroid, which adds the rotation error times the distance between the two) — and
the fraction of rows within 3 of them (at the same point); rows without a reference (fewer than three markers seen at and around the model's first held
frame: ``evaluate_against_markers`` raises) are counted and listed. Defaults: six objects, seeds 0-2, 60 Hz, 4 grasps, M in 3 and 6, profiles default and
measured (72 rows, a few minutes).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim import simulate
from dualgrasp_fg.errors import EvaluationError
from dualgrasp_fg.evaluate import evaluate, true_contact_centroid, truth_in_object_frame
from dualgrasp_fg.evaluate_markers import error_point, evaluate_against_markers, reference_poses
from dualgrasp_fg.geometry import transform_points
from dualgrasp_fg.pipeline import reconstruct

OBJECTS = ("bottle", "orange", "book", "hammer", "drill", "phone")


def _row(obj: str, seed: int, profile: str, m: int, rate: float, grasps: int) -> dict:
    rec = simulate(obj, seed=seed, rate=rate, grasps=grasps, noise=profile, object_markers=m)
    model = reconstruct(rec, method="svd").model
    row: dict = {"object": obj, "seed": seed, "profile": profile, "markers": m}
    try:
        a = evaluate_against_markers(model, rec)
    except EvaluationError as exc:  # e.g. fewer than 3 markers seen at (and around) the first held frame
        return {**row, "error": str(exc)}
    b = evaluate(model, rec)
    t0 = int(model.frames[0])
    c_true = transform_points(rec.truth.world_T_object[t0], true_contact_centroid(rec.truth))  # evaluate's point
    same = evaluate_against_markers(model, rec, point=c_true)
    W_ref, ok, ref, B0 = reference_poses(model, rec)
    c = error_point(model, ref, B0)
    W_true = truth_in_object_frame(rec.truth, int(model.frames[0]))[model.frames][ok]
    W = W_ref[ok]
    d = np.einsum("tij,j->ti", W[:, :3, :3] - W_true[:, :3, :3], c) + W[:, :3, 3] - W_true[:, :3, 3]
    R = np.einsum("tji,tjk->tik", W[:, :3, :3], W_true[:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return {
        **row, "expected_pos_m": a["truth_markers_reference_position_m"], "expected_rot_deg": a["truth_markers_reference_rotation_deg"],
        "actual_pos_m": float(np.sqrt(np.mean(np.sum(d**2, axis=1)))), "actual_rot_deg": float(np.sqrt(np.mean(ang**2))),
        "final_pos_truth_m": b["final_position_error_m"], "final_pos_markers_m": a["final_position_error_m"],
        "final_rot_truth_deg": b["final_rotation_error_deg"], "final_rot_markers_deg": a["final_rotation_error_deg"],
        "final_pos_markers_same_point_m": same["final_position_error_m"],
        "expected_pos_same_point_m": same["truth_markers_reference_position_m"],
        "error_point_offset_m": float(np.linalg.norm(c - c_true)),
        "fit_rms_m": a["truth_markers_fit_rms_m"], "frames_fraction": a["truth_markers_frames_fraction"],
    }


def _summary(rows: list[dict]) -> None:
    print(f"{'profile':<10}{'M':>3}{'rows':>6}{'no ref.':>8}  {'ref. error expected / actual':<34}"
          f"{'max |final diff| / expected':<30}{'within 3x':>10}")
    print("  (final diff: the position error at the truth's point, in brackets at the model's own contacts' centroid)")
    for key in sorted({(r["profile"], r["markers"]) for r in rows}):
        every = [r for r in rows if (r["profile"], r["markers"]) == key]
        rs = [r for r in every if "error" not in r]
        if not rs:
            print(f"{key[0]:<10}{key[1]:>3}{len(every):>6}{len(every):>8}")
            continue
        med = {k: float(np.median([r[k] for r in rs]))
               for k in ("expected_pos_m", "actual_pos_m", "expected_rot_deg", "actual_rot_deg")}
        dp = [abs(r["final_pos_markers_m"] - r["final_pos_truth_m"]) / r["expected_pos_m"] for r in rs]
        ds = [abs(r["final_pos_markers_same_point_m"] - r["final_pos_truth_m"]) / r["expected_pos_same_point_m"]
              for r in rs]
        dr = [abs(r["final_rot_markers_deg"] - r["final_rot_truth_deg"]) / r["expected_rot_deg"] for r in rs]
        within = np.mean([(p < 3) and (q < 3) for p, q in zip(ds, dr)])
        ref = (f"{1e3 * med['expected_pos_m']:.3f}/{1e3 * med['actual_pos_m']:.3f} mm, "
               f"{med['expected_rot_deg']:.3f}/{med['actual_rot_deg']:.3f} deg")
        print(f"{key[0]:<10}{key[1]:>3}{len(every):>6}{len(every) - len(rs):>8}  {ref:<34}{f'{max(ds):.2f} ({max(dp):.2f}) pos, {max(dr):.2f} rot':<30}"
              f"{100 * within:>9.0f}%")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", nargs="+", default=list(OBJECTS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--markers", nargs="+", type=int, default=[3, 6])
    ap.add_argument("--profiles", nargs="+", default=["default", "measured"])
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--grasps", type=int, default=4)
    ap.add_argument("--json", metavar="FILE", help="write every row as JSON")
    args = ap.parse_args(argv)
    rows = [_row(o, s, p, m, args.rate, args.grasps)
            for p in args.profiles for m in args.markers for o in args.objects for s in args.seeds]
    _summary(rows)
    for r in rows:
        if "error" in r:
            print(f"no reference: {r['object']} seed {r['seed']} {r['profile']} M={r['markers']}: {r['error']}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
