"""dualgrasp_fg.noise and ``dualgrasp noise``: the errors of motion capture, measured from rigid marker sets.

The estimator is checked where the truth is known: purely synthetic sets (numpy, white + AR(1) noise of given
parameters) and the simulator's recordings (``NoiseProfile.diode_sigma`` white, ``diode_bias_sigma`` /
``diode_bias_tau`` the slow part). Tolerances: white and slow sigmas within 20 % per run, the correlation
time within a factor 1.6 per run and 30 % on the mean of three seeds — a 30-60 s record holds only 100-300
correlation times, and the estimate's scatter is what such records give.
"""

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lfilter

from dualgrasp_fg import noise
from dualgrasp_fg.cli import main
from dualgrasp_fg.errors import RecordingError

from .conftest import REAL_DATA

SHAPE = np.array([[0.03, 0.0, 0.0], [-0.02, 0.025, 0.0], [-0.01, -0.03, 0.005], [0.0, 0.01, 0.02]])


def rigid_track(T, dt, white, slow, tau, seed, k=3, turn_rad_s=0.5):
    """A k-marker rigid set turning about a tilted axis, with white + AR(1) errors per marker and axis."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * dt
    axis = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    ang = turn_rad_s * np.sin(0.2 * t) * 5
    R = np.eye(3) + np.sin(ang)[:, None, None] * K + (1 - np.cos(ang))[:, None, None] * (K @ K)
    x = np.einsum("tij,kj->tki", R, SHAPE[:k]) + np.array([0.3, 0.1, 1.0]) + 0.05 * np.sin(t)[:, None, None]
    phi = math.exp(-dt / tau)
    e = rng.standard_normal((T, k, 3))
    b = lfilter([slow * math.sqrt(1 - phi**2)], [1.0, -phi], e, axis=0,
                zi=phi * slow * rng.standard_normal((1, k, 3)))[0]
    return t, x + white * rng.standard_normal((T, k, 3)) + b


# -- the estimator on synthetic sets ----------------------------------------------------------------------
@pytest.mark.parametrize("k", [3, 4])
def test_synthetic_white_and_ar1_recovered(k):
    white, slow, tau = 0.0003, 0.0005, 0.2
    taus = []
    for seed in range(3):
        t, x = rigid_track(6000, 0.01, white, slow, tau, seed, k=k)
        s = noise.measure_set("s", t, x, [f"m{i}" for i in range(k)])
        f = s.figures
        assert f is not None and s.rigid, s.reason
        assert f.white_sigma_m == pytest.approx(white, rel=0.2)
        assert f.slow_sigma_m == pytest.approx(slow, rel=0.2)
        assert tau / 1.6 < f.tau_s < tau * 1.6
        taus.append(f.tau_s)
        # the raw residual is smaller than the marker error by the fit's absorbed degrees of freedom
        assert f.kept == pytest.approx(1 - 6 / (3 * k), abs=1e-3)  # exact in frames with all k markers in the fit
        assert f.rms_m == pytest.approx(math.hypot(white, slow) * math.sqrt(1 - 6 / (3 * k)), rel=0.2)
    assert np.mean(taus) == pytest.approx(tau, rel=0.3)


def test_projection_trace_is_3k_minus_6():
    _, x = rigid_track(200, 0.01, 0.0002, 0.0, 0.1, 0, k=4)
    x[5, 2] = np.nan  # a frame with 3 of the 4 markers
    res = noise.fit_set(x, noise.NoiseParams(min_frames=10))
    tr = np.trace(res.proj, axis1=1, axis2=2)
    assert tr[0] == pytest.approx(3 * 4 - 6) and tr[5] == pytest.approx(3 * 3 - 6)
    assert np.allclose(res.proj, np.swapaxes(res.proj, 1, 2))
    assert np.allclose(res.proj[0] @ res.proj[0], res.proj[0], atol=1e-9)  # a projection


def test_white_only_has_no_slow_part():
    t, x = rigid_track(5000, 0.01, 0.0004, 0.0, 0.2, 1)
    f = noise.measure_set("s", t, x, ["a", "b", "c"]).figures
    assert f.white_sigma_m == pytest.approx(0.0004, rel=0.1)
    assert f.slow_sigma_m < 0.1 * 0.0004 or math.isnan(f.tau_s)


def test_allan_deviation_matches_the_fitted_model():
    t, x = rigid_track(8000, 0.01, 0.0003, 0.0005, 0.2, 2)
    res = noise.fit_set(x)
    f = noise.measure_set("s", t, x, ["a", "b", "c"]).figures
    m = [1, 4, 16, 64]
    tau, adev = noise.allan_deviation(res.residuals, res.kept, 0.01, m)
    assert np.allclose(tau, np.array(m) * 0.01)
    assert np.allclose(adev, noise.allan_model(f, 0.01, m), rtol=0.25)


def test_a_deforming_set_is_not_rigid():
    t, x = rigid_track(4000, 0.01, 0.0002, 0.0002, 0.1, 3)
    # the third marker slides 4 mm back and forth for half the recording (skin, a soft object)
    x[2000:, 2, 0] += 0.004 * np.sin(np.linspace(0, 6 * np.pi, 2000)) ** 2
    s = noise.measure_set("soft", t, x, ["a", "b", "c"])
    assert s.rigid is False and "shape changes" in s.reason
    t, x = rigid_track(4000, 0.01, 0.0002, 0.0002, 0.1, 3)
    assert noise.measure_set("hard", t, x, ["a", "b", "c"]).rigid is True


def test_gaps_counted_exactly():
    seen = np.ones(100, bool)
    seen[:5] = False  # before the first sighting: not a gap
    seen[10:13] = False  # 3 frames
    seen[20:21] = False  # 1 frame
    seen[50:60] = False  # 10 frames
    seen[95:] = False  # after the last sighting: not a gap
    g = noise.gap_stats(seen, 0.01)
    assert g.count == 3 and g.median_s == pytest.approx(0.03) and g.longest_s == pytest.approx(0.10)
    assert g.seen_fraction == pytest.approx(76 / 100)
    assert noise.gap_stats(np.zeros(10, bool), 0.01).count == 0
    # and through a whole set: the gaps of each marker's track
    t, x = rigid_track(600, 0.01, 0.0002, 0.0, 0.1, 4)
    x[100:130, 1] = np.nan
    x[300:302, 1] = np.nan
    s = noise.measure_set("s", t, x, ["a", "b", "c"])
    assert [m.gaps.count for m in s.markers] == [0, 2, 0]
    assert s.markers[1].gaps.longest_s == pytest.approx(0.30)


def test_outliers_are_counted_and_left_out():
    t, x = rigid_track(3000, 0.01, 0.0003, 0.0, 0.1, 5, k=4)
    rng = np.random.default_rng(0)
    idx = rng.choice(3000, 30, replace=False)
    x[idx, 0] += 0.03  # a reflection 3 cm off in 1 % of the frames
    s = noise.measure_set("s", t, x, ["a", "b", "c", "d"])
    assert s.markers[0].outlier_rate == pytest.approx(0.01, abs=0.002)
    assert s.figures.white_sigma_m == pytest.approx(0.0003, rel=0.15)
    assert s.rigid


def test_bad_input_raises():
    t = np.arange(10) * 0.01
    with pytest.raises(RecordingError, match="at least 3 markers"):
        noise.measure_tracks(t, {"a": np.zeros((10, 3))}, {"s": ["a", "b"]})
    with pytest.raises(RecordingError, match="not found"):
        noise.measure_tracks(t, {"a": np.zeros((10, 3))}, {"s": ["a", "b", "c"]})
    with pytest.raises(RecordingError, match="must be a finite number"):
        noise.NoiseParams(outlier_mads=-1)
    s = noise.measure_set("few", t, np.full((10, 3, 3), np.nan), ["a", "b", "c"])
    assert s.figures is None and s.rigid is None and "not measured" in s.reason


def test_report_to_json():
    t, x = rigid_track(1000, 0.01, 0.0003, 0.0003, 0.1, 6)
    rep = noise.measure_tracks(t, {n: x[:, i] for i, n in enumerate("abc")}, {"s": ["a", "b", "c"]}, source="x")
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["format"] == "dualgrasp-noise" and d["sets"][0]["rigid"] is True
    assert set(d["sets"][0]["markers"][0]["axes"]) == {"x", "y", "z"}
    assert d["sets"][0]["figures"]["white_sigma_m"] > 0


# -- the simulator, whose errors are known ----------------------------------------------------------------
def test_simulated_back_of_hand_errors_recovered():
    from drivers.sim import simulate

    white, slow, tau = 0.0003, 0.0004, 0.2
    taus = []
    for seed in (0, 1, 2):
        rec = simulate("bottle", seed=seed, rate=120.0, grasps=10, noise="default", diode_sigma=white,
                       diode_bias_sigma=slow, diode_bias_tau=tau)
        rep = noise.measure_recording(rec)
        assert [s.name for s in rep.sets] == ["left back", "right back", "left grasp", "right grasp"]
        for s in rep.sets[2:]:
            # each hand's 8 rigid diodes inside its grasps (assumption A2, which the simulator keeps): rigid,
            # the white part as the back's; a shape per grasp absorbs each grasp's mean (modelled)
            assert s.kind == "grasp" and s.rigid and len(s.markers) == 8, s.reason
            assert s.figures.white_sigma_m == pytest.approx(white, rel=0.3)
        for s in rep.sets[:2]:
            assert s.rigid, s.reason
            f = s.figures
            assert f.white_sigma_m == pytest.approx(white, rel=0.2)
            assert f.slow_sigma_m == pytest.approx(slow, rel=0.2)
            assert tau / 1.8 < f.tau_s < tau * 1.8
            taus.append(f.tau_s)
        # the still frames of the calibration session (about each press's mean, no fit): the same figures
        assert len(rep.calibration) == 2
        for c in rep.calibration:
            assert c.kind == "still" and c.rigid is None
            assert c.figures.white_sigma_m == pytest.approx(white, rel=0.2)
            assert c.figures.slow_sigma_m == pytest.approx(slow, rel=0.25)
            assert tau / 1.8 < c.figures.tau_s < tau * 1.8
    assert np.mean(taus) == pytest.approx(tau, rel=0.3)


# -- the command line ------------------------------------------------------------------------------------
def _write_tsv(path: Path, names, x, rate=100.0):
    """A QTM TSV export (mm) of tracks ``x`` ``[T, M, 3]`` metres, NaN as empty cells."""
    T = x.shape[0]
    head = [f"NO_OF_FRAMES\t{T}", "NO_OF_CAMERAS\t8", f"NO_OF_MARKERS\t{len(names)}", f"FREQUENCY\t{rate:g}",
            "NO_OF_ANALOG\t0", "ANALOG_FREQUENCY\t0", "DESCRIPTION\t--", "TIME_STAMP\t2024-01-01, 10:00:00.000\t1.0",
            "DATA_INCLUDED\t3D", "MARKER_NAMES\t" + "\t".join(names),
            "Frame\tTime\t" + "\t".join(f"{n} {a}" for n in names for a in "XYZ") + "\t"]
    rows = []
    for i in range(T):
        cells = [str(i + 1), f"{i / rate:.5f}"] + ["" if not np.isfinite(v) else f"{1e3 * v:.4f}" for v in x[i].ravel()]
        rows.append("\t".join(cells))
    path.write_text("\n".join(head + rows) + "\n")


@pytest.fixture
def tsv_file(tmp_path):
    t, glove = rigid_track(1500, 0.01, 0.0003, 0.0003, 0.1, 7)
    _, obj = rigid_track(1500, 0.01, 0.0003, 0.0, 0.1, 8)
    obj = obj + np.array([0.2, 0.0, 0.0])
    glove[200:210, 0] = np.nan
    path = tmp_path / "rec.tsv"
    _write_tsv(path, ["R_BACK1", "R_BACK2", "R_BACK3", "box_a", "box_b", "box_c"], np.concatenate([glove, obj], 1))
    return path


def test_cli_table(tsv_file, capsys):
    assert main(["noise", str(tsv_file), "--cluster", "box=box_a,box_b,box_c"]) == 0
    out = capsys.readouterr().out
    assert "right back (glove, 3 markers)" in out and "box (cluster, 3 markers)" in out
    assert "R_BACK1" in out and "box_c" in out and "yes" in out
    for col in ("frames", "white", "slow", "tau", "outliers", "gaps", "rigid"):
        assert col in out


def test_cli_json(tsv_file, capsys):
    assert main(["noise", str(tsv_file), "--cluster", "box=box_a,box_b,box_c", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    sets = {s["name"]: s for s in d["sets"]}
    assert set(sets) == {"right back", "box"}
    assert sets["right back"]["markers"][0]["gaps"]["count"] == 1
    assert sets["box"]["figures"]["white_sigma_m"] == pytest.approx(0.0003, rel=0.3)
    assert d["source"] == str(tsv_file) and d["frames"] == 1500


def test_cli_clusters_without_a_glove(tmp_path, capsys):
    _, obj = rigid_track(800, 0.01, 0.0003, 0.0, 0.1, 9)
    path = tmp_path / "obj.tsv"
    _write_tsv(path, ["p", "q", "r"], obj)
    assert main(["noise", str(path), "--cluster", "obj=p,q,r", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert [s["name"] for s in d["sets"]] == ["obj"] and d["notes"]


def test_cli_errors(tmp_path, tsv_file, capsys):
    bad = tmp_path / "bad.tsv"
    bad.write_text("this is not a QTM export\n1 2 3\n")
    assert main(["noise", str(bad)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err
    assert main(["noise", str(tmp_path / "missing.c3d")]) == 1
    assert "no such file" in capsys.readouterr().err
    assert main(["noise", str(tsv_file), "--cluster", "box=box_a,box_b,nope"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nope" in err
    with pytest.raises(SystemExit) as exc:
        main(["noise", str(tsv_file), "--cluster", "box=box_a,box_b"])
    assert exc.value.code == 2


# -- the real recordings (skipped where ../shared/real-data is absent) -------------------------------------
@pytest.fixture
def real_dir():
    d = Path(os.environ.get("DUALGRASP_REAL_DATA", REAL_DATA))
    if not d.is_dir():
        pytest.skip(f"real recordings not found at {d} (the shared/real-data folder is absent)")
    return d


def test_real_hand_embodiment(real_dir):
    from dualgrasp_fg.cli.noise import measure

    layout = Path(__file__).resolve().parents[1] / "examples/layouts/hand_embodiment_qualisys.toml"
    rep = measure(real_dir / "hand_embodiment_recording.tsv", layout,
                  {"pillow": ["pillow_top", "pillow_left", "pillow_right"]})
    sets = {s.name: s for s in rep.sets}
    assert sets["right back"].rigid is True  # the back-of-hand triad holds together
    assert sets["pillow"].rigid is False  # the pillow does not
    assert 0 < sets["right back"].figures.sigma_m < 0.001


def test_object_markers_measured_as_a_set():
    """The layout's object markers are one more set: rigid on a simulated (rigid) object, its figures the
    simulated ones; the gloves' sets are unchanged by them."""
    from drivers.sim import simulate

    white, slow, tau = 0.0003, 0.0004, 0.2
    kw = dict(seed=0, rate=120.0, grasps=4, noise="default", diode_sigma=white, diode_bias_sigma=slow,
              diode_bias_tau=tau)
    rep = noise.measure_recording(simulate("bottle", object_markers=4, **kw))
    sets = {s.name: s for s in rep.sets}
    obj = sets["object"]
    assert obj.rigid and [m.name for m in obj.markers] == ["OBJ1", "OBJ2", "OBJ3", "OBJ4"], obj.reason
    assert obj.figures.white_sigma_m == pytest.approx(white, rel=0.3)
    assert obj.figures.slow_sigma_m == pytest.approx(slow, rel=0.35)
    plain = {s.name: s for s in noise.measure_recording(simulate("bottle", **kw)).sets}
    assert "object" not in plain
    assert plain["left back"].figures == sets["left back"].figures


