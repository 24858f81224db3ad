"""Geometry: the LS rigid fit of eq. 4 against independent oracles (gtsam.Pose3.Align, scipy's
Rotation.align_vectors), its error cases, rotation and pose means, SE(3) helpers."""

import gtsam
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dualgrasp_fg import geometry as geo
from dualgrasp_fg.errors import EstimationError

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def random_pose(rng, t_scale=1.0):
    return geo.make_pose(Rotation.random(random_state=rng).as_matrix(), t_scale * rng.standard_normal(3))


def gtsam_fit(src, dst):
    """``dst_T_src`` by gtsam: ``Pose3.Align(a, b)`` with 3xN matrices returns ``aTb`` with ``a = aTb * b``."""
    p = gtsam.Pose3.Align(np.ascontiguousarray(dst.T), np.ascontiguousarray(src.T))
    assert p is not None
    return p.matrix()


def scipy_rotation(src, dst, weights=None):
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    cs = (w[:, None] * src).sum(0) / w.sum()
    cd = (w[:, None] * dst).sum(0) / w.sum()
    R, _ = Rotation.align_vectors(dst - cd, src - cs, weights=w)
    return R.as_matrix()


# -- cross-checks against gtsam and scipy ---------------------------------------------------------------------


@pytest.mark.parametrize("unit", [1.0, 1e-3, 1e-6])
@pytest.mark.parametrize("n", [3, 4, 8, 30])
def test_fit_matches_gtsam_and_scipy_at_every_magnitude(unit, n):
    """evo's habit: the same random problems at unit magnitudes 1, 1e-3 and 1e-6, noise-free and noisy."""
    rng = np.random.default_rng(n)
    for _trial in range(10):
        T = random_pose(rng, unit)
        src = unit * rng.standard_normal((n, 3))
        exact = geo.transform_points(T, src)
        noisy = exact + 0.01 * unit * rng.standard_normal((n, 3))
        F = geo.rigid_fit(src, exact)
        assert geo.is_rotation(F[:3, :3])
        np.testing.assert_allclose(F[:3, :3], T[:3, :3], atol=1e-9)
        np.testing.assert_allclose(F[:3, 3], T[:3, 3], atol=1e-9 * unit)
        for dst in (exact, noisy):
            F = geo.rigid_fit(src, dst)
            G = gtsam_fit(src, dst)
            np.testing.assert_allclose(F[:3, :3], G[:3, :3], atol=1e-9)
            np.testing.assert_allclose(F[:3, 3], G[:3, 3], atol=1e-9 * unit)
            np.testing.assert_allclose(F[:3, :3], scipy_rotation(src, dst), atol=1e-9)


