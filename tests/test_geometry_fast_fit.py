"""``rigid_fit_batch(..., fast=True)`` (:mod:`dualgrasp_fg._fit_fast`) against the SVD path it replaces: the same
status codes, and the same fits to rounding, at the cases where the two ways could part (reflections, three
points, planar, nearly collinear and coincident sets, spreads at the ``min_spread`` threshold, weights, broadcast
sources, very small and very large coordinates)."""

import numpy as np
import pytest

from dualgrasp_fg import geometry as geo


def _cases(rng, B=3000, k=8, unit=0.05):
    src = unit * rng.standard_normal((B, k, 3))
    R = geo.so3_exp(rng.standard_normal((B, 3)) * 2.0)
    dst = np.einsum("bij,bkj->bki", R, src) + rng.standard_normal((B, 1, 3)) + 0.02 * unit * rng.standard_normal(
        (B, k, 3))
    dst[rng.random((B, k)) < 0.4] = np.nan                     # every count of common points, 0 to k
    src[:100, :, 1:] = 0.0                                      # collinear source
    src[100:200, :, 2] = 0.0                                    # planar source
    src[200:250, :, 1:] = 1e-11 * unit * rng.standard_normal((50, k, 2))   # collinear to rounding
    dst[250:300] = dst[250:300, :1]                             # coincident targets
    dst[300:400] = -dst[300:400]                                # a reflection: the SVD's det correction
    src[400:450] = src[400:450, :1] + 1e-14 * rng.standard_normal((50, k, 3))  # coincident to rounding
    return src, dst


@pytest.mark.parametrize("unit", [1.0, 0.05, 1e-6])
@pytest.mark.parametrize("min_spread", [0.0, 0.3])
def test_fast_fit_equals_svd_fit(unit, min_spread):
    rng = np.random.default_rng(int(unit * 1e6) + int(10 * min_spread))
    src, dst = _cases(rng, unit=unit)
    ms = min_spread * unit
    for w in (None, rng.random(src.shape[:2])):
        T0, s0 = geo.rigid_fit_batch(src, dst, w, min_spread=ms)
        T1, s1 = geo.rigid_fit_batch(src, dst, w, min_spread=ms, fast=True)
        np.testing.assert_array_equal(s1, s0)
        # every status occurs, so each branch of the fast path is exercised
        assert set(np.unique(s0)) == {geo.FIT_OK, geo.FIT_TOO_FEW, geo.FIT_COINCIDENT, geo.FIT_COLLINEAR}
        np.testing.assert_allclose(T1[..., :3, :3], T0[..., :3, :3], rtol=0, atol=1e-11)
        np.testing.assert_allclose(T1[..., :3, 3], T0[..., :3, 3], rtol=0, atol=1e-11 * max(unit, 1.0))
        ok = s0 == geo.FIT_OK
        assert np.all(np.abs(np.linalg.det(T1[ok, :3, :3]) - 1.0) < 1e-12)


def test_fast_fit_at_the_spread_threshold_and_broadcast():
    """Spreads straddling ``min_spread`` by 1e-9 of it (the SVD decides those), one source against many."""
    rng = np.random.default_rng(3)
    base = np.c_[np.linspace(-0.03, 0.03, 6), np.zeros(6), np.zeros(6)]
    off = np.array([1.0, -1.0, 0.0, 0.0, -1.0, 1.0])      # centred and orthogonal to the row: s_1 = 2 h exactly
    spread = 0.005                                         # the test: s_1 < spread * sqrt(6)
    sets = []
    for f in (1 - 1e-9, 1 + 1e-9, 0.5, 2.0):
        h = f * spread * np.sqrt(6) / np.linalg.norm(off)
        sets.append(base + np.c_[np.zeros(6), h * off, np.zeros(6)])
    src = np.stack(sets)
    T = geo.make_pose(geo.so3_exp(rng.standard_normal(3)), rng.standard_normal(3))
    dst = geo.transform_points(T, src)
    _, s0 = geo.rigid_fit_batch(src, dst, min_spread=spread)
    _, s1 = geo.rigid_fit_batch(src, dst, min_spread=spread, fast=True)
    np.testing.assert_array_equal(s1, s0)
    assert s0.tolist() == [geo.FIT_COLLINEAR, geo.FIT_OK, geo.FIT_COLLINEAR, geo.FIT_OK]
    T0, b0 = geo.rigid_fit_batch(src[3], dst)
    T1, b1 = geo.rigid_fit_batch(src[3], dst, fast=True)
    np.testing.assert_array_equal(b1, b0)
    np.testing.assert_allclose(T1, T0, rtol=0, atol=1e-12)


def test_fast_fit_of_a_subset_gives_the_same_numbers():
    """Each fit's result is its own (not the batch's): fitting a subset of the frames, or the batch in two halves
    (as the estimator's two threads do), gives the same numbers bit for bit."""
    rng = np.random.default_rng(11)
    src, dst = _cases(rng, B=2000)
    T, s = geo.rigid_fit_batch(src, dst, fast=True)
    rows = rng.choice(2000, 300, replace=False)
    Ts, ss = geo.rigid_fit_batch(src[rows], dst[rows], fast=True)
    np.testing.assert_array_equal(Ts, T[rows])
    np.testing.assert_array_equal(ss, s[rows])
    halves = [geo.rigid_fit_batch(src[sl], dst[sl], fast=True)[0] for sl in (slice(0, 1000), slice(1000, 2000))]
    np.testing.assert_array_equal(np.concatenate(halves), T)
