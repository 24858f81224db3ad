"""The paper rule's direction error (calibration.rule_direction_moments, contact_surface.rule_error_from_comparisons,
contact_surface.pad_directions): the old fixed model where asked for, a thumbless finger row where the rule cannot
tell the direction, and the error measured on the recording by comparison with the fitted surface."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dualgrasp_fg.calibration import (
    contact_model_covariance,
    contact_points,
    offset_directions,
    rule_across_row,
    rule_direction_moments,
)
from dualgrasp_fg.contact_surface import pad_directions, rule_error_from_comparisons
from dualgrasp_fg.errors import DualgraspError
from dualgrasp_fg.estimate._graph_params import ContactUncertainty, GraphParams

from .test_contact_surface import OFFS, _sphere_grasps

D = np.full(5, 0.011)
# a thumb opposing four fingers in a row (x is the squeeze, y the row)
GRASP = np.array([[0.0, 0.0, 0.0], [0.05, 0.03, 0.0], [0.05, 0.01, 0.0], [0.05, -0.01, 0.0], [0.05, -0.03, 0.0]])


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _thumbless_row():
    """The grasp above with its thumb nail unseen (NaN): four fingers in a row along y, pads facing -x."""
    nails = GRASP.copy()
    nails[0] = np.nan
    return nails, np.ones(5, bool)


def test_fixed_mode_is_the_old_first_order_model():
    fingers = np.ones(5, bool)
    old = contact_model_covariance(GRASP, fingers, D, offset_std=0.0017, direction_std=0.25)
    M = rule_direction_moments(GRASP, fingers, 0.25, "fixed")
    new = contact_model_covariance(GRASP, fingers, D, offset_std=0.0017, direction_std=0.25, direction_moment=M)
    np.testing.assert_allclose(new, old, rtol=1e-12, atol=1e-20)
    # with the thumb nothing is flagged: "geometry" is the same angle with its along-the-pad part, 2 sigma^4 d²
    G = rule_direction_moments(GRASP, fingers, 0.25, "geometry")
    geo = contact_model_covariance(GRASP, fingers, D, offset_std=0.0017, direction_std=0.25, direction_moment=G)
    u = offset_directions(GRASP, fingers)
    for j in range(5):
        np.testing.assert_allclose(geo[j] - old[j], 2 * 0.25**4 * D[j] ** 2 * np.outer(u[j], u[j]), atol=1e-18)
    pd = pad_directions(GRASP[None], fingers[None], D[None], "paper", 0.25, "fixed")
    assert np.isnan(pd.moments).all() and pd.directions == (None,) and pd.direction_std == (0.25,)
    nails, fm = _thumbless_row()  # a flagged row (next test); "fixed" keeps the one angular uncertainty there too
    assert rule_across_row(nails, fm)[0].any()
    M = rule_direction_moments(nails, fm, 0.25, "fixed")
    u = offset_directions(nails, fm)
    for j in (1, 2, 3, 4):
        np.testing.assert_allclose(M[j], 0.25**2 * (np.eye(3) - np.outer(u[j], u[j])), atol=1e-15)


def test_a_thumbless_row_is_flagged_and_its_moment_holds_the_rules_90_degree_error():
    nails, fm = _thumbless_row()
    mask, row = rule_across_row(nails, fm)
    assert list(mask) == [False, True, True, True, True]
    assert abs(abs(row @ [0, 1, 0]) - 1) < 1e-12
    u = offset_directions(nails, fm)
    assert np.all(np.abs(u[1:] @ [0, 1, 0]) > 0.99)  # the rule's c - f runs along the row: 90° off the pads
    # the same fingers with the thumb seen, or thumbless nails spread in two dimensions, are not flagged
    assert not rule_across_row(GRASP, np.ones(5, bool))[0].any()
    spread = nails.copy()
    spread[2] += [0.0, 0.0, 0.03]
    spread[3] += [0.0, 0.0, -0.02]
    assert not rule_across_row(spread, fm)[0].any()
    # the truth: each pad faces somewhere across the row; e = d (u_true - u) against Sigma = d² M
    M = rule_direction_moments(nails, fm, 0.25, "geometry")
    C = contact_model_covariance(nails, fm, D, offset_std=0.0, direction_std=0.25, direction_moment=M)
    old = contact_model_covariance(nails, fm, D, offset_std=0.0017, direction_std=0.25)
    rng = np.random.default_rng(0)
    phi = rng.uniform(0, 2 * np.pi, 4000)
    for j in (1, 2, 3, 4):
        assert np.trace(C[j]) > 4 * np.trace(old[j])  # the std grows where the geometry is ambiguous
        ut = np.cos(phi)[:, None] * [1.0, 0, 0] + np.sin(phi)[:, None] * [0, 0, 1.0]
        e = D[j] * (ut - u[j])
        nees = np.einsum("ni,ij,nj->n", e, np.linalg.inv(C[j]), e)
        assert 2.8 < nees.mean() < 3.2, nees.mean()
        emp = e.T @ e / len(e)
        np.testing.assert_allclose(emp, C[j], atol=0.05 * np.abs(C[j]).max())
        # the old fixed model makes the same error tens of sigmas
        assert np.mean(np.einsum("ni,ij,nj->n", e, np.linalg.inv(old[j]), e)) > 20


def _rotated(u, theta, rng):
    """``u`` ``[n, 3]`` each turned by its angle ``theta`` ``[n]`` about a random axis across it."""
    w = _unit(np.cross(u, rng.standard_normal(u.shape)))
    return np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * w


def test_comparisons_recover_an_injected_heavy_tailed_direction_error():
    rng = np.random.default_rng(1)
    n = 4000
    fitted = _unit(rng.standard_normal((n, 3)))
    # a scatter of 0.1 rad per axis, and one rule in ten failing by 60-90°
    theta = 0.1 * np.sqrt(rng.chisquare(2, n))
    fail = rng.random(n) < 0.1
    theta[fail] = rng.uniform(np.pi / 3, np.pi / 2, fail.sum())
    rule = _rotated(fitted, theta, rng)
    e = rule_error_from_comparisons(rule, fitted, prior_std=0.25, prior_weight=0)
    assert e.n == n
    np.testing.assert_allclose(e.sin2, np.mean(np.sin(theta) ** 2), rtol=1e-9)
    np.testing.assert_allclose(e.chord2, np.mean((1 - np.cos(theta)) ** 2), rtol=1e-9)
    # the population's moments: 0.9 E[sin²] of the scatter + 0.1 that of the failures
    scat = np.mean(np.sin(0.1 * np.sqrt(rng.chisquare(2, 200000))) ** 2)
    fails = np.mean(np.sin(rng.uniform(np.pi / 3, np.pi / 2, 200000)) ** 2)
    pop = 0.9 * scat + 0.1 * fails
    assert abs(e.sin2 - pop) < 0.1 * pop
    # larger errors -> a larger std; the contacts' NEES with the measured moments is about 3 on average
    small = rule_error_from_comparisons(_rotated(fitted, 0.05 * np.sqrt(rng.chisquare(2, n)), rng), fitted, 0.25, 0)
    assert small.std < e.std
    u = fitted[:500]
    ut = _rotated(u, theta[:500], rng)
    dd = 0.011
    nees = []
    for k in range(500):
        P = np.outer(u[k], u[k])
        S = dd**2 * (e.chord2 * P + 0.5 * e.sin2 * (np.eye(3) - P))
        err = dd * (ut[k] - u[k])
        nees.append(err @ np.linalg.solve(S, err))
    assert 2.6 < np.mean(nees) < 3.4, np.mean(nees)


def test_few_comparisons_lean_on_the_prior_and_many_take_over():
    rng = np.random.default_rng(2)
    fitted = _unit(rng.standard_normal((400, 3)))
    rule = _rotated(fitted, np.full(400, 0.6), rng)  # every rule 0.6 rad off
    none = rule_error_from_comparisons(rule[:0], fitted[:0], prior_std=0.25)
    assert none.n == 0 and np.isnan(none.rms_deg)
    np.testing.assert_allclose(none.std, 0.25, rtol=1e-12)  # no comparison: the fixed value
    few = rule_error_from_comparisons(rule[:3], fitted[:3], prior_std=0.25)
    many = rule_error_from_comparisons(rule, fitted, prior_std=0.25)
    target = np.sqrt(np.sin(0.6) ** 2 / 2)
    assert 0.25 < few.std < many.std < target + 1e-9
    assert abs(many.std - target) < 0.01
    np.testing.assert_allclose(many.rms_deg, np.degrees(0.6), rtol=1e-6)


def _ball_grasps(rng, n=8, r=0.04):
    """:func:`tests.test_contact_surface._sphere_grasps` with each grasp's offsets."""
    nails, normals = _sphere_grasps(rng, n, r)
    return nails, normals, np.tile(OFFS, (n, 1))