def test_fit_of_millimetre_spread_far_from_the_origin():
    """A glove's diodes a few millimetres apart, a metre from the world origin (the tracking volume)."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        T = random_pose(rng)
        src = np.array([1.0, -0.5, 1.2]) + 3e-3 * rng.standard_normal((6, 3))
        dst = geo.transform_points(T, src)
        F = geo.rigid_fit(src, dst)
        dt, dr = geo.pose_distance(F, T)
        assert dt < 1e-9 and dr < 1e-9
        G = gtsam_fit(src, dst)
        assert np.abs(F - G).max() < 1e-9


def test_near_collinear_sets_still_fit_exactly_and_agree_with_gtsam():
    rng = np.random.default_rng(2)
    for eps in (1e-2, 1e-4, 1e-6):
        for _ in range(10):
            T = random_pose(rng)
            s = rng.uniform(-0.1, 0.1, 6)
            src = np.c_[s, eps * rng.standard_normal(6), eps * rng.standard_normal(6)]
            dst = geo.transform_points(T, src)
            F = geo.rigid_fit(src, dst)
            dt, dr = geo.pose_distance(F, T)
            assert dr < 1e-15 / eps * 100 + 1e-12, (eps, dr)
            assert dt < 1e-15 / eps * 100 + 1e-12
            np.testing.assert_allclose(F, gtsam_fit(src, dst), atol=max(1e-9, 1e-14 / eps))


def test_reflection_case_planar_sets():
    """For coplanar points the cross-covariance has rank 2 and the plain ``V U^T`` is a reflection about half the
    time; the det-corrected fit must always give the exact proper rotation."""
    rng = np.random.default_rng(3)
    naive_reflections = 0
    for _ in range(40):
        T = random_pose(rng)
        src = np.c_[rng.standard_normal((5, 2)) * 0.05, np.zeros(5)] @ Rotation.random(random_state=rng).as_matrix().T
        dst = geo.transform_points(T, src)
        H = (src - src.mean(0)).T @ (dst - dst.mean(0))
        U, _, Vt = np.linalg.svd(H)
        naive_reflections += np.linalg.det(Vt.T @ U.T) < 0
        F = geo.rigid_fit(src, dst)
        assert np.linalg.det(F[:3, :3]) == pytest.approx(1.0, abs=1e-12)
        dt, dr = geo.pose_distance(F, T)
        assert dt < 1e-12 and dr < 1e-10
    assert naive_reflections > 0, "the test never exercised the reflection case"


def test_reflection_case_mirrored_data():
    """Mirrored (left-handed) data: the best orthogonal map is a reflection; the fit returns the best rotation,
    as gtsam and scipy do."""
    rng = np.random.default_rng(4)
    for _ in range(10):
        src = 0.05 * rng.standard_normal((8, 3))
        dst = src * np.array([1.0, 1.0, -1.0]) + 0.2
        F = geo.rigid_fit(src, dst)
        assert geo.is_rotation(F[:3, :3])
        np.testing.assert_allclose(F, gtsam_fit(src, dst), atol=1e-9)
        np.testing.assert_allclose(F[:3, :3], scipy_rotation(src, dst), atol=1e-9)
        # and it is the LS optimum among rotations: no random rotation does better
        r0 = np.sum(geo.fit_residuals(F, src, dst) ** 2)
        for _ in range(20):
            P = F @ geo.pose_exp(0.05 * rng.standard_normal(6))
            assert np.sum(geo.fit_residuals(P, src, dst) ** 2) >= r0 - 1e-15


# -- error cases -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("unit", [1.0, 1e-3])
def test_degenerate_inputs_raise(unit):
    rng = np.random.default_rng(5)
    line = unit * np.outer(rng.uniform(-1, 1, 5), [0.3, -0.2, 0.9]) + unit * 0.1
    with pytest.raises(EstimationError, match="collinear"):
        geo.rigid_fit(line, line + unit)
    same = np.tile(unit * np.array([0.3, 0.1, 1.0]), (4, 1))
    with pytest.raises(EstimationError, match="coincide"):
        geo.rigid_fit(same, same)
    two = unit * rng.standard_normal((2, 3))
    with pytest.raises(EstimationError, match="fewer than 3 common points"):
        geo.rigid_fit(two, two)
    # collinear on one side only is also undetermined
    pts = unit * rng.standard_normal((5, 3))
    with pytest.raises(EstimationError, match="collinear"):
        geo.rigid_fit(pts, line)


def test_min_spread_rejects_noisy_near_collinear_sets():
    """Four nails nearly in a row (1 mm off the line): exactly fittable, but with 5 mm of required spread they
    count as collinear, and a set spread 2 cm across passes."""
    rng = np.random.default_rng(14)
    row = np.c_[np.linspace(0, 0.06, 4), 1e-3 * rng.standard_normal(4), 1e-3 * rng.standard_normal(4)]
    T = random_pose(rng)
    dst = geo.transform_points(T, row)
    F = geo.rigid_fit(row, dst)
    assert geo.pose_distance(F, T)[1] < 1e-9
    with pytest.raises(EstimationError, match="collinear"):
        geo.rigid_fit(row, dst, min_spread=0.005)
    _, status = geo.rigid_fit_batch(row, dst, min_spread=0.005)
    assert status == geo.FIT_COLLINEAR
    wide = row + np.c_[np.zeros(4), [0.0, 0.02, -0.02, 0.01], np.zeros(4)]
    geo.rigid_fit(wide, geo.transform_points(T, wide), min_spread=0.005)


def test_nan_rows_are_not_common():
    rng = np.random.default_rng(6)
    T = random_pose(rng)
    src = 0.05 * rng.standard_normal((6, 3))
    dst = geo.transform_points(T, src) + 1e-3 * rng.standard_normal((6, 3))
    s, d = src.copy(), dst.copy()
    s[1] = np.nan
    d[4] = np.nan
    keep = [0, 2, 3, 5]
    np.testing.assert_allclose(geo.rigid_fit(s, d), geo.rigid_fit(src[keep], dst[keep]), atol=1e-14)
    # NaN in different rows of the two sets: only 2 common points remain
    s, d = src[:4].copy(), dst[:4].copy()
    s[0] = np.nan
    d[1] = np.nan
    with pytest.raises(EstimationError, match=r"fewer than 3 common points \(2 of 4"):
        geo.rigid_fit(s, d, what="grasp 3, frame 17")
    with pytest.raises(EstimationError, match="grasp 3, frame 17"):
        geo.rigid_fit(s, d, what="grasp 3, frame 17")


def test_bad_shapes_raise_clearly():
    with pytest.raises(EstimationError, match=r"\[N, 3\]"):
        geo.rigid_fit(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(EstimationError, match=r"\[N, 3\]"):
        geo.rigid_fit(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(EstimationError, match="weights"):
        geo.rigid_fit(np.eye(3), np.eye(3), weights=[1, -1, 1])


# -- weights and the batch form --------------------------------------------------------------------------------


def test_weights_equal_duplication_and_match_scipy():
    rng = np.random.default_rng(7)
    src = 0.05 * rng.standard_normal((5, 3))
    dst = geo.transform_points(random_pose(rng), src) + 2e-3 * rng.standard_normal((5, 3))
    w = np.array([1, 3, 2, 1, 4])
    Fw = geo.rigid_fit(src, dst, weights=w)
    Fd = geo.rigid_fit(np.repeat(src, w, axis=0), np.repeat(dst, w, axis=0))
    np.testing.assert_allclose(Fw, Fd, atol=1e-12)
    np.testing.assert_allclose(Fw[:3, :3], scipy_rotation(src, dst, w), atol=1e-9)
    w0 = np.array([1.0, 1.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(geo.rigid_fit(src, dst, weights=w0), geo.rigid_fit(src[w0 > 0], dst[w0 > 0]), atol=1e-12)


def test_batch_equals_loop_and_reports_status():
    rng = np.random.default_rng(8)
    B = 12
    src = 0.05 * rng.standard_normal((B, 8, 3))
    dst = np.stack([geo.transform_points(random_pose(rng), s) for s in src]) + 1e-3 * rng.standard_normal((B, 8, 3))
    dst[3, 2:] = np.nan                                     # 2 common points
    src[5] = np.outer(np.linspace(0, 1, 8), [1, 2, 3])      # collinear
    src[7] = 0.5                                            # coincident
    T, status = geo.rigid_fit_batch(src, dst)
    assert status[3] == geo.FIT_TOO_FEW and status[5] == geo.FIT_COLLINEAR and status[7] == geo.FIT_COINCIDENT
    for b in range(B):
        if status[b] == geo.FIT_OK:
            np.testing.assert_allclose(T[b], geo.rigid_fit(src[b], dst[b]), atol=1e-13)
        else:
            np.testing.assert_array_equal(T[b], np.eye(4))
            with pytest.raises(EstimationError):
                geo.rigid_fit(src[b], dst[b])
    # broadcasting one source set against many
    T1, s1 = geo.rigid_fit_batch(src[0], dst[:3])
    assert T1.shape == (3, 4, 4) and np.all(s1 == 0)
    np.testing.assert_allclose(T1[1], geo.rigid_fit(src[0], dst[1]), atol=1e-13)


# -- properties (hypothesis) -----------------------------------------------------------------------------------

seeds = st.integers(0, 2**32 - 1)


@SETTINGS
@given(seed=seeds, n=st.integers(3, 12), unit=st.sampled_from([1.0, 1e-3]))
def test_property_fit_recovers_any_motion(seed, n, unit):
    rng = np.random.default_rng(seed)
    src = unit * rng.standard_normal((n, 3))
    s = np.linalg.svd(src - src.mean(0), compute_uv=False)
    assume(s[1] > 1e-3 * s[0])
    T = random_pose(rng, unit)
    F = geo.rigid_fit(src, geo.transform_points(T, src))
    dt, dr = geo.pose_distance(F, T)
    assert dr < 1e-8 and dt < 1e-8 * unit


@SETTINGS
@given(seed=seeds, n=st.integers(3, 10))
def test_property_fit_is_symmetric_and_equivariant(seed, n):
    """fit(dst, src) = fit(src, dst)^-1, and moving either set by G moves the fit accordingly, with noise."""
    rng = np.random.default_rng(seed)
    src = 0.05 * rng.standard_normal((n, 3))
    s = np.linalg.svd(src - src.mean(0), compute_uv=False)
    assume(s[1] > 1e-2 * s[0])
    dst = geo.transform_points(random_pose(rng), src) + 5e-3 * rng.standard_normal((n, 3))
    F = geo.rigid_fit(src, dst)
    np.testing.assert_allclose(geo.rigid_fit(dst, src), geo.inverse_pose(F), atol=1e-9)
    G = random_pose(rng)
    np.testing.assert_allclose(geo.rigid_fit(geo.transform_points(G, src), dst), F @ geo.inverse_pose(G), atol=1e-9)
    np.testing.assert_allclose(geo.rigid_fit(src, geo.transform_points(G, dst)), G @ F, atol=1e-9)


# -- rotation and pose means -----------------------------------------------------------------------------------


def test_chordal_mean_is_gtsam_closest_rotation_of_the_mean_matrix():
    rng = np.random.default_rng(9)
    R0 = Rotation.random(random_state=rng).as_matrix()
    Rs = R0 @ Rotation.from_rotvec(0.2 * rng.standard_normal((7, 3))).as_matrix()
    w = rng.uniform(0.5, 2.0, 7)
    M = (w[:, None, None] * Rs).sum(0) / w.sum()
    np.testing.assert_allclose(geo.rotation_mean(Rs, w), gtsam.Rot3.ClosestTo(M).matrix(), atol=1e-12)


def test_rotation_means_are_rotations_and_agree_on_tight_clusters():
    rng = np.random.default_rng(10)
    for spread, tol in ((0.01, 1e-5), (0.1, 5e-3)):
        for _ in range(10):
            R0 = Rotation.random(random_state=rng).as_matrix()
            Rs = R0 @ Rotation.from_rotvec(spread * rng.standard_normal((5, 3))).as_matrix()
            c = geo.rotation_mean(Rs)
            k = geo.rotation_mean(Rs, method="karcher")
            assert geo.is_rotation(c) and geo.is_rotation(k)
            assert geo.rotation_distance(c, k) < tol
            # the Karcher mean is the zero of the mean log
            v = Rotation.from_matrix(k.T @ Rs).as_rotvec().mean(0)
            assert np.linalg.norm(v) < 1e-10


def test_rotation_mean_of_symmetric_pairs_and_equivariance():
    rng = np.random.default_rng(11)
    R0 = Rotation.random(random_state=rng).as_matrix()
    v = 0.3 * rng.standard_normal((3, 3))
    Rs = np.concatenate([R0 @ Rotation.from_rotvec(v).as_matrix(), R0 @ Rotation.from_rotvec(-v).as_matrix()])
    for method in ("chordal", "karcher"):
        assert geo.rotation_distance(geo.rotation_mean(Rs, method=method), R0) < 1e-12
        Q = Rotation.random(random_state=rng).as_matrix()
        P = Rotation.random(random_state=rng).as_matrix()
        lhs = geo.rotation_mean(Q @ Rs @ P, method=method)
        assert geo.rotation_distance(lhs, Q @ geo.rotation_mean(Rs, method=method) @ P) < 1e-10


def test_rotation_mean_errors():
    with pytest.raises(EstimationError, match="no unique mean"):
        geo.rotation_mean(np.stack([np.eye(3), Rotation.from_rotvec([0, 0, np.pi]).as_matrix()]))
    with pytest.raises(EstimationError, match=r"\[N, 3, 3\]"):
        geo.rotation_mean(np.zeros((0, 3, 3)))
    with pytest.raises(EstimationError, match="unknown method"):
        geo.rotation_mean(np.eye(3)[None], method="average")


def test_pose_mean_about_a_point_does_not_depend_on_the_world_origin():
    rng = np.random.default_rng(12)
    base = random_pose(rng)
    Ts = np.stack([base @ geo.pose_exp(0.05 * rng.standard_normal(6)) for _ in range(4)])
    c = rng.standard_normal(3)
    G = random_pose(rng, 5.0)  # a different world frame, far away
    moved = G @ Ts @ geo.inverse_pose(G)
    lhs = geo.pose_mean(moved, about=geo.transform_points(G, c))
    rhs = G @ geo.pose_mean(Ts, about=c) @ geo.inverse_pose(G)
    np.testing.assert_allclose(lhs, rhs, atol=1e-10)
    # about the origin it would depend on the world frame (why `about` exists)
    off = G @ geo.pose_mean(Ts) @ geo.inverse_pose(G) - geo.pose_mean(moved)
    assert np.abs(off).max() > 1e-6
    np.testing.assert_allclose(geo.pose_mean(np.stack([base] * 3), about=c), base, atol=1e-12)


# -- SE(3) helpers ---------------------------------------------------------------------------------------------


def test_log_exp_inverse_and_transform_agree_with_gtsam():
    rng = np.random.default_rng(13)
    for _ in range(20):
        T = random_pose(rng)
        p = gtsam.Pose3(T)
        np.testing.assert_allclose(geo.pose_log(T), gtsam.Pose3.Logmap(p), atol=1e-12)
        np.testing.assert_allclose(geo.pose_exp(geo.pose_log(T)), T, atol=1e-10)
        np.testing.assert_allclose(geo.inverse_pose(T), p.inverse().matrix(), atol=1e-12)
        x = rng.standard_normal((4, 3))
        np.testing.assert_allclose(geo.transform_points(T, x), np.array([p.transformFrom(xi) for xi in x]), atol=1e-12)
    Ts = np.stack([random_pose(rng) for _ in range(3)])
    np.testing.assert_allclose(geo.inverse_pose(Ts) @ Ts, np.tile(np.eye(4), (3, 1, 1)), atol=1e-12)
    x = rng.standard_normal((3, 5, 3))
    np.testing.assert_allclose(geo.transform_points(Ts, x)[1], geo.transform_points(Ts[1], x[1]), atol=1e-14)


@SETTINGS
@given(seed=seeds, where=st.sampled_from(["zero", "pi", "uniform"]))
def test_property_rotation_angle_near_zero_pi_and_uniform(seed, where):
    """jaxlie's habit: sample near the identity, near pi and uniformly."""
    rng = np.random.default_rng(seed)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = {"zero": 10 ** rng.uniform(-9, -2), "pi": np.pi - 10 ** rng.uniform(-9, -2),
             "uniform": rng.uniform(0, np.pi)}[where]
    R = Rotation.from_rotvec(angle * axis).as_matrix()
    assert geo.rotation_angle(R) == pytest.approx(angle, rel=1e-6, abs=1e-12)
    Q = Rotation.random(random_state=rng).as_matrix()
    assert geo.rotation_distance(Q, Q @ R) == pytest.approx(angle, rel=1e-6, abs=1e-12)


