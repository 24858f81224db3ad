"""Features (Section IV): grasp direction/center, two-step clustering, approach vectors, GOBBs, helpers."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dualgrasp_fg import features as F
from dualgrasp_fg.errors import FeatureError
from dualgrasp_fg.layout import FINGERS
from dualgrasp_fg.model import Approach

from ._truth_model import DRILL_HANDLE, Cylinder, cylinder_grasp, make_grasp, model_of, synthetic_drill


def angle_deg(a, b):
    return math.degrees(math.acos(min(1.0, abs(float(np.dot(a, b)) / np.linalg.norm(a) / np.linalg.norm(b)))))


# -- eqs. 10-11 ------------------------------------------------------------------------------------------


def test_direction_and_center_by_hand():
    # thumb at the origin, four fingers on a line x = 0.06, y = -0.03 .. 0.03: middle points at x = 0.03
    contacts = np.array([[0, 0, 0], [0.06, -0.03, 0], [0.06, -0.01, 0], [0.06, 0.01, 0], [0.06, 0.03, 0]], float)
    D, c = F.direction_and_center(contacts, FINGERS)
    np.testing.assert_allclose(c, [0.03, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(D, [0.0, 1.0, 0.0], atol=1e-12)  # thumb-index side towards the little finger
    # the sign convention follows the finger order, not the coordinates
    flipped = contacts.copy()
    flipped[1:, 1] *= -1
    D2, _ = F.direction_and_center(flipped, FINGERS)
    np.testing.assert_allclose(D2, [0.0, -1.0, 0.0], atol=1e-12)


def test_direction_needs_thumb_and_two_middle_points():
    contacts = np.array([[0, 0, 0], [0.06, -0.03, 0], [0.06, -0.01, 0], [np.nan] * 3, [np.nan] * 3])
    D, c = F.direction_and_center(contacts, ("index", "middle", "ring", "little"))  # no thumb in the atom
    assert D is None and c is None
    D, c = F.direction_and_center(contacts, ("thumb", "index"))  # one middle point: a center, no direction
    assert D is None
    np.testing.assert_allclose(c, [0.03, -0.015, 0.0])
    D, c = F.direction_and_center(contacts, FINGERS)  # ring, little unseen (NaN): two middle points remain
    np.testing.assert_allclose(np.abs(D), [0, 1, 0], atol=1e-12)


def test_center_covariance_matches_sampling():
    rng = np.random.default_rng(3)
    c, d = cylinder_grasp(DRILL_HANDLE, 0.06, 0.3, rng)
    A = rng.standard_normal((5, 3, 3)) * 1e-3
    covs = np.einsum("kij,klj->kil", A, A) + 1e-8 * np.eye(3)
    for rho in (0.0, 0.6, 1.0):
        g = dataclasses.replace(make_grasp(0, 0, c, d), contact_cov=covs)
        P = F.center_covariance(g, rho)
        # draws with the modelled correlation: e_k = sqrt(1-rho) S_k z_k + sqrt(rho) S_k z_0
        S = np.stack([F._sqrtm_psd(C) for C in covs])
        n = 40000
        z = math.sqrt(1 - rho) * rng.standard_normal((n, 5, 3)) + math.sqrt(rho) * rng.standard_normal((n, 1, 3))
        pts = c + np.einsum("kij,nkj->nki", S, z)
        centers = np.stack([F.direction_and_center(p, FINGERS)[1] for p in pts[:4000]])
        # the center is linear in the contacts: the weights reproduce it exactly
        w = F.center_weights([0, 1, 2, 3, 4])
        np.testing.assert_allclose(centers, np.einsum("k,nki->ni", w, pts[:4000]), atol=1e-14)
        emp = np.cov(np.einsum("k,nki->ni", w, pts).T)
        np.testing.assert_allclose(P, emp, atol=0.05 * np.abs(P).max())
    assert F.center_covariance(make_grasp(0, 0, c, d, cov=False)) is None


# -- eq. 12 ----------------------------------------------------------------------------------------------


def _unit(deg):
    return np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg)), 0.0])


def test_clustering_thresholds_are_inclusive_and_parameters():
    c = [np.zeros(3), np.array([0.05, 0, 0])]
    assert list(F.cluster_grasps([_unit(0), _unit(20)], c)) == [0, 0]
    assert list(F.cluster_grasps([_unit(0), _unit(20.5)], c)) == [-1, -1]  # singletons are unclustered
    assert list(F.cluster_grasps([_unit(0), _unit(20.5)], c, F.FeatureParams(angle_threshold_deg=25))) == [0, 0]
    assert list(F.cluster_grasps([_unit(0), _unit(180)], c)) == [0, 0]  # |cos|: the sign does not count
    far = [np.zeros(3), np.array([0.081, 0, 0])]
    assert list(F.cluster_grasps([_unit(0), _unit(0)], far)) == [-1, -1]
    assert list(F.cluster_grasps([_unit(0), _unit(0)], far, F.FeatureParams(distance_threshold_m=0.09))) == [0, 0]
    assert list(F.cluster_grasps([_unit(0), _unit(0)], far, F.FeatureParams(min_body_size=1))) == [0, 1]


def test_clustering_is_two_step_single_linkage():
    # step 1 chains 0 -> 15 -> 30 degrees (single linkage); step 2 splits that group by distance,
    # chaining centers 70 mm apart; grasp 3 is near grasp 0 but points elsewhere; grasp 4 has no direction
    dirs = [_unit(0), _unit(15), _unit(30), _unit(90), None, _unit(30)]
    centers = [np.zeros(3), np.array([0.07, 0, 0]), np.array([0.14, 0, 0]), np.array([0.01, 0, 0]),
               np.zeros(3), np.array([0.5, 0, 0])]
    paper = F.FeatureParams(colocation_m=0.0)
    labels = F.cluster_grasps(dirs, centers, paper)
    assert list(labels) == [0, 0, 0, -1, -1, -1]
    # distance links are taken within the step-1 group only: grasp 3 cannot bridge grasps 0 and 5
    dirs2 = [_unit(0), _unit(90), _unit(0)]
    centers2 = [np.zeros(3), np.array([0.07, 0, 0]), np.array([0.14, 0, 0])]
    assert list(F.cluster_grasps(dirs2, centers2, paper)) == [-1, -1, -1]
    # beyond the paper: co-located centers (10 mm, under colocation_m = 20 mm) link whatever their directions
    assert list(F.cluster_grasps(dirs, centers)) == [0, 0, 0, 0, -1, -1]
    assert list(F.cluster_grasps(dirs, centers, F.FeatureParams(colocation_m=0.009))) == [0, 0, 0, -1, -1, -1]
    with pytest.raises(FeatureError, match="2 directions but 1 centers"):
        F.cluster_grasps(dirs2[:2], centers2[:1])


def test_bodies_are_numbered_by_first_grasp():
    dirs = [_unit(90), _unit(0), _unit(90), _unit(0)]
    centers = [np.zeros(3), np.ones(3), np.zeros(3), np.ones(3)]
    assert list(F.cluster_grasps(dirs, centers)) == [0, 1, 0, 1]


# -- the whole of Section IV on a drill-like object ------------------------------------------------------


@pytest.fixture(scope="module")
def drills():
    out = []
    for seed in range(4):
        m, truth, parts, axes = synthetic_drill(seed)
        out.append((m, F.extract_features(m), truth, parts, axes))
    return out


def test_drill_two_bodies_match_the_parts(drills):
    for _m, fm, _truth, parts, axes in drills:
        assert len(fm.bodies) == 2
        assert F.adjusted_rand_index(F.body_labels(fm), parts) == 1.0
        for b in fm.bodies:
            part = parts[b.grasps[0]]
            assert angle_deg(b.axis, axes[part]) < 10.0
            for gid in b.grasps:
                assert angle_deg(fm.grasps[gid].gobb.axes[0], axes[part]) < 10.0


def test_drill_approach_vectors_handle_consistent_core_spread(drills):
    """The paper, Section V: handle approach vectors consistent, core ones spread."""
    for _m, fm, _truth, parts, _axes in drills:
        spread = F.approach_spread_deg(fm)
        by_part = {parts[b.grasps[0]]: spread[b.id] for b in fm.bodies}
        assert by_part["handle"] < 15.0
        assert by_part["core"] > 40.0
        # every approach vector points from the hand to its grasp center
        for g in fm.grasps:
            np.testing.assert_allclose(
                g.approach.direction, (g.center - g.approach.origin) / np.linalg.norm(g.center - g.approach.origin))


def test_gobb_containment_own_and_true_points(drills):
    for m, fm, truth, _parts, _axes in drills:
        assert F.gobb_containment(fm) == 1.0
        # the paper's tight box holds the model's points only; the 2-sigma margin holds the true ones too
        assert F.gobb_containment(fm, truth) >= 0.95
        tight = F.extract_features(m, F.FeatureParams(margin_sigma=0.0))
        assert F.gobb_containment(tight) == 1.0
        for g, t in zip(fm.grasps, tight.grasps):
            assert np.all(g.gobb.extents >= t.gobb.extents)


def test_gobb_axes_orthonormal_and_second_axis_through_approach_origin(drills):
    m, fm, *_ = drills[0]
    for b in fm.bodies:
        o = np.mean([fm.grasps[i].center for i in b.grasps], axis=0)
        for i in b.grasps:
            g = fm.grasps[i]
            R = g.gobb.axes
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) > 0
            np.testing.assert_allclose(R[0], b.axis, atol=1e-12)  # v1 is common to the body
            # v2 lies in the plane of the body axis line and a_i, pointing towards a_i
            rel = g.approach.origin - o
            assert abs(rel @ R[2]) < 1e-12 and rel @ R[1] > 0


def test_features_frozen_in_frozen_out_and_idempotent(drills):
    m, fm, *_ = drills[0]
    assert all(g.center is None and g.body is None for g in m.grasps) and m.bodies == ()
    assert fm.grasps[0].center.flags.writeable is False
    again = F.extract_features(fm)
    for a, b in zip(fm.grasps, again.grasps):
        assert a.body == b.body
        np.testing.assert_array_equal(a.gobb.extents, b.gobb.extents)
        np.testing.assert_array_equal(a.gobb.extents_std, b.gobb.extents_std)  # same seed, same draws


def test_rigid_motion_of_the_model_moves_the_features():
    """Moving the whole object frame by one rigid transform changes no body and no extent."""
    m, truth, parts, axes = synthetic_drill(1)
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    R = q * np.sign(np.linalg.det(q))
    t = np.array([0.3, -1.0, 0.7])
    moved = []
    for g in m.grasps:
        covs = np.einsum("ij,kjl,ml->kim", R, g.contact_cov, R)
        moved.append(dataclasses.replace(g, contacts=g.contacts @ R.T + t, diodes_object=g.diodes_object @ R.T + t,
                                         contact_cov=covs))
    a = F.extract_features(m, F.FeatureParams(n_samples=0))
    b = F.extract_features(dataclasses.replace(m, grasps=tuple(moved)), F.FeatureParams(n_samples=0))
    assert [g.body for g in a.grasps] == [g.body for g in b.grasps]
    for ga, gb in zip(a.grasps, b.grasps):
        np.testing.assert_allclose(gb.center, ga.center @ R.T + t, atol=1e-12)
        np.testing.assert_allclose(gb.gobb.extents, ga.gobb.extents, atol=1e-12)
        np.testing.assert_allclose(gb.gobb.center, ga.gobb.center @ R.T + t, atol=1e-12)
        np.testing.assert_allclose(np.abs(np.sum(gb.gobb.axes * (ga.gobb.axes @ R.T), axis=1)), 1.0, atol=1e-9)


def test_grasp_order_does_not_change_bodies():
    m, truth, parts, axes = synthetic_drill(2)
    perm = np.random.default_rng(1).permutation(len(m.grasps))
    shuffled = model_of([dataclasses.replace(m.grasps[k], id=i) for i, k in enumerate(perm)])
    a, b = F.extract_features(m), F.extract_features(shuffled)
    assert F.adjusted_rand_index([a.grasps[k].body for k in perm], [g.body for g in b.grasps]) == 1.0


def test_extents_std_follows_the_contact_noise():
    stds = []
    for sigma in (0.001, 0.004):
        m, truth, parts, axes = synthetic_drill(0, sigma=sigma)
        fm = F.extract_features(m, F.FeatureParams(n_samples=400, seed=5))
        stds.append(np.mean([g.gobb.extents_std for g in fm.grasps], axis=0))
    ratio = stds[1] / stds[0]
    assert np.all((ratio > 2.5) & (ratio < 6.0)), ratio
    # and against a brute-force resampling of the whole model, for one body's box extents
    m, truth, parts, axes = synthetic_drill(0, sigma=0.002)
    fm = F.extract_features(m, F.FeatureParams(n_samples=400, seed=5))
    rng = np.random.default_rng(9)
    ext = []
    for _ in range(150):
        noisy = [dataclasses.replace(g, contacts=g.contacts + rng.normal(0, 0.002, (5, 3))) for g in m.grasps]
        ext.append(F.extract_features(dataclasses.replace(m, grasps=tuple(noisy)),
                                      F.FeatureParams(n_samples=0, margin_sigma=0)).grasps[0].gobb.extents)
    brute = np.std(ext, axis=0)
    np.testing.assert_allclose(fm.grasps[0].gobb.extents_std, brute, rtol=0.35)


def test_the_sampled_extents_are_each_draws_own_boxes():
    # the Monte Carlo's extents (taken over the hull of each draw's points) are build_gobb's boxes of that draw,
    # whose extents are taken over every point; also where a draw's points lie on a line of the plane
    from dualgrasp_fg.features.gobb import build_gobb
    from dualgrasp_fg.features.uncertainty import _batched_extents, _plane_widths

    rng = np.random.default_rng(3)
    S, M, n = 6, 60, 4
    pts = rng.normal(size=(S, M, 3)) * [0.08, 0.03, 0.02]
    pts[1] = np.outer(rng.normal(size=M), [0.0, 1.0, 1.0]) + rng.normal(size=(M, 1)) * [1.0, 0.0, 0.0]
    pts[2, 2:] = pts[2, :2].mean(axis=0)                      # all but two points at one place
    W = np.zeros((2, M))
    W[0, :30], W[1, 30:] = 1 / 30, 1 / 30
    origins = rng.normal(size=(S, n, 3)) * 0.1
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    v1 = rng.normal(size=(S, 3))
    v1[1] = [1.0, 0.0, 0.0]
    v1 /= np.linalg.norm(v1, axis=1, keepdims=True)
    ext = _batched_extents(pts, W, origins, dirs, v1)
    for s in range(S):
        centre = (W @ pts[s]).mean(axis=0)
        for k in range(n):
            box = build_gobb(pts[s], v1[s], centre, Approach(origin=origins[s, k], direction=dirs[k]))
            np.testing.assert_allclose(ext[s, k], box.extents, rtol=1e-12, atol=1e-15)
    two = _batched_extents(pts[:, :2], W[:, :2] * 15, origins[:, 1:], dirs[1:], v1)   # two points a draw
    for s in range(S):
        box = build_gobb(pts[s, :2], v1[s], (W[:, :2] * 15 @ pts[s, :2]).mean(axis=0),
                         Approach(origin=origins[s, 1], direction=dirs[1]))
        np.testing.assert_allclose(two[s, 0], box.extents, rtol=1e-12, atol=1e-15)
    # a box without a second axis (its approach along the body axis, from a point on it: zero rows) has zero
    # widths, and the plane's hull does not depend on it
    axes = np.stack([np.zeros((2, 3)), [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
    widths = _plane_widths(pts[0], np.array([1.0, 0.0, 0.0]), axes)
    np.testing.assert_allclose(widths, [[0.0, 0.0], [np.ptp(pts[0, :, 1]), np.ptp(pts[0, :, 2])]], atol=1e-15)


def test_model_without_covariances_gets_features_but_no_uncertainty():
    m, truth, parts, axes = synthetic_drill(0, cov=False)
    fm = F.extract_features(m)
    assert len(fm.bodies) == 2
    assert all(g.center_cov is None and g.gobb.extents_std is None for g in fm.grasps)
    assert F.gobb_containment(fm) == 1.0


def test_model_json_round_trip_keeps_features(tmp_path):
    from dualgrasp_fg.model import load_model, save_model

    m, *_ = synthetic_drill(0)
    fm = F.extract_features(m)
    back = load_model(save_model(fm, tmp_path / "m.json"))
    assert [b.grasps for b in back.bodies] == [b.grasps for b in fm.bodies]
    for a, b in zip(fm.grasps, back.grasps):
        assert a.body == b.body
        np.testing.assert_allclose(b.gobb.extents, a.gobb.extents)
        np.testing.assert_allclose(b.approach.origin, a.approach.origin)
    assert F.gobb_containment(back) == 1.0


# -- degenerate cases ------------------------------------------------------------------------------------


def test_one_grasp_body_takes_the_grasp_direction_as_axis():
    rng = np.random.default_rng(0)
    c, d = cylinder_grasp(DRILL_HANDLE, 0.06, 0.0, rng)
    m = model_of([make_grasp(0, 0, c, d)])
    assert F.extract_features(m).bodies == ()  # min_body_size 2: alone, unclustered
    fm = F.extract_features(m, F.FeatureParams(min_body_size=1))
    g = fm.grasps[0]
    assert fm.bodies[0].grasps == (0,)
    np.testing.assert_allclose(np.abs(fm.bodies[0].axis @ g.direction), 1.0, atol=1e-12)
    assert F.gobb_containment(fm) == 1.0


def test_coincident_centers_and_approach_origin_on_the_axis():
    rng = np.random.default_rng(0)
    c, d = cylinder_grasp(DRILL_HANDLE, 0.06, 0.0, rng, jitter=0.0)
    g0 = make_grasp(0, 0, c, d)
    g1 = make_grasp(1, 1, c, d)  # the very same grasp twice: coincident centers, no PC1 of centers
    fm = F.extract_features(model_of([g0, g1]))
    assert len(fm.bodies) == 1
    np.testing.assert_allclose(np.abs(fm.bodies[0].axis @ fm.grasps[0].direction), 1.0, atol=1e-9)
    assert F.gobb_containment(fm) == 1.0
    # an approach origin on the body's axis: v2 from the approach direction instead
    axis = np.array([0.0, 0.0, 1.0])
    ap = Approach(origin=np.array([0.0, 0.0, 0.3]), direction=np.array([1.0, 0.0, -1.0]) / math.sqrt(2))
    box = F.build_gobb(c, axis, np.zeros(3), ap)
    np.testing.assert_allclose(box.axes[1], [-1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(box.axes @ box.axes.T, np.eye(3), atol=1e-12)
    assert box.contains(c).all()


def test_collinear_centers_give_their_line_as_axis():
    rng = np.random.default_rng(0)
    cyl = Cylinder("bar", np.zeros(3), np.array([0.0, 1.0, 0.0]), 0.015, 0.3)
    grasps = []
    for i, s in enumerate((0.0, 0.05, 0.1, 0.15)):
        c, d = cylinder_grasp(cyl, s, 0.2 * i, rng, jitter=0.0)
        grasps.append(make_grasp(i, i % 2, c, d))
    fm = F.extract_features(model_of(grasps))
    assert len(fm.bodies) == 1
    np.testing.assert_allclose(fm.bodies[0].axis, [0.0, 1.0, 0.0], atol=1e-9)


def test_grasp_without_wrist_has_no_approach_nor_gobb_but_keeps_its_body():
    m, *_ = synthetic_drill(0)
    d = m.grasps[0].diodes_object.copy()
    d[8] = np.nan
    gs = list(m.grasps)
    gs[0] = dataclasses.replace(gs[0], diodes_object=d)
    fm = F.extract_features(dataclasses.replace(m, grasps=tuple(gs)))
    g = fm.grasps[0]
    assert g.approach is None and g.gobb is None and g.body is not None and g.center is not None
    assert F.gobb_containment(fm) == 1.0


def test_empty_model_and_bad_input():
    empty = model_of([])
    fm = F.extract_features(empty)
    assert fm.bodies == () and fm.grasps == ()
    with pytest.raises(FeatureError, match="expected an ObjectModel"):
        F.extract_features({"grasps": []})
    with pytest.raises(FeatureError, match="angle_threshold_deg"):
        F.FeatureParams(angle_threshold_deg=120)
    with pytest.raises(FeatureError, match="contact_correlation"):
        F.FeatureParams(contact_correlation=1.5)
    with pytest.raises(FeatureError, match="finite"):
        F.FeatureParams(distance_threshold_m=float("inf"))


# -- the adjusted Rand index ----------------------------------------------------------------------------


def test_adjusted_rand_index_known_values():
    # values from the scikit-learn documentation of adjusted_rand_score
    assert F.adjusted_rand_index([0, 0, 1, 1], [0, 0, 1, 1]) == 1.0
    assert F.adjusted_rand_index([0, 0, 1, 1], [1, 1, 0, 0]) == 1.0
    assert F.adjusted_rand_index([0, 0, 1, 2], [0, 0, 1, 1]) == pytest.approx(0.5714285714285714, abs=1e-12)
    assert F.adjusted_rand_index([0, 0, 1, 1], [0, 0, 1, 2]) == pytest.approx(0.5714285714285714, abs=1e-12)
    assert F.adjusted_rand_index([0, 0, 0, 0], [0, 1, 2, 3]) == 0.0
    assert F.adjusted_rand_index([0, 0, 1, 1], [0, 1, 0, 1]) == pytest.approx(-0.5, abs=1e-12)
    # Hubert & Arabie's worked example by hand: n=6, contingency [[2,1],[0,3]]
    a = ["x", "x", "x", "y", "y", "y"]
    b = [1, 1, 2, 2, 2, 2]
    index, sa, sb = 1 + 3, 3 + 3, 1 + 6
    exp = sa * sb / 15
    assert F.adjusted_rand_index(a, b) == pytest.approx((index - exp) / ((sa + sb) / 2 - exp), abs=1e-12)
    # mixed hashable labels, and both trivial partitions
    assert F.adjusted_rand_index([None, ("u", 1), "b"], [1, 2, 3]) == 1.0
    assert F.adjusted_rand_index(["a"] * 5, [7] * 5) == 1.0
    with pytest.raises(FeatureError, match="3 labels against 2"):
        F.adjusted_rand_index([0, 1, 2], [0, 1])


def test_adjusted_rand_index_is_invariant_and_near_zero_by_chance():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 4, 400)
    b = rng.integers(0, 3, 400)
    assert abs(F.adjusted_rand_index(a, b)) < 0.02
    relabel = {0: "p", 1: "q", 2: "r"}
    assert F.adjusted_rand_index(a, [relabel[x] for x in b]) == pytest.approx(F.adjusted_rand_index(b, a))


def test_orange_is_one_body_thanks_to_colocation():
    """On a sphere the grasp direction is arbitrary: eq. 12 alone leaves the grasps unclustered; linking
    co-located centers (FeatureParams.colocation_m) makes the orange one body."""
    from ._truth_model import synthetic_orange

    for seed in range(3):
        m, truth = synthetic_orange(seed)
        fm = F.extract_features(m)
        assert len(fm.bodies) == 1 and len(fm.bodies[0].grasps) == len(m.grasps)
        assert F.gobb_containment(fm, truth) >= 0.95
        paper = F.extract_features(m, F.FeatureParams(colocation_m=0.0))
        # the paper's step 1 alone: fragments (small bodies of grasps that happen to agree, the rest unclustered)
        assert max((len(b.grasps) for b in paper.bodies), default=0) <= len(m.grasps) - 3


# -- on simulated demonstrations (drivers.sim): truth-built models ---------------------------------------

SIM_SEEDS = (0, 1, 2)
SIM_RATE = 50.0


@pytest.fixture(scope="module")
def sim_truth_models():
    """object -> list of (recording, featured model from the truth with 1.5 mm contact noise)."""
    import drivers.sim as sim

    from ._truth_model import model_from_truth

    cache = {}

    def get(name):
        if name not in cache:
            out = []
            for seed in SIM_SEEDS:
                try:
                    rec = sim.simulate(name, seed=seed, rate=SIM_RATE, noise="default", calibration=False)
                except sim.SimulationError:
                    continue
                out.append((rec, F.extract_features(model_from_truth(rec, sigma=0.0015, seed=seed))))
            if not out:
                pytest.fail(f"the simulator gave no {name} recording for seeds {SIM_SEEDS}")
            cache[name] = out
        return cache[name]

    return get


def _sim_ari(rec, fm):
    return F.adjusted_rand_index(F.body_labels(fm), [rec.truth.grasps[g.id].part for g in fm.grasps])


@pytest.mark.parametrize("name", ["drill", "hammer"])
def test_sim_clustering_matches_the_parts(sim_truth_models, name):
    aris = [_sim_ari(rec, fm) for rec, fm in sim_truth_models(name)]
    assert np.mean(aris) >= 0.9, aris


def test_sim_phone_parts_separate(sim_truth_models):
    aris = [_sim_ari(rec, fm) for rec, fm in sim_truth_models("phone")]
    assert np.mean(aris) >= 0.9, aris


def test_sim_orange_is_one_body(sim_truth_models):
    for _rec, fm in sim_truth_models("orange"):
        sizes = sorted((len(b.grasps) for b in fm.bodies), reverse=True)
        assert len(sizes) == 1 and sizes[0] >= len(fm.grasps) - 1, sizes


@pytest.mark.parametrize("name", ["bottle", "book"])
def test_sim_no_part_is_split_across_bodies(sim_truth_models, name):
    """The simulator's bottle has two parts (body, neck) on one axis and its book one (held by any of its four
    edges): a body may join whole parts (the bottle's body and neck share the grasp direction and lie within
    80 mm) but no part's grasps fall into two bodies (the book's edges are one plate, step 3a)."""
    for rec, fm in sim_truth_models(name):
        body_of_part = {}
        for g in fm.grasps:
            if g.body is not None:
                body_of_part.setdefault(rec.truth.grasps[g.id].part, set()).add(g.body)
        assert all(len(v) == 1 for v in body_of_part.values()), body_of_part


@pytest.mark.parametrize("name", ["drill", "hammer", "phone", "orange", "bottle", "book"])
def test_sim_gobbs_contain_own_and_true_points(sim_truth_models, name):
    from ._truth_model import true_points

    for rec, fm in sim_truth_models(name):
        if not fm.bodies:
            continue
        assert F.gobb_containment(fm) == 1.0
        assert F.gobb_containment(fm, true_points(fm, rec)) >= 0.95


@pytest.mark.parametrize("name", ["drill", "hammer", "bottle"])
def test_sim_gobb_first_axis_along_elongated_parts(sim_truth_models, name):
    from ._truth_model import majority_parts, part_axes

    checked = 0
    for rec, fm in sim_truth_models(name):
        axes = part_axes(rec)
        parts = majority_parts(fm, {g.id: rec.truth.grasps[g.id].part for g in fm.grasps})
        for b in fm.bodies:
            part = parts[b.id]
            if part not in axes or len(b.grasps) < 3:
                continue
            ang = angle_deg(b.axis, axes[part])
            assert ang < 10.0, (rec.meta.get("source"), part, ang)
            for gid in b.grasps:
                if fm.grasps[gid].gobb is not None:
                    np.testing.assert_allclose(fm.grasps[gid].gobb.axes[0], b.axis)
            checked += 1
    assert checked >= 1


# -- on the estimators' models (pipeline.reconstruct) ------------------------------------------------------


@pytest.mark.parametrize("method", ["svd", "graph"])
def test_features_on_estimator_models(method):
    """The features run unchanged on either estimator's ObjectModel (the pipeline calls extract_features)."""
    import drivers.sim as sim
    from dualgrasp_fg.evaluate import evaluate
    from dualgrasp_fg.pipeline import reconstruct

    rec = sim.simulate("drill", seed=0, rate=50.0, noise="default")
    m = reconstruct(rec, method).model
    assert m.bodies, [g.body for g in m.grasps]
    assert F.gobb_containment(m) == 1.0
    has_cov = any(g.contact_cov is not None for g in m.grasps)
    for g in m.grasps:
        if g.body is not None and g.approach is not None:
            assert g.gobb is not None and g.gobb.contains(g.contact_points()).all()
        if g.center is not None:
            rows = F.atom_rows(g)
            assert (g.center_cov is not None) == (g.contact_cov is not None and bool(np.isfinite(g.contact_cov[rows]).all()))
    if has_cov:
        assert any(g.gobb is not None and g.gobb.extents_std is not None for g in m.grasps)
    ev = evaluate(m, rec)
    assert ev["gobb_containment"] is not None and ev["clustering_ari"] is not None