def test_real_errors_notebook(real_dir, monkeypatch):
    from .test_notebooks import _run

    monkeypatch.setenv("DUALGRASP_REAL_DATA", str(real_dir))
    text, images = _run("05_real_errors.ipynb")
    assert "hand_embodiment_recording.tsv: 6000 frames" in text and "ktk_kinematics_racing_propulsion.c3d: 700" in text
    assert "right back: holds together" in text and "pillow: does NOT hold together" in text
    assert images >= 2


def test_real_errors_notebook_skips_without_the_data(tmp_path, monkeypatch):
    from .test_notebooks import _run

    monkeypatch.setenv("DUALGRASP_REAL_DATA", str(tmp_path / "absent"))
    text, images = _run("05_real_errors.ipynb")
    assert "SKIPPED: the real recordings are not at" in text and images == 0


def test_cli_hdf5_with_calibration_session(tmp_path, capsys):
    from drivers.sim import simulate
    from dualgrasp_fg.io import save_recording

    path = save_recording(simulate("bottle", seed=0, rate=120.0, grasps=2), tmp_path / "sim.h5")
    assert main(["noise", str(path)]) == 0
    out = capsys.readouterr().out
    assert "left back (glove, 3 markers)" in out and "right back (glove, 3 markers)" in out
    assert "left grasp (grasp, 8 markers)" in out
    assert "left still (still, 8 markers)" in out and "presses" in out
    assert out.count(" yes") >= 2  # the simulator's back-of-hand diodes are rigid (default profile)