@SETTINGS
@given(seed=seeds, where=st.sampled_from(["zero", "pi", "uniform"]))
def test_property_lie_maps_are_gtsams_near_zero_pi_and_uniform(seed, where):
    """The batched SO(3)/SE(3) maps against gtsam.Rot3/Pose3, tangent (rotation, translation), near the identity,
    near pi and uniformly."""
    rng = np.random.default_rng(seed)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = {"zero": 10 ** rng.uniform(-9, -2), "pi": np.pi - 10 ** rng.uniform(-6, -2),
             "uniform": rng.uniform(0, np.pi)}[where]
    w = angle * axis
    R = gtsam.Rot3.Expmap(w)
    np.testing.assert_allclose(geo.so3_exp(w), R.matrix(), atol=1e-12)
    np.testing.assert_allclose(geo.so3_log(R.matrix()), gtsam.Rot3.Logmap(R), atol=1e-9)
    xi = np.r_[w, rng.standard_normal(3)]
    T = gtsam.Pose3.Expmap(xi)
    np.testing.assert_allclose(geo.se3_exp(xi), T.matrix(), atol=1e-12)
    # the log undoes the exp exactly (|w| < pi: one tangent); gtsam's Pose3.Logmap itself loses digits of the
    # translation within ~1e-3 rad of pi (4e-8 at seed 373, where its exp no longer gives T back to 2e-8)
    np.testing.assert_allclose(geo.se3_log(T.matrix()), xi, atol=1e-9)
    np.testing.assert_allclose(geo.se3_log(T.matrix()), gtsam.Pose3.Logmap(T), atol=1e-8 if where != "pi" else 1e-6)
    assert geo.pose_log is geo.se3_log and geo.pose_exp is geo.se3_exp
    U = gtsam.Pose3(random_pose(rng))
    np.testing.assert_allclose(geo.pose_between(U.matrix(), T.matrix()), U.between(T).matrix(), atol=1e-12)
    np.testing.assert_allclose(geo.hat(w) @ xi[3:], np.cross(w, xi[3:]), atol=1e-15)
    mid = geo.interp_poses(U.matrix(), T.matrix(), 0.5)
    np.testing.assert_allclose(mid, U.compose(gtsam.Pose3.Expmap(0.5 * gtsam.Pose3.Logmap(U.between(T)))).matrix(),
                               atol=1e-9)