# -- round 2: the body axis from centers and directions, the ellipsoid-bounding box ----------------------


def test_two_side_by_side_grasps_axis_from_directions_not_their_center_line():
    """Two grasps on the handle at one height, from two sides: their centers' line runs across the handle (the
    paper's PC1 of centers), their directions along it; the combined axis follows the directions."""
    rng = np.random.default_rng(4)
    grasps = []
    for i, (s, phi) in enumerate(((0.060, -0.5), (0.061, 0.6))):
        c, d = cylinder_grasp(DRILL_HANDLE, s, phi, rng, jitter=0.0005)
        c = c + np.array([0.0, 0.012 * (2 * i - 1), 0.0])  # the two grasps' centers ~24 mm apart across the axis
        grasps.append(make_grasp(i, i, c, d))
    paper = F.extract_features(model_of(grasps), F.FeatureParams(axis_source="centers", n_samples=0))
    fm = F.extract_features(model_of(grasps), F.FeatureParams(n_samples=0))
    assert len(fm.bodies) == 1 and len(paper.bodies) == 1
    assert angle_deg(paper.bodies[0].axis, DRILL_HANDLE.axis) > 45.0
    assert angle_deg(fm.bodies[0].axis, DRILL_HANDLE.axis) < 3.0


def test_combined_axis_weights_the_better_estimate():
    """Many grasps spread far along a bar (centers' PC1 precise) with noisy directions: the combined axis is
    near the centers' line; the same centers bunched with the directions exact: near the directions."""
    rng = np.random.default_rng(2)
    z = np.array([0.0, 0.0, 1.0])
    C = np.stack([np.array([0.0, 0.0, s]) + rng.normal(0, 0.001, 3) for s in np.linspace(0, 0.2, 8)])
    tilt = [np.array([math.sin(a), 0.0, math.cos(a)]) for a in np.radians(rng.normal(8.0, 6.0, 8))]  # biased
    axis, used = F.body_axis(C, np.stack(tilt))
    assert used and angle_deg(axis, z) < 1.5
    axis_d, _ = F.body_axis(C, np.stack(tilt), source="directions")
    assert angle_deg(axis_d, z) > 5.0
    Cb = np.stack([np.array([0.0, 0.0, 0.002 * s]) + rng.normal(0, 0.003, 3) for s in range(8)])
    exact = np.stack([z + rng.normal(0, 0.002, 3) for _ in range(8)])
    exact /= np.linalg.norm(exact, axis=1, keepdims=True)
    axis_b, _ = F.body_axis(Cb, exact, min_spread=0.0, max_roundness=1.0)
    assert angle_deg(axis_b, z) < 1.0
    with pytest.raises(FeatureError, match="axis_source"):
        F.FeatureParams(axis_source="pca")