def test_set_figures_do_not_depend_on_the_world_frame():
    """Moving the whole world by one rigid transform leaves a set's pooled figures as they were, to rounding (the
    fit is equivariant, the reference shape is taken in its own principal axes, the pooled sums are traces);
    per-axis figures turn with the axes."""
    from scipy.spatial.transform import Rotation

    t, x = rigid_track(3000, 0.01, 0.0003, 0.0004, 0.15, 11, k=4)
    world_T_old = Rotation.from_rotvec([0.4, -1.1, 0.7]).as_matrix()
    moved = x @ world_T_old.T + np.array([1.5, -2.0, 0.3])
    a = noise.measure_set("s", t, x, list("abcd")).figures
    b = noise.measure_set("s", t, moved, list("abcd")).figures
    assert b.white_sigma_m == pytest.approx(a.white_sigma_m, rel=1e-7)
    assert b.slow_sigma_m == pytest.approx(a.slow_sigma_m, rel=1e-7)
    assert b.tau_s == pytest.approx(a.tau_s, rel=1e-6)
    assert b.kept == pytest.approx(a.kept, abs=1e-9)


def test_centred_lag_sums_closed_form_matches_the_matrix_sum():
    from dualgrasp_fg.noise.model import _centred_lag_sums

    for n, phi, n_lags in [(10, 0.5, 12), (37, 0.9, 20), (100, 0.0, 10), (5, 0.99, 3)]:
        idx = np.arange(n)
        for got, C in zip(_centred_lag_sums(n, phi, n_lags), (np.eye(n), phi ** np.abs(idx[:, None] - idx[None, :]))):
            M = C - C.mean(axis=0, keepdims=True) - C.mean(axis=1, keepdims=True) + C.mean()
            want = [np.trace(M, offset=L) if L < n else 0.0 for L in range(n_lags + 1)]
            assert np.allclose(got, want, atol=1e-12)


