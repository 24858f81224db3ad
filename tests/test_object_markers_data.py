"""Markers fixed on the object, the data side: the simulator places and sees them, every reader and writer
keeps them, ``evaluate --truth-markers`` scores a model against them, ``info`` lists them."""

import dataclasses
import hashlib

import numpy as np
import pytest

import dualgrasp_fg as dg
from drivers import c3d, csv, tsv
from drivers.sim import NOISE_PROFILES, OBJECTS, simulate
from drivers.sim.markers import MARKER_STANDOFF
from dualgrasp_fg.cli import main
from dualgrasp_fg.evaluate import evaluate, true_contact_centroid, truth_in_object_frame
from dualgrasp_fg.evaluate_markers import (
    error_point,
    evaluate_against_markers,
    marker_reference,
    reference_noise,
    reference_poses,
)
from dualgrasp_fg.geometry import se3_exp, transform_points
from dualgrasp_fg.io import RecordingWriter, load_recording, recording_fingerprint, save_recording
from dualgrasp_fg.layout import default_layout

from ._truth_model import model_from_truth

SIM = dict(seed=2, rate=60.0, grasps=2)


@pytest.fixture(scope="module")
def plain():
    return simulate("bottle", **SIM)


@pytest.fixture(scope="module")
def marked():
    return simulate("bottle", object_markers=3, **SIM)


def _layout(*names):
    return dataclasses.replace(default_layout(), object_markers=tuple((n,) for n in names))


def _world(truth):
    W = truth.world_T_object
    return np.einsum("tij,mj->tmi", W[:, :3, :3], truth.object_markers) + W[:, None, :3, 3]


# -- simulator ----------------------------------------------------------------------------------------------
def test_markers_leave_the_gloves_data_bit_identical(plain, marked):
    # golden values of this seed before object markers existed: the same recording. The diodes to rounding (their
    # bits follow the CPU's vectorised trigonometry: a hash of them differs between machines), which diodes are
    # seen exactly, the FSR bit for bit
    d = np.asarray(plain.diodes)
    assert int(np.isfinite(d).sum()) == 22098
    assert float(np.nansum(d)) == pytest.approx(6728.135735162215, rel=1e-10)
    assert float(np.nansum(d * d)) == pytest.approx(6567.91101983331, rel=1e-10)
    assert hashlib.sha256(np.ascontiguousarray(plain.fsr).tobytes()).hexdigest()[:16] == "144b77dd18708bb2"
    assert plain.object_markers is None and plain.truth.object_markers is None and plain.layout == default_layout()
    assert recording_fingerprint(marked) == recording_fingerprint(plain)
    assert np.array_equal(marked.fsr, plain.fsr)
    assert np.array_equal(marked.calibration.diodes, plain.calibration.diodes, equal_nan=True)
    assert np.array_equal(marked.truth.world_T_object, plain.truth.world_T_object)
    assert {k: v for k, v in marked.meta.items() if k != "params"} == {k: v for k, v in plain.meta.items() if k != "params"}


def test_markers_sit_spread_on_the_surface_named_in_the_layout(marked):
    m = marked.truth.object_markers
    assert m.shape == (3, 3) and marked.object_markers.shape == (marked.n_frames, 3, 3)
    assert marked.layout.object_marker_names() == ("OBJ1", "OBJ2", "OBJ3")
    obj = OBJECTS["bottle"]
    d = obj.sdf(m)
    assert np.all(d > 0.6 * MARKER_STANDOFF) and np.all(d < MARKER_STANDOFF + 1e-9)
    gaps = [np.linalg.norm(m[i] - m[j]) for i in range(3) for j in range(i)]
    assert min(gaps) > 0.5 * obj.bounding_radius  # farthest-point: never bunched up


def test_noise_free_sightings_are_the_rigid_truth(marked):
    rec = simulate("bottle", noise="noise-free", object_markers=3, **SIM)
    assert np.array_equal(rec.truth.object_markers, marked.truth.object_markers)  # placement: not the noise's
    assert np.isfinite(rec.object_markers).all()
    assert np.max(np.abs(rec.object_markers - _world(rec.truth))) < 1e-12