def test_gobb_bounds_every_points_confidence_ellipsoid():
    """The face is set by the point whose ellipsoid reaches furthest, not only by the outermost point."""
    pts = np.array([[0.0, 0.0, 0.0], [0.10, 0.0, 0.0], [0.098, 0.01, 0.0]])
    covs = np.stack([np.eye(3) * 1e-8, np.eye(3) * 1e-8, np.diag([0.004**2, 1e-8, 1e-8])])
    ap = Approach(origin=np.array([0.05, 0.0, 0.2]), direction=np.array([0.0, 0.0, -1.0]))
    box = F.build_gobb(pts, np.array([1.0, 0.0, 0.0]), np.zeros(3), ap, covs, margin_sigma=2.0)
    local = (pts - box.center) @ box.axes.T
    # along v1 the third point (98 mm, sigma 4 mm) reaches 98 + 8 = 106 mm, beyond the first's 100 + 0.2
    np.testing.assert_allclose(local[2, 0] + 0.008, box.extents[0] / 2, atol=1e-12)
    np.testing.assert_allclose(box.extents[0], 0.106 + 2e-4, atol=1e-12)
    # the default margin is the 95 % region of a 3-D Gaussian
    from scipy.stats import chi2

    assert F.FeatureParams().margin_sigma == pytest.approx(math.sqrt(chi2.ppf(0.95, 3)), abs=1e-12)