def test_fit_set_refits_only_the_frames_that_lost_a_marker():
    """The second rigid fit (without the outliers) refits only the frames that lost a marker: the same numbers
    as refitting every frame, as :func:`fit_set` did before."""
    from dualgrasp_fg.geometry import FIT_OK, rigid_fit_batch, transform_points
    from dualgrasp_fg.noise import sets

    t, x = rigid_track(3000, 0.01, 0.0003, 0.0005, 0.2, seed=5, k=4)
    rng = np.random.default_rng(2)
    hit = rng.choice(3000, 40, replace=False)
    x[hit, rng.integers(0, 4, 40)] += 0.01                      # outliers of 10 mm: frames that lose a marker
    x[rng.choice(3000, 60, replace=False), 1] = np.nan
    res = sets.fit_set(x)
    assert res.outlier.any(axis=1).sum() >= 30
    # every frame refitted, as before
    seen = np.all(np.isfinite(x), axis=-1)
    w = np.where(res.outlier, 0.0, seen.astype(float))
    T, status = rigid_fit_batch(res.shape, x, w, fast=True)        # fit_set's fits (the fast path)
    q = transform_points(T, res.shape)
    proj, kept = sets._projection(q, w * (status == FIT_OK)[:, None])
    np.testing.assert_array_equal(res.world_T_set, T)
    np.testing.assert_array_equal(res.used, status == FIT_OK)
    np.testing.assert_allclose(res.proj, proj, rtol=0, atol=1e-14)
    np.testing.assert_allclose(res.kept, kept, rtol=0, atol=1e-14)
    # and the pooled figures and verdict do not need the per-marker ones
    full, pooled = noise.measure_set("s", t, x, list("abcd")), noise.measure_set("s", t, x, list("abcd"),
                                                                               per_marker_figures=False)
    assert pooled.markers == () and len(full.markers) == 4
    assert (pooled.figures, pooled.rigid, pooled.reason) == (full.figures, full.rigid, full.reason)


def test_projection_is_the_three_operand_product():
    from dualgrasp_fg.noise import sets

    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4, 3)) * 0.03
    w = (rng.random((50, 4)) > 0.2).astype(float)
    P, kept = sets._projection(q, w)
    c = q - q.mean(axis=1, keepdims=True)
    J = np.zeros((50, 4, 3, 6))
    J[..., 0, 1], J[..., 0, 2] = c[..., 2], -c[..., 1]
    J[..., 1, 0], J[..., 1, 2] = -c[..., 2], c[..., 0]
    J[..., 2, 0], J[..., 2, 1] = c[..., 1], -c[..., 0]
    J[..., 3:] = np.eye(3)
    Jf = (J * (w > 0)[..., None, None]).reshape(50, 12, 6)
    N = np.linalg.pinv(np.einsum("tji,tjl->til", Jf, Jf), hermitian=True)
    inside = np.repeat(w > 0, 3, axis=1).astype(float)
    ref = (np.eye(12) - np.einsum("tji,til,tml->tjm", Jf, N, Jf)) * inside[:, :, None] * inside[:, None, :]
    np.testing.assert_allclose(P, ref, rtol=0, atol=1e-13)