def test_the_recordings_own_comparison_measures_the_rules_error_on_a_ball():
    """On a ball the rule errs by 10-30° (its squeeze misses the centre); the surface fit's directions are
    right, so the comparison measured by pad_directions is the rule's own error against the true normals."""
    nails, normals, offs = _ball_grasps(np.random.default_rng(3))
    fingers = np.ones(nails.shape[:2], bool)
    rule = np.stack([offset_directions(nails[g], fingers[g]) for g in range(len(nails))])
    true_sin2 = np.mean(1 - np.einsum("gfi,gfi->gf", rule, -normals) ** 2)
    pd = pad_directions(nails, fingers, offs, "paper", 0.25, "calibrated")
    e = pd.rule_error
    assert e is not None and e.n == fingers.sum()
    measured = (e.sin2 * (e.n + 5) - 5 * 2 * 0.25**2) / e.n  # undo the prior's weight
    assert abs(measured - true_sin2) < 0.02 * true_sin2
    assert pd.directions == (None,) * len(nails)  # the paper's directions: the estimate does not change
    # the moments are those of the measured error at every contact
    M = pd.moments[0, 1]
    u = rule[0, 1]
    np.testing.assert_allclose(M, e.chord2 * np.outer(u, u) + 0.5 * e.sin2 * (np.eye(3) - np.outer(u, u)))
    # surface rule: the fitted contacts keep the fit's own uncertainty (no moment)
    ps = pad_directions(nails, fingers, offs, "surface", 0.25)
    assert ps.mode == "calibrated" and np.isnan(ps.moments).all()
    assert np.all(np.isfinite(np.asarray(ps.direction_std)))
    pts = contact_points(nails[0], fingers[0], offs[0], ps.directions[0])
    np.testing.assert_allclose(pts, nails[0] - offs[0][:, None] * normals[0], atol=1e-4)