# -- round 3: partially observed grasps (FeatureParams.assign_partial) -------------------------------------


def _hide(g, fingers):
    """The grasp with the contact points of ``fingers`` unseen (NaN), as when their nails stay hidden."""
    c = np.array(g.contacts, float)
    cc = None if g.contact_cov is None else np.array(g.contact_cov, float)
    for f in fingers:
        c[FINGERS.index(f)] = np.nan
        if cc is not None:
            cc[FINGERS.index(f)] = np.nan
    return dataclasses.replace(g, contacts=c, contact_cov=cc)


def test_partial_direction_is_eq10_direction_whatever_the_thumb():
    """Eq. 10's direction does not depend on the thumb's contact point: the thumbless reading equals it."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        contacts = rng.normal(0.0, 0.03, (5, 3))
        D_full, c = F.direction_and_center(contacts, FINGERS)
        no_thumb = contacts.copy()
        no_thumb[0] = np.nan
        D, loc = F.partial_direction(no_thumb, FINGERS)
        np.testing.assert_allclose(D, D_full, atol=1e-9)  # same sign rule too
        np.testing.assert_allclose(loc, contacts[1:].mean(axis=0), atol=1e-15)
        np.testing.assert_allclose(c - loc, (contacts[0] - loc) / 2, atol=1e-15)  # eq. 11's center: half-way to the thumb
        contacts[0] = rng.normal(0.0, 0.05, 3)  # another thumb: the direction stays
        np.testing.assert_allclose(F.direction_and_center(contacts, FINGERS)[0], D_full, atol=1e-9)
    # with the thumb there, or with one other finger only, it gives no direction
    assert F.partial_direction(contacts, FINGERS) == (None, None)
    one = np.full((5, 3), np.nan)
    one[2] = [0.01, 0.02, 0.03]
    D, loc = F.partial_direction(one, FINGERS)
    assert D is None
    np.testing.assert_allclose(loc, one[2])


def test_thumbless_grasps_join_the_body_of_their_part():
    m, truth, parts, axes = synthetic_drill(0)
    hidden = {1: ["thumb"], 4: ["thumb", "little"], 7: ["thumb"], 10: ["thumb", "index"]}
    grasps = [(_hide(g, hidden[g.id]) if g.id in hidden else g) for g in m.grasps]
    m2 = dataclasses.replace(m, grasps=tuple(grasps))
    paper = F.extract_features(m2, F.FeatureParams(assign_partial=False))
    assert all(paper.grasps[i].body is None and paper.grasps[i].direction is None for i in hidden)
    assert paper.meta["features_assigned"] == []
    fm = F.extract_features(m2)
    assert sorted(fm.meta["features_assigned"]) == sorted(hidden)
    assert F.adjusted_rand_index(F.body_labels(fm), parts) == 1.0
    assert F.adjusted_rand_index(F.body_labels(paper), parts) < 0.9
    for i in hidden:
        g = fm.grasps[i]
        assert g.center is None and g.approach is None and g.gobb is None  # eq. 11 needs the thumb
        # the direction is eq. 10's, from the other fingers: along the part's axis, as the full grasps'
        assert angle_deg(g.direction, axes[parts[i]]) < 15.0
    assert F.gobb_containment(fm) == 1.0  # the other grasps' boxes bound the partial grasps' points too
    assert F.gobb_containment(fm, truth) >= 0.95
    # the body axis comes from the fully observed grasps: the same as without the partial grasps
    full_only = F.extract_features(dataclasses.replace(m, grasps=tuple(g for g in m.grasps if g.id not in hidden)))
    for b, b0 in zip(fm.bodies, full_only.bodies):
        np.testing.assert_allclose(b.axis, b0.axis, atol=1e-12)


def _row_grasp(gid, centre, direction, thumb=True, n=4, span=0.03):
    """A grasp whose finger contacts lie on a line through ``centre + span/2 * e_z`` along ``direction`` and
    whose thumb sits at ``centre - span/2 * e_z`` (center = ``centre``); fingers beyond ``n`` unseen."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    z = np.array([0.0, 0.0, 1.0])
    c = np.full((5, 3), np.nan)
    if thumb:
        c[0] = centre - span / 2 * z
    for k in range(1, 1 + n):
        c[k] = centre + span / 2 * z + (k - 2.5) * 0.019 * d
    diodes = np.zeros((9, 3))
    diodes[:] = np.asarray(centre) + np.array([0.0, -0.08, 0.0])
    return make_grasp(gid, gid % 2, c, diodes)


