"""The contact rule's own error model: offset along the pad direction, direction error across it."""

import numpy as np
from scipy.spatial.transform import Rotation

from dualgrasp_fg.calibration import contact_model_covariance, contact_points, offset_directions

NAILS = np.array([[0, 0, 0.05], [0.0, 0.03, -0.03], [0, 0.01, -0.032], [0, -0.01, -0.031], [0, -0.03, -0.029]], float)


def test_covariance_matches_a_monte_carlo_of_offset_and_direction_errors():
    fingers = np.ones(5, bool)
    d = np.full(5, 0.011)
    so, sd = 0.0015, 0.2
    C = contact_model_covariance(NAILS, fingers, d, offset_std=so, direction_std=sd)
    u = offset_directions(NAILS, fingers)
    rng = np.random.default_rng(0)
    n = 20000
    samples = np.empty((n, 5, 3))
    for k in range(n):
        dd = d + so * rng.standard_normal(5)
        # a direction error: a rotation of sd radians (per axis, small) about an axis across u
        uu = np.empty_like(u)
        for j in range(5):
            w = sd * rng.standard_normal(3)
            w -= (w @ u[j]) * u[j]
            uu[j] = Rotation.from_rotvec(w).apply(u[j])
        samples[k] = NAILS + dd[:, None] * uu
    base = contact_points(NAILS, fingers, d)
    for j in range(5):
        emp = np.cov((samples[:, j] - base[j]).T)
        # first order: agrees to the second-order terms of a 0.2 rad error (a few percent)
        np.testing.assert_allclose(emp, C[j], atol=0.08 * np.abs(C[j]).max())


def test_no_contact_no_covariance():
    fingers = np.array([True, True, True, True, False])
    C = contact_model_covariance(NAILS, fingers, np.full(5, 0.011))
    assert np.isnan(C[4]).all() and np.isfinite(C[:4]).all()


def test_the_offset_uncertainty_rule_is_one_function():
    """Default offsets get the default offsets' uncertainty, other offsets the calibrated one, a given value wins."""
    from dualgrasp_fg.calibration import DEFAULT_OFFSET_STD, DEFAULT_OFFSETS
    from dualgrasp_fg.estimate._common import CALIBRATED_OFFSET_STD, offset_std

    assert offset_std(DEFAULT_OFFSETS).shape == (2, 5)
    assert np.all(offset_std(DEFAULT_OFFSETS) == DEFAULT_OFFSET_STD)
    assert np.all(offset_std(np.asarray(DEFAULT_OFFSETS) + 0.001) == CALIBRATED_OFFSET_STD)
    assert np.all(offset_std(DEFAULT_OFFSETS, 0.0002) == 0.0002)
    per_finger = np.arange(10.0).reshape(2, 5) * 1e-4
    np.testing.assert_array_equal(offset_std(DEFAULT_OFFSETS, per_finger), per_finger)


def test_contact_covariance_propagates_the_nails_and_adds_the_rule():
    """With no nail uncertainty the contact covariance is the rule's own; independent nails (a block diagonal, as
    the live estimator has them) add a positive semi-definite part; only the nails in use count."""
    from dualgrasp_fg.estimate._common import contacts_with_covariance

    fingers = np.array([True, True, True, True, False])
    d = np.full(5, 0.011)
    use = fingers.copy()
    zero = np.zeros((12, 12))
    pts, C0 = contacts_with_covariance(NAILS, fingers, d, zero, use, offset_std_hand=0.001, direction_std=0.2)
    np.testing.assert_array_equal(pts, contact_points(NAILS, fingers, d))
    rule = contact_model_covariance(NAILS, fingers, d, offset_std=0.001, direction_std=0.2)
    np.testing.assert_allclose(C0[:4], rule[:4], rtol=1e-12, atol=0)
    assert np.isnan(C0[4]).all()
    _, C1 = contacts_with_covariance(NAILS, fingers, d, 1e-6 * np.eye(12), use, offset_std_hand=0.001,
                                     direction_std=0.2)
    for j in range(4):
        assert np.linalg.eigvalsh(C1[j] - C0[j]).min() > -1e-18
        assert np.trace(C1[j] - C0[j]) > 1e-7
    none = np.zeros(5, bool)
    _, Cn = contacts_with_covariance(NAILS, fingers, d, np.zeros((0, 0)), none, offset_std_hand=0.001,
                                     direction_std=0.2)
    assert np.isnan(Cn).all()