def test_the_option_and_its_checks():
    assert ContactUncertainty().rule_error is None
    assert GraphParams().with_(contact_rule_error="fixed").contacts.rule_error == "fixed"
    with pytest.raises(DualgraspError, match="rule_error"):
        ContactUncertainty(rule_error="gaussian")
    with pytest.raises(DualgraspError, match="rule_error"):
        pad_directions(GRASP[None], np.ones((1, 5), bool), D[None], "paper", 0.25, "bogus")
    with pytest.raises(DualgraspError, match="calibrated"):
        rule_direction_moments(GRASP, np.ones(5, bool), 0.25, "calibrated")


def test_the_graph_report_passes_the_moments_to_the_contacts():
    """The graph's hook (estimate._graph_report.pad_directions) gives the thumbless row its moments, the fixed
    model none, and contacts_with_covariance turns them into the covariance of contact_model_covariance."""
    from types import SimpleNamespace

    from dualgrasp_fg.estimate._common import contacts_with_covariance
    from dualgrasp_fg.estimate._graph_report import pad_directions as report_pad_directions

    nails, fm = _thumbless_row()
    timeline = SimpleNamespace(grasps=[SimpleNamespace(finger_mask=fm, hand=0),
                                       SimpleNamespace(finger_mask=np.ones(5, bool), hand=1)])
    diode_sets = [np.vstack([nails, np.zeros((4, 3))]), np.vstack([GRASP, np.zeros((4, 3))])]
    offsets = np.tile(D, (2, 1))
    pd = report_pad_directions(timeline, diode_sets, offsets, ContactUncertainty(direction="paper"))
    dirs, dstd, moms = list(pd.directions), list(pd.direction_std), list(pd.moments)
    assert dirs == [None, None] and dstd == [0.25, 0.25]
    assert np.isfinite(moms[0][1:]).all() and np.isnan(moms[0][0]).all()
    u = offset_directions(GRASP, np.ones(5, bool))
    P = np.outer(u[2], u[2])
    np.testing.assert_allclose(moms[1][2], 2 * 0.25**4 * P + 0.25**2 * (np.eye(3) - P), atol=1e-15)
    fixed = report_pad_directions(timeline, diode_sets, offsets,
                                  ContactUncertainty(direction="paper", rule_error="fixed")).moments
    assert np.isnan(np.asarray(fixed)).all()
    use = fm & np.isfinite(nails[:, 0])
    _, C = contacts_with_covariance(nails, fm, D, np.zeros((12, 12)), use, offset_std_hand=0.0017,
                                    direction_std=0.25, direction_moment=moms[0])
    want = contact_model_covariance(nails, fm, D, offset_std=0.0017, direction_std=0.25, direction_moment=moms[0])
    np.testing.assert_allclose(C[1:], want[1:], rtol=1e-12)