def test_partial_grasps_are_leaves_they_never_merge_parts():
    x = np.array([1.0, 0.0, 0.0])
    # two groups along x, 120 mm apart (eq. 12 keeps them apart); a thumbless grasp between, 55 mm from the
    # first group's nearest center and 65 mm from the second's: it joins the nearer only. (The two groups pinch
    # the same two planes and their contact points are 63 mm apart: to step 3a they are one plate, so it is
    # off here — this is step 3b on eq. 12's bodies.)
    eq12 = F.FeatureParams(n_samples=0, merge_slabs=False)
    grasps = [_row_grasp(0, [0.0, 0, 0], x), _row_grasp(1, [0.03, 0, 0], x),
              _row_grasp(2, [0.15, 0, 0], x), _row_grasp(3, [0.18, 0, 0], x),
              _row_grasp(4, [0.085, 0, 0], x, thumb=False)]
    fm = F.extract_features(model_of(grasps), eq12)
    assert [g.body for g in fm.grasps] == [0, 0, 1, 1, 0]
    assert fm.meta["features_assigned"] == [4]
    assert [g.body for g in F.extract_features(model_of(grasps), F.FeatureParams(n_samples=0)).grasps] == [0] * 5
    # a thumbless grasp whose direction disagrees (> 20°) and that touches nothing within 20 mm: unclustered
    y = np.array([0.0, 1.0, 0.0])
    fm = F.extract_features(model_of(grasps[:4] + [_row_grasp(4, [0.085, 0, 0], y, thumb=False)]), eq12)
    assert fm.grasps[4].body is None and fm.grasps[4].direction is not None
    # partial grasps never make a body among themselves ...
    lonely = [_row_grasp(0, [0.0, 0, 0], x), _row_grasp(1, [0.03, 0, 0], x),
              _row_grasp(2, [0.5, 0, 0], x, thumb=False), _row_grasp(3, [0.52, 0, 0], x, thumb=False)]
    fm = F.extract_features(model_of(lonely), F.FeatureParams(n_samples=0))
    assert [g.body for g in fm.grasps] == [0, 0, None, None]
    # ... but a fully observed grasp that eq. 12 left alone makes one with those that match it
    alone = lonely[:2] + [_row_grasp(2, [0.5, 0, 0], x), _row_grasp(3, [0.52, 0, 0], x, thumb=False)]
    fm = F.extract_features(model_of(alone), F.FeatureParams(n_samples=0))
    assert [g.body for g in fm.grasps] == [0, 0, 1, 1]
    assert fm.meta["features_assigned"] == [3]  # the partial grasp; 2 is the fully observed anchor
    rules = {int(g): r for g, r in fm.meta["features_assignment"]}
    assert rules[2] == "anchor" and rules[3] != "anchor"
    assert fm.bodies[1].grasps == (2, 3)
    # the paper: unclustered
    fm = F.extract_features(model_of(alone), F.FeatureParams(n_samples=0, assign_partial=False))
    assert [g.body for g in fm.grasps] == [0, 0, None, None]


def test_directionless_partial_grasps_join_by_contact_proximity():
    x = np.array([1.0, 0.0, 0.0])
    base = [_row_grasp(0, [0.0, 0, 0], x), _row_grasp(1, [0.03, 0, 0], x)]
    thumb_plus_one = _row_grasp(2, [0.03, 0, 0], x, n=1)  # one thumb-finger pair: a center, no direction
    near = dataclasses.replace(thumb_plus_one, contacts=np.array(thumb_plus_one.contacts) + [0.0, 0.015, 0.0])
    far = dataclasses.replace(thumb_plus_one, contacts=np.array(thumb_plus_one.contacts) + [0.0, 0.025, 0.0])
    none = dataclasses.replace(thumb_plus_one, contacts=np.full((5, 3), np.nan), contact_cov=None)
    p = F.FeatureParams(n_samples=0)
    assert F.extract_features(model_of(base + [near]), p).grasps[2].body == 0  # 15 mm from a body's contact
    assert F.extract_features(model_of(base + [far]), p).grasps[2].body is None  # 25 mm: not the same place
    assert F.extract_features(model_of(base + [far]), dataclasses.replace(p, assign_proximity_m=0.03)).grasps[2].body == 0
    assert F.extract_features(model_of(base + [near]), dataclasses.replace(p, assign_proximity_m=0.0)).grasps[2].body is None
    fm = F.extract_features(model_of(base + [none]), p)  # no contact point at all: nothing to place it by
    assert fm.grasps[2].body is None and fm.meta["features_assigned"] == []
    # a thumb-plus-one grasp in a body has a center, hence an approach vector and a GOBB of its own
    g = F.extract_features(model_of(base + [near]), p).grasps[2]
    assert g.center is not None and g.direction is None and g.gobb is not None