def test_default_noise_sightings_are_noisy_and_sometimes_hidden(marked):
    e = marked.object_markers - _world(marked.truth)
    seen = np.isfinite(e[..., 0])
    assert 0.5 < seen.mean() < 1.0  # occlusion by the object and dropouts hide some
    good = np.abs(e[seen]).max(axis=-1) < 0.01  # the outliers are 2-6 cm off
    rms = np.sqrt(np.mean(e[seen][good] ** 2))
    assert 0.3e-3 < rms < 0.9e-3  # white 0.4 mm + slow 0.4 mm per axis: 0.57 mm


def test_markers_are_hidden_by_the_object_itself():
    # no dropouts: an unseen sample faces away from the cameras or is behind a part of the object (the drill's
    # handle hides markers on its core); without the object's occlusion only the facing-away ones stay hidden
    kw = dict(noise="default", object_markers=6, dropout_rate=0.0, **SIM)
    seen = np.isfinite(simulate("drill", **kw).object_markers[..., 0])
    assert (~seen).any() and seen.any(axis=0).all()
    seen_through = np.isfinite(simulate("drill", object_occludes=False, **kw).object_markers[..., 0])
    assert seen_through.mean() > seen.mean() and not (seen & ~seen_through).any()


def test_simulate_rejects_a_bad_marker_count():
    with pytest.raises(dg.DualgraspError, match="object_markers"):
        simulate("bottle", object_markers=-1, **SIM)
    with pytest.raises(dg.DualgraspError, match="0..32"):
        simulate("bottle", object_markers=33, **SIM)


# -- readers and writers --------------------------------------------------------------------------------------
def _write_tsv(rec, path):
    """A QTM-style TSV export (mm, Frame/Time columns) of the diodes and the object markers."""
    names = [n for h in default_layout().markers for (n, *_) in h] + list(rec.layout.object_marker_names())
    T = rec.n_frames
    xyz = np.concatenate([rec.diodes.reshape(T, -1, 3), rec.object_markers], axis=1) * 1000.0
    head = [f"NO_OF_FRAMES\t{T}", f"FREQUENCY\t{rec.rate:g}", f"NO_OF_MARKERS\t{len(names)}",
            "MARKER_NAMES\t" + "\t".join(names),
            "Frame\tTime\t" + "\t".join(f"{n} {a}" for n in names for a in "XYZ")]
    rows = [f"{i + 1}\t{float(rec.t[i])!r}\t" + "\t".join("" if v != v else repr(v) for v in xyz[i].ravel().tolist())
            for i in range(T)]
    path.write_text("\n".join(head + rows) + "\n")


@pytest.mark.parametrize("fmt", ["h5", "c3d", "csv", "tsv"])
def test_round_trip_keeps_the_object_markers(marked, tmp_path, fmt):
    p = tmp_path / f"r.{fmt}"
    lay = _layout("OBJ1", "OBJ2", "OBJ3")
    if fmt == "h5":
        save_recording(marked, p)
        back = load_recording(p)
        assert np.array_equal(back.truth.object_markers, marked.truth.object_markers)
        assert back.layout == marked.layout
    elif fmt == "tsv":
        _write_tsv(marked, p)
        back = tsv.read(p, layout=lay)
    else:
        {"c3d": c3d, "csv": csv}[fmt].write(marked, p)
        back = {"c3d": c3d, "csv": csv}[fmt].read(p, layout=lay)
    assert np.array_equal(np.isnan(back.object_markers), np.isnan(marked.object_markers))
    tol = 0.0 if fmt in ("h5", "csv") else 1e-12  # C3D: float32 + residual channels; TSV: via mm
    assert np.nanmax(np.abs(back.object_markers - marked.object_markers)) <= tol
    assert np.nanmax(np.abs(back.diodes - marked.diodes)) <= tol
    if fmt != "h5":
        assert back.meta["object_markers_found"] == "OBJ1=OBJ1,OBJ2=OBJ2,OBJ3=OBJ3"
        assert dg.read_recording(p).object_markers is None  # a layout naming no object markers ignores them
        part = dg.read_recording(p, layout=_layout("obj3", "OBJX"))  # case-insensitive; a missing one is NaN
        assert np.array_equal(part.object_markers[:, 0], back.object_markers[:, 2], equal_nan=True)
        assert np.isnan(part.object_markers[:, 1]).all() and part.meta["object_markers_missing"] == "OBJX"