def test_the_along_the_pad_part_matches_a_rayleigh_angle():
    """A direction off by a Rayleigh angle (sigma per axis) pulls the contact d (1 - cos theta) towards the nail:
    "geometry"'s 2 sigma^4 is that second moment to leading order, so with a calibrated offset's small
    uncertainty the error along the pad is still covered (the fixed model leaves it out)."""
    rng = np.random.default_rng(4)
    sigma = 0.25
    theta = sigma * np.sqrt(rng.chisquare(2, 200000))
    emp = np.mean((1 - np.cos(theta)) ** 2)
    assert abs(emp - 2 * sigma**4) < 0.1 * 2 * sigma**4
    fingers = np.ones(5, bool)
    u = offset_directions(GRASP, fingers)
    G = rule_direction_moments(GRASP, fingers, sigma, "geometry")
    F = rule_direction_moments(GRASP, fingers, sigma, "fixed")
    for j in range(5):
        assert u[j] @ F[j] @ u[j] < 1e-15
        np.testing.assert_allclose(u[j] @ G[j] @ u[j], 2 * sigma**4, rtol=1e-12)


def test_the_summary_names_each_contacts_source_and_the_thumbless_rows():
    """What a model records in meta["contacts"]: the rule-error model, the measured error where there is one,
    each contact's source and the thumbless-row contacts."""
    nails, fm = _thumbless_row()
    pd = pad_directions(np.stack([nails, GRASP]), np.stack([fm, np.ones(5, bool)]), np.tile(D, (2, 1)), "paper", 0.25)
    s = pd.summary()
    assert s["rule_error"] == "geometry" and s["rule_error_measured"] is None
    assert s["per_grasp"] == [["", "rule", "rule", "rule", "rule"], ["rule"] * 5]
    assert s["sources"] == {"rule": 9} and s["across_row"] == 4
    # one finger in contact: the rule gives no direction, so there is no contact and no source
    lone = pad_directions(GRASP[None], np.array([[False, True, False, False, False]]), D[None], "paper", 0.25)
    assert lone.summary()["per_grasp"] == [[""] * 5] and lone.summary()["sources"] == {}
    balls, _, offs = _ball_grasps(np.random.default_rng(3))
    fb = np.ones(balls.shape[:2], bool)
    fit = pad_directions(balls, fb, offs, "surface", 0.25).summary()
    assert fit["rule_error"] == "calibrated" and fit["rule_error_measured"]["n"] > 0
    assert sum(fit["sources"].values()) == fb.sum() and fit["sources"].get("sphere", 0) > 0
    assert len(fit["per_grasp"]) == len(balls)


def test_a_graph_model_records_its_contacts_error_model():
    from drivers.sim import simulate
    from dualgrasp_fg.model import ObjectModel
    from dualgrasp_fg.pipeline import reconstruct

    rec = simulate("bottle", seed=1, rate=40.0, grasps=4, noise="default", calibration=False)
    from dualgrasp_fg.estimate.graph import GraphParams

    paper = reconstruct(rec, "graph", estimator_params=GraphParams().with_(contact_direction="paper")).model
    assert paper.meta["contacts"]["direction"] == "paper" and paper.meta["contacts"]["rule_error"] == "geometry"
    m = reconstruct(rec, "graph").model
    c = m.meta["contacts"]
    assert c["direction"] == "surface" and c["rule_error"] == "calibrated"
    n = sum(int(np.isfinite(g.contacts).all(axis=1).sum()) for g in m.grasps)
    assert sum(c["sources"].values()) == n and len(c["per_grasp"]) == len(m.grasps)
    assert ObjectModel.from_dict(json.loads(json.dumps(m.to_dict()))).meta["contacts"] == c