def test_gobb_margin_is_stated_in_meta():
    m, truth, parts, axes = synthetic_drill(0, cov=False)
    assert F.extract_features(m, F.FeatureParams(n_samples=0)).meta["features_gobb_margin"].startswith("none: the model has no")
    fm = F.extract_features(m, F.FeatureParams(n_samples=0, margin_m=0.004))
    assert fm.meta["features_gobb_margin"].endswith("plus 0.004 m on every face")
    own = F.extract_features(m, F.FeatureParams(n_samples=0))
    for g, g0 in zip(fm.grasps, own.grasps):  # margin_m widens every face by exactly that much
        np.testing.assert_allclose(g.gobb.extents, g0.gobb.extents + 0.008, atol=1e-12)
    m, truth, parts, axes = synthetic_drill(0, cov=True)
    assert "ellipsoids" in F.extract_features(m, F.FeatureParams(n_samples=0)).meta["features_gobb_margin"]
    with pytest.raises(FeatureError, match="assign_proximity_m"):
        F.FeatureParams(assign_proximity_m=-1.0)


@pytest.mark.parametrize("method", ["svd", "graph"])
def test_partial_pass_on_an_estimator_model_puts_grasps_on_their_true_part(method):
    """End to end (drill, seed 1, 60 Hz, default noise): thumbless grasps reach the features; every grasp the
    second pass places lands in the body of its true part's grasps, and ARI does not drop below the paper's."""
    import drivers.sim as sim
    from dualgrasp_fg.evaluate import evaluate, match_grasps
    from dualgrasp_fg.pipeline import reconstruct

    rec = sim.simulate("drill", seed=1, rate=60.0, noise="default")
    base = reconstruct(rec, method, features=False).model
    fm = F.extract_features(base, F.FeatureParams(n_samples=16))
    paper = F.extract_features(base, F.FeatureParams(n_samples=16, assign_partial=False))
    assert fm.meta["features_assigned"], "no partially observed grasp in this recording any more"
    matches = match_grasps(fm, rec)
    part = {g.id: rec.truth.grasps[matches[g.id]].part for g in fm.grasps if g.id in matches}
    for gid in fm.meta["features_assigned"]:
        body = fm.grasps[gid].body
        others = [part[i] for i in fm.bodies[body].grasps if i in part and i not in fm.meta["features_assigned"]]
        assert others and max(set(others), key=others.count) == part[gid], (gid, part[gid], others)
    assert evaluate(fm, rec)["clustering_ari"] >= evaluate(paper, rec)["clustering_ari"]


# -- step 3c: the hand model for grasps with no direction ------------------------------------------------------


def test_hand_frame_follows_the_back_diodes():
    from scipy.spatial.transform import Rotation

    d = np.full((9, 3), np.nan)
    d[5], d[6], d[7] = [0.0, 0, 0], [0.03, 0, 0], [0.01, 0.02, 0]
    o, R = F.hand_frame(d)
    np.testing.assert_allclose(o, d[5:8].mean(axis=0))
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    Q = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    t = np.array([0.2, -0.4, 1.0])
    o2, R2 = F.hand_frame(d @ Q.T + t)  # a rigid motion of the hand moves its frame with it
    np.testing.assert_allclose(o2, Q @ o + t, atol=1e-12)
    np.testing.assert_allclose(R2, R @ Q.T, atol=1e-12)
    collinear = d.copy()
    collinear[7] = [0.06, 0, 0]
    assert F.hand_frame(collinear) is None
    hidden = d.copy()
    hidden[7] = np.nan
    assert F.hand_frame(hidden) is None


def _blank(g):
    return dataclasses.replace(g, contacts=np.full((5, 3), np.nan),
                               contact_cov=None if g.contact_cov is None else np.full((5, 3, 3), np.nan))


def test_grasps_without_contacts_are_placed_by_the_hand_model():
    """synthetic_drill's hands hold every grasp the same way relative to their back diodes (BACK1-3), as a
    hand in a precision grasp does: a grasp whose nails were never seen is placed by what its back predicts."""
    m, truth, parts, axes = synthetic_drill(1)
    blank = {3, 8, 9}
    m2 = dataclasses.replace(m, grasps=tuple(_blank(g) if g.id in blank else g for g in m.grasps))
    fm = F.extract_features(m2, F.FeatureParams(n_samples=0))
    assert F.adjusted_rand_index(F.body_labels(fm), parts) == 1.0
    assert {i: r for i, r in fm.meta["features_assignment"]} == {i: "hand" for i in blank}
    # one thumb-finger pair (a center, no direction): the hand model gives the direction, its own center stays
    pair = dataclasses.replace(m2, grasps=tuple(_hide(g, ["middle", "ring", "little"]) if g.id == 5 else g
                                                for g in m2.grasps))
    fp = F.extract_features(pair, F.FeatureParams(n_samples=0))
    assert dict(fp.meta["features_assignment"])[5] == "hand" and fp.grasps[5].body == fm.grasps[5].body
    assert fp.grasps[5].direction is None and fp.grasps[5].center is not None and fp.grasps[5].gobb is not None
    for i in blank:  # no contact point: no direction, center, approach or box of its own
        g = fm.grasps[i]
        assert g.direction is None and g.center is None and g.approach is None and g.gobb is None
    off = F.extract_features(m2, F.FeatureParams(n_samples=0, hand_model=False))
    assert all(off.grasps[i].body is None for i in blank)
    # the model, learned per hand from the fully observed grasps, says how well it holds
    dirs = [g.direction for g in fm.grasps]
    cents = [g.center for g in fm.grasps]
    models = F.hand_models(list(m2.grasps), dirs, cents)
    for hand in (0, 1):
        D, rms_deg, n = models[hand]["direction"]
        assert n == sum(1 for g in m2.grasps if g.hand == hand and g.id not in blank)
        assert rms_deg < 5.0 and models[hand]["center"][1] < 0.01
    # a hand whose grasps do not agree in its frame gets no model: BACK3 anywhere turns the frame about
    # BACK1->BACK2 at random, so the centers scatter (no center model) while the directions, along
    # BACK1->BACK2 here, still agree; a grasp without contacts needs both, so nothing is predicted
    rng = np.random.default_rng(0)
    scrambled = []
    for g in m2.grasps:
        d = np.array(g.diodes_object)
        d[7] = d[5] + rng.normal(0.0, 0.03, 3)
        scrambled.append(dataclasses.replace(g, diodes_object=d))
    sm = F.hand_models(scrambled, dirs, cents)
    assert all("center" not in v and "direction" in v for v in sm.values()) and sm
    fs = F.extract_features(dataclasses.replace(m2, grasps=tuple(scrambled)), F.FeatureParams(n_samples=0))
    assert all(fs.grasps[i].body is None for i in blank)
    # too few fully observed grasps of a hand (hand 0 has 5, hand 1 has 4): no model for it
    assert set(F.hand_models(list(m2.grasps), dirs, cents, F.FeatureParams(hand_model_min_grasps=5))) == {0}
    assert F.hand_models(list(m2.grasps), dirs, cents, F.FeatureParams(hand_model_min_grasps=6)) == {}


def _same_bodies_in_any_order_and_after_a_rigid_motion(grasps, a, params):
    """``a`` = extract_features(grasps): the same partition for three permutations of the grasps, and the same
    labels after a rigid motion of everything; returns the moved result and the rotation."""
    from scipy.spatial.transform import Rotation

    for seed in range(3):
        perm = np.random.default_rng(seed).permutation(len(grasps))
        b = F.extract_features(model_of([dataclasses.replace(grasps[k], id=i) for i, k in enumerate(perm)]), params)
        labels_a = [a.grasps[k].body if a.grasps[k].body is not None else ("u", k) for k in perm]
        labels_b = [g.body if g.body is not None else ("u", int(perm[g.id])) for g in b.grasps]
        assert F.adjusted_rand_index(labels_a, labels_b) == 1.0
    Q = Rotation.from_rotvec([0.4, 1.2, -0.3]).as_matrix()
    t = np.array([0.3, -1.0, 0.5])
    moved = [dataclasses.replace(g, contacts=np.asarray(g.contacts) @ Q.T + t,
                                 diodes_object=np.asarray(g.diodes_object) @ Q.T + t,
                                 contact_cov=None if g.contact_cov is None else Q @ np.asarray(g.contact_cov) @ Q.T)
             for g in grasps]
    c = F.extract_features(model_of(moved), params)
    assert [g.body for g in c.grasps] == [g.body for g in a.grasps]
    return c, Q