def test_hdf5_read_with_another_layout_reorders_the_markers(marked, tmp_path):
    p = tmp_path / "r.h5"
    save_recording(marked, p)
    back = dg.read_recording(p, layout=_layout("OBJ3", "OBJ1"))
    assert np.array_equal(back.object_markers, marked.object_markers[:, [2, 0]], equal_nan=True)
    assert np.array_equal(back.truth.object_markers, marked.truth.object_markers[[2, 0]])
    assert dg.read_recording(p, layout=default_layout()).object_markers is None


def test_recording_writer_appends_object_markers(marked, tmp_path):
    p = tmp_path / "w.h5"
    with RecordingWriter(p, layout=marked.layout, rate=marked.rate) as w:
        w.append(marked.t[:100], marked.diodes[:100], marked.fsr[:100], object_markers=marked.object_markers[:100])
        w.append(marked.t[100:150], marked.diodes[100:150], marked.fsr[100:150])  # none given: unseen
    back = load_recording(p)
    assert np.array_equal(back.object_markers[:100], marked.object_markers[:100], equal_nan=True)
    assert np.isnan(back.object_markers[100:]).all()
    with RecordingWriter(tmp_path / "x.h5", rate=60.0) as w, pytest.raises(dg.DualgraspError, match=r"\[object\]"):
        w.append(marked.t[:2], marked.diodes[:2], marked.fsr[:2], object_markers=marked.object_markers[:2])


def test_cli_simulate_object_markers(tmp_path, capsys):
    out = tmp_path / "s.h5"
    argv = ["simulate", "--object", "bottle", "--seed", "2", "--rate", "60", "--grasps", "2", "--object-markers", "3",
            "--out", str(out)]
    assert main(argv) == 0
    assert "3 object markers" in capsys.readouterr().out
    assert load_recording(out).object_markers.shape[1:] == (3, 3)
    with pytest.raises(SystemExit) as exc:
        main(argv[:-4] + ["--object-markers", "40", "--out", str(tmp_path / "t.h5")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--object-markers" in err and "0..32" in err


# -- evaluate --truth-markers ---------------------------------------------------------------------------------
POSE_KEYS = ("final_position_error_m", "final_rotation_error_deg", "trajectory_rmse_position_m",
             "trajectory_rmse_rotation_deg")
HELD_OUT = dict(object_markers=6, **SIM)  # six markers the model never saw


def _drifting(model, final_xi):
    """``model`` with a pose error growing linearly from none at its first frame to ``Exp(final_xi)``."""
    a = np.linspace(0.0, 1.0, len(model.frames))[:, None]
    W = model.world_T_object @ se3_exp(a * np.asarray(final_xi))
    return dataclasses.replace(model, world_T_object=W)


def _off(model, xi):
    """``model`` with one constant pose error ``Exp(xi)`` in every frame (its object frame is off)."""
    return dataclasses.replace(model, world_T_object=model.world_T_object @ se3_exp(np.asarray(xi)))


def test_noise_free_markers_score_as_the_simulators_truth():
    rec = simulate("bottle", noise="noise-free", **HELD_OUT)
    exact = model_from_truth(rec)
    for model in (exact, _drifting(exact, [0.02, -0.01, 0.03, 0.004, -0.002, 0.001]),
                  _off(exact, [0.01, 0.0, -0.02, 0.003, 0.0, 0.002])):
        a, b = evaluate_against_markers(model, rec), evaluate(model, rec)
        for k in POSE_KEYS:
            assert abs(a[k] - b[k]) < 1e-6, k
        assert a["contact_rmse_m"] is None and a["final_pose_nees"] is None and a["truth_markers"] == 6
        assert a["truth_markers_fit_rms_m"] < 1e-9 and a["truth_markers_frames_fraction"] == 1.0
    # a model that is consistently off scores as off (a constellation fitted through the model's own poses
    # would absorb the constant error and call it right)
    assert evaluate_against_markers(_off(exact, [0.0, 0.0, 0.02, 0.0, 0.0, 0.0]), rec)["final_rotation_error_deg"] > 1.0


def test_default_noise_markers_agree_with_the_truth_within_their_noise():
    rec = simulate("bottle", **HELD_OUT)
    model = _drifting(model_from_truth(rec), [0.03, 0.05, -0.03, 0.002, 0.003, -0.001])
    a, b = evaluate_against_markers(model, rec), evaluate(model, rec)
    # the noise the simulator put on each marker, per axis: white and slowly varying parts
    p = NOISE_PROFILES["default"]
    sigma = float(np.hypot(p.diode_sigma, p.diode_bias_sigma))
    assert 0.8 * sigma < a["truth_markers_sigma_m"] < 1.2 * sigma  # measured from the fit residuals
    W_ref, ok, ref, B0 = reference_poses(model, rec)
    c = error_point(model, ref, B0)
    assert np.allclose(c, np.concatenate([g.contacts[np.isfinite(g.contacts[:, 0])] for g in model.grasps]).mean(axis=0))
    pos_sd, rot_sd = reference_noise(ref.constellation, sigma, np.linalg.inv(B0)[:3, :3] @ c + np.linalg.inv(B0)[:3, 3])
    assert abs(pos_sd - a["truth_markers_reference_position_m"]) < 0.25 * pos_sd
    # the reference itself against the simulator's truth: its RMS error is the propagated marker noise
    W_true = truth_in_object_frame(rec.truth, int(model.frames[0]))[model.frames]
    err = np.linalg.norm(np.einsum("tij,j->ti", W_ref[ok, :3, :3] - W_true[ok, :3, :3], c)
                         + W_ref[ok, :3, 3] - W_true[ok, :3, 3], axis=1)
    assert ok.mean() > 0.95 and 0.4 * pos_sd < np.sqrt(np.mean(err**2)) < 2.0 * pos_sd
    # hence the metrics: the final pose's within 3 sd of one reference frame, the RMSEs within 2 sd
    assert abs(a["final_position_error_m"] - b["final_position_error_m"]) < 3 * pos_sd
    assert abs(a["final_rotation_error_deg"] - b["final_rotation_error_deg"]) < 3 * rot_sd
    assert abs(a["trajectory_rmse_position_m"] - b["trajectory_rmse_position_m"]) < 2 * pos_sd
    assert abs(a["trajectory_rmse_rotation_deg"] - b["trajectory_rmse_rotation_deg"]) < 2 * rot_sd
    assert b["final_rotation_error_deg"] > 5 * rot_sd  # (the drift is well above the reference's noise)


@pytest.mark.parametrize("seed", [2, 5])
def test_a_reconstructed_model_scores_alike_against_markers_and_truth(seed):
    rec = simulate("bottle", **{**HELD_OUT, "seed": seed, "grasps": 4})
    model = dg.reconstruct(rec, method="svd").model
    c = transform_points(rec.truth.world_T_object[model.frames[0]], true_contact_centroid(rec.truth))
    a, b = evaluate_against_markers(model, rec, point=c), evaluate(model, rec)  # errors taken at the same point
    pos_sd, rot_sd = a["truth_markers_reference_position_m"], a["truth_markers_reference_rotation_deg"]
    assert abs(a["final_position_error_m"] - b["final_position_error_m"]) < 3 * pos_sd
    assert abs(a["final_rotation_error_deg"] - b["final_rotation_error_deg"]) < 3 * rot_sd
    assert abs(a["trajectory_rmse_position_m"] - b["trajectory_rmse_position_m"]) < 2 * pos_sd
    assert abs(a["trajectory_rmse_rotation_deg"] - b["trajectory_rmse_rotation_deg"]) < 2 * rot_sd


def test_outliers_are_rejected():
    rec = simulate("bottle", outlier_rate=2.0, **HELD_OUT)  # 40 times the default: every marker, every few s
    ref = marker_reference(rec)
    assert ref.rejected > 20 and ref.ok.mean() > 0.95
    assert ref.fit_rms_m < 1.5e-3  # the outliers are 20-60 mm off: none left in the fits


def test_truth_markers_bad_input_is_one_clear_error(plain, marked):
    model = model_from_truth(plain)
    with pytest.raises(dg.DualgraspError, match="has no object markers.*--layout"):
        evaluate_against_markers(model, plain)
    absent = dataclasses.replace(plain, layout=_layout("A", "B", "C"),
                                 object_markers=np.full((plain.n_frames, 3, 3), np.nan))
    with pytest.raises(dg.DualgraspError, match=r"never seen 3 at a time \(seen: A 0 %"):
        evaluate_against_markers(model, absent)
    two = dataclasses.replace(marked, layout=_layout("OBJ1", "OBJ2"), object_markers=marked.object_markers[:, :2])
    with pytest.raises(dg.DualgraspError, match="at least 3"):
        evaluate_against_markers(model, two)
    m = np.array(marked.object_markers)
    f0 = int(model.frames[0])
    m[max(0, f0 - 30):f0 + 30] = np.nan
    with pytest.raises(dg.DualgraspError, match=f"first held frame {f0}"):
        evaluate_against_markers(model, dataclasses.replace(marked, object_markers=m))
    other = simulate("bottle", seed=3, rate=60.0, grasps=2, object_markers=3)
    with pytest.raises(dg.DualgraspError, match="recording it was made from"):
        evaluate_against_markers(dataclasses.replace(model, t=model.t + 0.5), other)


def test_cli_evaluate_truth_markers_and_info(tmp_path, capsys):
    import json

    rec = simulate("bottle", **HELD_OUT)
    save_recording(rec, tmp_path / "r.h5")
    csv.write(rec, tmp_path / "r.csv")
    (tmp_path / "LAYOUT.toml").write_text('[object]\nmarkers = ["OBJ1", "OBJ2", "OBJ3", "OBJ4", "OBJ5", "OBJ6"]\n')
    model = _drifting(model_from_truth(rec), [0.0, 0.0, 0.02, 0.0, 0.0, 0.0])
    dg.save_model(model, tmp_path / "m.json")
    ev = ["evaluate", str(tmp_path / "m.json")]
    assert main(ev + ["--truth-markers", str(tmp_path / "r.csv"), "--layout", str(tmp_path / "LAYOUT.toml"),
                      "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    want = evaluate_against_markers(model, rec)
    assert got["truth_markers"] == 6 and abs(got["final_rotation_error_deg"] - want["final_rotation_error_deg"]) < 1e-9
    assert main(ev + ["--truth-markers", str(tmp_path / "r.h5")]) == 0
    out = capsys.readouterr().out
    assert "against the object markers of" in out and "reference: 6 object markers, fit residual RMS" in out
    assert main(ev + ["--truth-markers", str(tmp_path / "r.csv")]) == 1  # read without a layout naming them
    err = capsys.readouterr().err
    assert "has no object markers" in err and err.strip().count("\n") == 0
    with pytest.raises(SystemExit) as exc:
        main(ev + ["--truth", str(tmp_path / "r.h5"), "--truth-markers", str(tmp_path / "r.h5")])
    assert exc.value.code == 2 and "not allowed with" in capsys.readouterr().err
    assert main(["info", str(tmp_path / "r.h5"), "--json"]) == 0
    om = json.loads(capsys.readouterr().out)["object_markers"]
    assert [d["name"] for d in om] == ["OBJ1", "OBJ2", "OBJ3", "OBJ4", "OBJ5", "OBJ6"]
    assert om[0]["seen_fraction"] == pytest.approx(np.isfinite(rec.object_markers[:, 0, 0]).mean())
    assert main(["info", str(tmp_path / "r.h5")]) == 0
    out = capsys.readouterr().out
    assert "6 markers on the object" in out and f"OBJ1      {100 * om[0]['seen_fraction']:.1f}% seen" in out