def test_second_pass_does_not_depend_on_the_grasp_order_nor_on_a_rigid_motion():
    m, truth, parts, axes = synthetic_drill(3)
    hidden = {0: ["thumb"], 5: ["thumb", "ring"], 9: FINGERS, 11: ["middle", "ring", "little"]}
    grasps = [(_hide(g, hidden[g.id]) if g.id in hidden else g) for g in m.grasps]
    a = F.extract_features(model_of(grasps), F.FeatureParams(n_samples=0))
    assert set(a.meta["features_assigned"]) == set(hidden)
    c, Q = _same_bodies_in_any_order_and_after_a_rigid_motion(grasps, a, F.FeatureParams(n_samples=0))
    assert c.meta["features_assignment"] == a.meta["features_assignment"]


# -- step 3a: plates (FeatureParams.merge_slabs) ------------------------------------------------------------


def test_squeeze_axis_is_the_perpendicular_from_the_thumb_to_the_finger_row():
    # fingers on the face z = 0.03 along x, the thumb on z = 0 at row position +1.0 (between index and middle):
    # the thumb-to-fingers'-mean line leans 32 degrees along the row; the squeeze axis is the face's normal
    s = 0.019
    P = np.array([[s, 0, 0], [1.5 * s, 0, 0.03], [0.5 * s, 0, 0.03], [-0.5 * s, 0, 0.03], [-1.5 * s, 0, 0.03]])
    D, _ = F.direction_and_center(P, FINGERS)
    raw = P[1:].mean(axis=0) - P[0]
    assert angle_deg(raw, [0, 0, 1]) > 30.0
    np.testing.assert_allclose(F.squeeze_axis(P, D), [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(F.squeeze_axis(P * [1, 1, -1], D), [0.0, 0.0, -1.0], atol=1e-12)  # thumb -> fingers
    on_the_row = P.copy()
    on_the_row[0] = [0.005, 0, 0.03]
    assert F.squeeze_axis(on_the_row, D) is None


def test_slab_fit_finds_the_two_faces_and_measures_each_grasp_against_them():
    from scipy.spatial.transform import Rotation

    from ._truth_model import pinch_grasp

    rng = np.random.default_rng(1)
    z = np.array([0.0, 0.0, 1.0])
    pts, axes = [], []
    for _k, (row, side) in enumerate([([1, 0, 0], 1.0), ([0, 1, 0], -1.0), ([1, 1, 0], 1.0), ([0, 1, 0], 1.0)]):
        c, _ = pinch_grasp(rng.uniform(-0.08, 0.08, 3) * [1, 1, 0], z, row, [0, -1, 0], 0.03, rng, thumb_side=side,
                           jitter=0.0)
        P = c[np.all(np.isfinite(c), axis=1)]
        pts.append(P)
        axes.append(F.squeeze_axis(P, F.direction_and_center(c, FINGERS)[0]))
    s = F.slab_fit(pts, axes)
    assert angle_deg(s["normal"], z) < 1e-6 and s["normal"] @ axes[0] > 0
    assert s["thickness"] == pytest.approx(0.03, abs=1e-9)
    assert s["max_residual"] < 1e-9 and s["max_angle_deg"] < 1e-6
    # one grasp 4 mm off both faces (its pose error): its thumb and its fingers are that far from the planes,
    # less the share of the fit it pulls
    shifted = [P + (0.004 * z if k == 1 else 0.0) for k, P in enumerate(pts)]
    r = F.slab_fit(shifted, axes)["max_residual"]
    assert 0.002 < r < 0.004
    # a rigid motion moves the planes with the points
    Q = Rotation.from_rotvec([0.3, -0.8, 0.5]).as_matrix()
    t = np.array([0.1, 0.2, -0.3])
    m = F.slab_fit([P @ Q.T + t for P in pts], [Q @ a for a in axes])
    np.testing.assert_allclose(m["normal"], Q @ s["normal"], atol=1e-9)
    assert m["thickness"] == pytest.approx(s["thickness"], abs=1e-9) and m["max_residual"] < 1e-9


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_book_pinched_from_its_four_edges_is_one_body(seed):
    """Eq. 12 makes one body per edge (the finger rows of perpendicular edges are perpendicular, opposite
    edges are ~170 mm apart); the slab rule (step 3a) joins them: every grasp squeezes along the covers'
    normal, its thumb on one cover and its fingers on the other."""
    from ._truth_model import synthetic_book

    m, truth, edges = synthetic_book(seed, per_edge=3)
    paper = F.extract_features(m, F.FeatureParams(merge_slabs=False, n_samples=0))
    assert len(paper.bodies) >= 3
    assert all(len({edges[i] for i in b.grasps}) == 1 for b in paper.bodies)  # eq. 12: an edge at most
    assert paper.meta["features_slabs"] == []
    fm = F.extract_features(m)
    assert len(fm.bodies) == 1 and fm.bodies[0].grasps == tuple(range(len(m.grasps)))
    (slab,) = fm.meta["features_slabs"]
    assert slab["body"] == 0
    # it joined eq. 12's bodies (and the grasps it left alone), each whole
    joined = sorted(tuple(g) for g in slab["groups"])
    eq12 = sorted([b.grasps for b in paper.bodies] + [(g.id,) for g in paper.grasps if g.body is None])
    assert joined == eq12
    assert angle_deg(slab["normal"], [0, 0, 1]) < 3.0 and slab["thickness_m"] == pytest.approx(0.030, abs=0.002)
    assert slab["max_residual_m"] <= 0.005 and slab["max_angle_deg"] <= 20.0
    assert F.gobb_containment(fm) == 1.0 and F.gobb_containment(fm, truth) >= 0.95
    # off, eq. 12's bodies exactly (every grasp here is fully observed, so the second pass has nothing to do)
    dirs = [g.direction for g in paper.grasps]
    cents = [g.center for g in paper.grasps]
    assert [g.body if g.body is not None else -1 for g in paper.grasps] == list(F.cluster_grasps(dirs, cents))


def test_a_grasp_without_a_squeeze_axis_stays_with_its_body_when_the_rule_joins_it():
    from ._truth_model import synthetic_book

    m, truth, edges = synthetic_book(0, per_edge=3)
    paper = F.extract_features(m, F.FeatureParams(merge_slabs=False, n_samples=0))
    body = next(b for b in paper.bodies if len(b.grasps) >= 3)
    gid = body.grasps[0]
    c = np.array(m.grasps[gid].contacts)
    D0, mean = paper.grasps[gid].direction, c[1:].mean(axis=0)
    c[0] = mean + ((c[0] - mean) @ D0) * D0  # the thumb moved onto the finger row's line, at its place along it
    D = F.direction_and_center(c, FINGERS)[0]
    assert F.squeeze_axis(c, D) is None
    m2 = dataclasses.replace(m, grasps=tuple(dataclasses.replace(g, contacts=c) if g.id == gid else g for g in m.grasps))
    before = F.extract_features(m2, F.FeatureParams(merge_slabs=False, n_samples=0))
    assert before.grasps[gid].body == before.grasps[body.grasps[1]].body  # eq. 12 keeps it in its body
    fm = F.extract_features(m2, F.FeatureParams(n_samples=0))
    assert len(fm.bodies) == 1 and fm.grasps[gid].body == 0
    assert all(gid not in grp for grp in fm.meta["features_slabs"][0]["groups"])  # it took no part in the tests


def test_two_plates_on_the_same_two_planes_stay_two_bodies():
    """The telephone receiver's two ends without its handle: two boxes 120 mm apart with their faces on the
    same two planes, each pinched top to bottom. Tests 1 and 2 of the slab rule hold for the two together;
    their contact points are ~180 mm apart (test 3), so they stay apart — unless they are brought close."""
    from ._truth_model import two_plates

    for seed in range(3):
        for rows in (("y", "y"), ("y", "x")):
            m, truth, parts = two_plates(seed, rows=rows)
            fm = F.extract_features(m, F.FeatureParams(n_samples=0))
            assert len(fm.bodies) == 2 and fm.meta["features_slabs"] == []
            assert F.adjusted_rand_index(F.body_labels(fm), parts) == 1.0
            both = F.slab_fit([np.asarray(g.contacts)[F.atom_rows(g)] for g in fm.grasps],
                              [F.squeeze_axis(np.asarray(g.contacts)[F.atom_rows(g)], g.direction) for g in fm.grasps])
            assert both["max_angle_deg"] <= 20.0 and both["max_residual"] <= 0.005
            assert angle_deg(both["normal"], [0, 0, 1]) < 10.0 and both["thickness"] == pytest.approx(0.04, abs=0.003)
    # finger rows along the receiver, the two boxes 30 mm apart: their contact points come within 80 mm
    # (eq. 12 still keeps them apart: their centers are ~105 mm apart) and the rule joins them
    m, truth, parts = two_plates(0, rows=("x", "x"), gap=0.03)
    assert len(F.extract_features(m, F.FeatureParams(n_samples=0, merge_slabs=False)).bodies) == 2
    fm = F.extract_features(m, F.FeatureParams(n_samples=0))
    assert len(fm.bodies) == 1 and len(fm.meta["features_slabs"]) == 1
    m, truth, parts = two_plates(0, rows=("x", "x"), gap=0.12)
    assert len(F.extract_features(m, F.FeatureParams(n_samples=0)).bodies) == 2


def test_faces_that_differ_by_more_than_twice_the_tolerance_are_not_joined():
    """Two groups squeezed along one axis with perpendicular finger rows, next to each other, on blocks 40 mm
    and 64 mm thick with a common mid-plane (as the drill's handle and core would be when squeezed along one
    axis): whatever the fit, one of the two groups' faces is at least 6 mm off it, beyond slab_tolerance_m
    (5 mm)."""
    from ._truth_model import pinch_grasp

    def group(x0, row, width, first_id, rng):
        out = []
        for k in range(3):
            c, d = pinch_grasp([x0 + 0.02 * k, 0.01 * k, 0.0], [0, 0, 1], row, [0, -1, 0], width, rng,
                               thumb_side=(1.0, -1.0)[k % 2], jitter=0.0)
            out.append(make_grasp(first_id + k, k % 2, c, d))
        return out

    rng = np.random.default_rng(0)
    m = model_of(group(0.0, [1, 0, 0], 0.040, 0, rng) + group(0.09, [0, 1, 0], 0.064, 3, rng))
    p = F.FeatureParams(n_samples=0)
    eq12 = F.extract_features(m, dataclasses.replace(p, merge_slabs=False))
    assert [g.body for g in eq12.grasps] == [0] * 3 + [1] * 3
    fm = F.extract_features(m, p)
    assert [g.body for g in fm.grasps] == [0] * 3 + [1] * 3 and fm.meta["features_slabs"] == []
    s = F.slab_fit([np.asarray(g.contacts)[F.atom_rows(g)] for g in fm.grasps],
                   [F.squeeze_axis(np.asarray(g.contacts)[F.atom_rows(g)], g.direction) for g in fm.grasps])
    assert 0.006 - 1e-9 <= s["max_residual"] < 0.01
    loose = F.extract_features(m, dataclasses.replace(p, slab_tolerance_m=s["max_residual"] + 0.0005))
    assert len(loose.bodies) == 1 and loose.meta["features_slabs"][0]["groups"] == [[0, 1, 2], [3, 4, 5]]
    same = model_of(group(0.0, [1, 0, 0], 0.040, 0, rng) + group(0.09, [0, 1, 0], 0.040, 3, rng))
    assert len(F.extract_features(same, p).bodies) == 1  # one thickness: one plate


def test_slab_rule_does_not_depend_on_the_grasp_order_nor_on_a_rigid_motion():
    from ._truth_model import synthetic_book

    m, truth, edges = synthetic_book(5, per_edge=2)
    # a fifth group: a plate 20 mm thick 20 mm under the book's lower cover, its finger rows at 45° to the
    # book's edges, its contact points within 40 mm of the book's: the slab rule's plane test keeps it apart
    from ._truth_model import pinch_grasp

    rng = np.random.default_rng(5)
    extra = []
    for k in range(2):
        c, d = pinch_grasp([0.03 * k, 0.0, -0.045], [0, 0, 1], [1, 1, 0], [0, -1, 0], 0.02, rng)
        extra.append(make_grasp(len(m.grasps) + k, k, c, d, sigma=0.0015, rng=rng))
    grasps = list(m.grasps) + extra
    p = F.FeatureParams(n_samples=0)
    a = F.extract_features(model_of(grasps), p)
    assert a.meta["features_slabs"] and {a.grasps[-1].body, a.grasps[-2].body}.isdisjoint({a.grasps[0].body})
    c, Q = _same_bodies_in_any_order_and_after_a_rigid_motion(grasps, a, p)
    assert [s["groups"] for s in c.meta["features_slabs"]] == [s["groups"] for s in a.meta["features_slabs"]]
    for s, s0 in zip(c.meta["features_slabs"], a.meta["features_slabs"]):
        assert angle_deg(s["normal"], Q @ np.asarray(s0["normal"])) < 1e-6


def test_slab_meta_survives_the_json_round_trip_and_parameters_are_checked(tmp_path):
    from dualgrasp_fg.model import load_model, save_model

    from ._truth_model import synthetic_book

    m, truth, edges = synthetic_book(0, per_edge=3)
    fm = F.extract_features(m, F.FeatureParams(n_samples=0))
    back = load_model(save_model(fm, tmp_path / "book.json"))
    assert back.meta["features_slabs"] == json_like(fm.meta["features_slabs"])
    assert back.meta["features"]["merge_slabs"] is True
    with pytest.raises(FeatureError, match="merge_slabs"):
        F.FeatureParams(merge_slabs="yes")
    with pytest.raises(FeatureError, match="slab_tolerance_m"):
        F.FeatureParams(slab_tolerance_m=-0.001)


def json_like(v):
    import json

    return json.loads(json.dumps(v))


def test_sim_book_is_one_body(sim_truth_models):
    """The simulated book, pinched across its thickness from outside its edges: one body holding every grasp;
    eq. 12 alone (merge_slabs off) gives one per edge."""
    split = 0
    for rec, fm in sim_truth_models("book"):
        assert rec.truth.part_names == ("book",)
        assert len(fm.bodies) == 1 and len(fm.bodies[0].grasps) == len(fm.grasps), [g.body for g in fm.grasps]
        assert _sim_ari(rec, fm) == 1.0
        assert len(fm.meta["features_slabs"]) == 1
        paper = F.extract_features(fm, F.FeatureParams(merge_slabs=False, n_samples=0))
        split += len(paper.bodies) >= 2
    assert split >= 1


@pytest.mark.parametrize("name", ["drill", "hammer", "phone", "bottle", "orange"])
def test_sim_slab_rule_never_joins_two_parts(sim_truth_models, name):
    """On the cylinders and the sphere the grasps of a part squeeze along axes spread around it, so test 1
    fails; the phone's ends are plates on the same two planes, ~180 mm apart (test 3). The rule may only join
    grasps of one part (e.g. a phone end's two grasps whose rows differ by over 20°)."""
    for rec, fm in sim_truth_models(name):
        parts = {g.id: rec.truth.grasps[g.id].part for g in fm.grasps}
        paper = F.extract_features(fm, F.FeatureParams(merge_slabs=False, n_samples=0))
        for s in fm.meta["features_slabs"]:
            assert len({parts[i] for grp in s["groups"] for i in grp}) == 1, s["groups"]
        if name in ("drill", "hammer"):
            assert [g.body for g in fm.grasps] == [g.body for g in paper.grasps]
            assert fm.meta["features_slabs"] == []


def test_a_plate_bodys_gobbs_lie_in_the_plate():
    """The GOBBs of a body step 3a made have the plate's normal as an axis and bound the book's 30 mm thickness
    (plus the margins), not a box tilted out of the covers by the approach origins above them."""
    from ._truth_model import BOOK_HALF, synthetic_book

    for seed in range(4):
        m, truth, edges = synthetic_book(seed, per_edge=3)
        fm = F.extract_features(m, F.FeatureParams(n_samples=32))
        assert len(fm.bodies) == 1 and len(fm.meta["features_slabs"]) == 1
        n = np.asarray(fm.meta["features_slabs"][0]["normal"])
        assert abs(fm.bodies[0].axis @ n) < 1e-9
        boxes = [g.gobb for g in fm.grasps if g.gobb is not None]
        assert boxes
        for box in boxes:
            k = int(np.argmax(np.abs(box.axes @ n)))
            assert np.degrees(np.arccos(min(1.0, abs(box.axes[k] @ n)))) < 1e-6
            # the covers are 30 mm apart; the contacts' 1.5 mm noise and the 95 % margins add a few mm
            assert box.extents[k] < 2 * BOOK_HALF[2] + 0.02, box.extents
            assert box.extents_std is not None and np.all(np.isfinite(box.extents_std))
        assert F.gobb_containment(fm) == 1.0
