"""The pad direction from the object's surface (dualgrasp_fg.contact_surface) on synthetic shapes of known
normals: a ball, a barrel, a slab, and a barrel next to a slab; and the option on the graph's parameters."""

from __future__ import annotations

import numpy as np
import pytest

from dualgrasp_fg.calibration import contact_model_covariance, contact_points, offset_directions
from dualgrasp_fg.contact_surface import SurfaceParams, surface_directions
from dualgrasp_fg.errors import EstimationError
from dualgrasp_fg.estimate._common import contacts_with_covariance
from dualgrasp_fg.estimate._graph_params import ContactUncertainty, GraphParams

OFFS = np.array([0.0125, 0.0112, 0.0115, 0.0106, 0.0095])


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _sphere_grasps(rng, n=8, r=0.04):
    """Thumb-opposing-four grasps on a ball whose squeeze misses the centre (the rule is off by 10-30°)."""
    nails, normals = [], []
    for _ in range(n):
        a = _unit(rng.standard_normal(3))
        y = _unit(np.cross(a, rng.standard_normal(3)))
        u = np.cross(a, y)
        pts = [-u + 0.35 * a + 0.2 * y] + [u + 0.35 * a + k * 0.45 * y for k in (1.5, 0.5, -0.5, -1.5)]
        n_ = _unit(np.array(pts))
        normals.append(n_)
        nails.append(r * n_ + OFFS[:, None] * n_)
    return np.array(nails), np.array(normals)


def _cylinder_grasps(rng, n=8, r=0.02, axis=(0.0, 0.0, 1.0), centre=(0.0, 0.0, 0.0), wrap=0.5):
    axis, centre = np.asarray(axis, float), np.asarray(centre, float)
    """Grasps across a barrel, the finger row along its axis, fingers wrapped towards its far side."""
    e1 = _unit(np.cross(axis, [1.0, 0.3, 0.1]))
    e2 = np.cross(axis, e1)
    nails, normals = [], []
    for _ in range(n):
        phi = rng.uniform(0, 2 * np.pi)
        z = rng.uniform(-0.03, 0.03)
        angs = [phi + np.pi - wrap * 0.6] + [phi + wrap + rng.uniform(-0.1, 0.1) for _ in range(4)]
        zs = [z + 0.019] + [z + k * 0.019 for k in (1.5, 0.5, -0.5, -1.5)]
        n_ = np.array([np.cos(t) * e1 + np.sin(t) * e2 for t in angs])
        normals.append(n_)
        nails.append(centre + np.outer(zs, axis) + (r + OFFS)[:, None] * n_)
    return np.array(nails), np.array(normals)


def _slab_grasps(rng, n=6, half=0.015, spread=0.06):
    """Pinches across a slab (faces z = +-half), the finger rows at random angles in the faces."""
    nails, normals = [], []
    for _ in range(n):
        c = rng.uniform(-spread, spread, 2)
        th = rng.uniform(0, np.pi)
        row = np.array([np.cos(th), np.sin(th), 0.0])
        pos = [np.r_[c, 0] + 0.019 * row + np.array([0.004, -0.003, 0.0])]
        pos += [np.r_[c, 0] + k * 0.019 * row for k in (1.5, 0.5, -0.5, -1.5)]
        n_ = np.array([[0, 0, -1.0]] + [[0, 0, 1.0]] * 4)
        nails.append(np.array(pos) + (half + OFFS)[:, None] * n_)
        normals.append(n_)
    return np.array(nails), np.array(normals)


def _angles_deg(est_dirs, normals, fingers):
    cos = np.einsum("gfi,gfi->gf", est_dirs, -normals)
    return np.degrees(np.arccos(np.clip(cos[fingers], -1, 1)))


def _rule_angles(nails, normals, fingers):
    rule = np.stack([offset_directions(nails[g], fingers[g]) for g in range(len(nails))])
    return _angles_deg(rule, normals, fingers)


@pytest.mark.parametrize("make", [_sphere_grasps, _cylinder_grasps, _slab_grasps])
def test_directions_on_known_shapes_within_a_degree(make):
    rng = np.random.default_rng(3)
    nails, normals = make(rng)
    fingers = np.ones(nails.shape[:2], bool)
    offs = np.tile(OFFS, (len(nails), 1))
    sd = surface_directions(nails, fingers, offs, 0.25)
    ang = _angles_deg(sd.directions, normals, fingers)
    assert ang.max() < 1.0, (ang.max(), sd.shape)
    assert np.all(sd.shape[fingers] != "rule")
    assert np.all(sd.direction_std[fingers] < 0.1)
    if make is not _slab_grasps:
        assert np.median(_rule_angles(nails, normals, fingers)) > 5.0  # where the paper's rule is off


def test_noisy_ball_few_degrees_and_honest_spread():
    rng = np.random.default_rng(5)
    nails, normals = _sphere_grasps(rng, n=10)
    nails = nails + rng.normal(0, 0.0003, nails.shape)
    fingers = np.ones(nails.shape[:2], bool)
    sd = surface_directions(nails, fingers, np.tile(OFFS, (10, 1)), 0.25)
    ang = _angles_deg(sd.directions, normals, fingers)
    assert np.median(ang) < 3.0 and ang.max() < 8.0
    # the stated uncertainty is of the size of the errors (not a hundredth of them, not a hundred times)
    ratio = np.sqrt(np.mean(np.radians(ang) ** 2)) / np.sqrt(np.mean(sd.direction_std[fingers] ** 2))
    assert 0.2 < ratio < 3.0


def test_barrel_beside_slab_each_part_its_own_shape():
    rng = np.random.default_rng(7)
    cn, cnrm = _cylinder_grasps(rng, n=6, r=0.015, axis=np.array([1.0, 0, 0]), centre=np.array([-0.1, 0, 0]))
    sn, snrm = _slab_grasps(rng, n=5, spread=0.03)
    sn = sn + np.array([0.1, 0.0, 0.05])  # not coplanar with the barrel's top or bottom
    nails, normals = np.concatenate([cn, sn]), np.concatenate([cnrm, snrm])
    fingers = np.ones(nails.shape[:2], bool)
    sd = surface_directions(nails, fingers, np.tile(OFFS, (len(nails), 1)), 0.25)
    assert set(sd.shape[:6].ravel()) == {"cylinder"}
    assert set(sd.shape[6:, 1:].ravel()) == {"plane"}  # the finger side; a thumb may be too lonely to fit
    fitted = fingers & (sd.shape != "rule")
    assert fitted.sum() >= 50
    assert _angles_deg(sd.directions, normals, fitted).max() < 1.0


def test_lonely_grasp_keeps_the_rule_and_its_uncertainty():
    rng = np.random.default_rng(1)
    nails, _ = _cylinder_grasps(rng, n=1)
    fingers = np.ones((1, 5), bool)
    fingers[0, 4] = False
    sd = surface_directions(nails, fingers, OFFS[None], 0.25)
    rule = offset_directions(nails[0], fingers[0])
    assert list(sd.shape[0]) == ["rule"] * 4 + [""]
    np.testing.assert_allclose(sd.directions[0, :4], rule[:4])
    np.testing.assert_allclose(sd.direction_std[0, :4], 0.25)
    assert np.all(np.isnan(sd.directions[0, 4]))


@pytest.mark.parametrize("make", [_sphere_grasps, _cylinder_grasps])
def test_a_nail_off_along_a_convex_surface_carries_its_contact_less_far(make):
    """One nail moved 0.5 mm along the surface and the surface fitted again: its contact moves by
    ``(I + d du/dx)`` of that, about ``r / (r + d)`` of it across a ball or a barrel that eight grasps fix, as the
    contacts' covariance propagates it (``SurfaceDirections.gradient``), not one to one as a direction held fixed
    would."""
    rng = np.random.default_rng(3)
    nails, normals = make(rng)
    G = len(nails)
    fingers = np.ones((G, 5), bool)
    offs = np.tile(OFFS, (G, 1))
    sd = surface_directions(nails, fingers, offs, 0.25)
    g, k = 2, 1
    n = normals[g, k]
    t = _unit(np.cross(n, rng.standard_normal(3)))
    if make is _cylinder_grasps:
        t = _unit(np.cross(n, [0.0, 0.0, 1.0]))           # round the barrel, not along its axis
    moved = nails.copy()
    moved[g, k] += 5e-4 * t
    sd2 = surface_directions(moved, fingers, offs, 0.25)
    before = nails[g] + OFFS[:, None] * sd.directions[g]
    after = moved[g] + OFFS[:, None] * sd2.directions[g]
    J = np.eye(3) + OFFS[k] * sd.gradient[g, k, k]
    np.testing.assert_allclose(after[k] - before[k], J @ (5e-4 * t), atol=0.05 * 5e-4)
    for j in range(5):                                        # and the grasp's other contacts, a little
        if j != k:
            np.testing.assert_allclose(after[j] - before[j], OFFS[j] * sd.gradient[g, j, k] @ (5e-4 * t),
                                       atol=0.02 * 5e-4)
    r = np.linalg.norm(nails[g, k] - (0 if make is _sphere_grasps else (nails[g, k] @ [0, 0, 1.0]) * np.array([0, 0, 1.0])))
    assert np.linalg.norm(J @ t) == pytest.approx((r - OFFS[k]) / r, abs=0.03)
    assert np.linalg.norm(after[k] - before[k] - 5e-4 * t) > 0.15 * 5e-4
    # the contacts' covariance follows the same Jacobian
    P = np.eye(15) * 1e-8
    _, cov = contacts_with_covariance(nails[g], fingers[g], OFFS, P, fingers[g], offset_std_hand=0.0,
                                      direction_std=np.zeros(5), directions=sd.directions[g],
                                      direction_gradient=sd.gradient[g])
    Jall = np.eye(15) + np.block([[OFFS[a] * sd.gradient[g, a, b] for b in range(5)] for a in range(5)])
    np.testing.assert_allclose(cov[k], 1e-8 * (Jall @ Jall.T)[3 * k:3 * k + 3, 3 * k:3 * k + 3], rtol=1e-6,
                               atol=1e-16)
    assert t @ cov[k] @ t < 0.7 * 1e-8


def test_a_shape_two_grasps_fix_moves_with_each_grasps_nails():
    """A ball only two grasps sample: one grasp's nails all moved 0.5 mm along the surface, the ball fitted again
    follows them part of the way, and the contacts move by what the gradient (the normal at the nail and the
    shape's own response to the grasp's nails) says, not by the normal at the nail alone."""
    rng = np.random.default_rng(5)
    nails, normals = _sphere_grasps(rng, n=2)
    fingers = np.ones((2, 5), bool)
    offs = np.tile(OFFS, (2, 1))
    sd = surface_directions(nails, fingers, offs, 0.25)
    assert set(sd.shape.ravel()) == {"sphere"}
    t = _unit(np.cross(normals[0].mean(axis=0), [0.3, 1.0, 0.2]))
    moved = nails.copy()
    moved[0] += 5e-4 * t
    sd2 = surface_directions(moved, fingers, offs, 0.25)
    dc = (moved[0] + OFFS[:, None] * sd2.directions[0]) - (nails[0] + OFFS[:, None] * sd.directions[0])
    full = np.array([5e-4 * t + OFFS[j] * sum(sd.gradient[0, j, i] for i in range(5)) @ (5e-4 * t)
                     for j in range(5)])
    own = np.array([5e-4 * t + OFFS[j] * sd.gradient[0, j, j] @ (5e-4 * t) for j in range(5)])  # the shape held
    err_full, err_own = np.abs(dc - full).max(), np.abs(dc - own).max()
    assert err_full < 0.05 * 5e-4 and err_own > 2 * err_full, (err_full, err_own)


def test_given_directions_through_contacts_and_covariance():
    nails = np.array([[0.0, 0, 0], [0.05, 0, 0], [0.05, 0.02, 0], [0.05, -0.02, 0], [np.nan] * 3])
    fingers = np.array([True, True, True, True, False])
    dirs = np.tile([0.0, 0.0, -1.0], (5, 1))
    c = contact_points(nails, fingers, OFFS, dirs)
    np.testing.assert_allclose(c[:4], nails[:4] - OFFS[:4, None] * [0, 0, 1])
    std = np.array([0.01, 0.02, 0.03, 0.04, np.nan])
    cov = contact_model_covariance(nails, fingers, OFFS, offset_std=0.0003, direction_std=std, directions=dirs)
    np.testing.assert_allclose(cov[2, 0, 0], (OFFS[2] * 0.03) ** 2, rtol=2e-3)      # first order, to 0.03²
    np.testing.assert_allclose(cov[2, 2, 2], 0.0003 ** 2 + 2 * OFFS[2] ** 2 * 0.03 ** 4)
    # the nails' own covariance goes through one to one (a fixed direction), the direction's error is added
    use = fingers.copy()
    ncov = np.eye(12) * 1e-8
    cc, ccov = contacts_with_covariance(nails, fingers, OFFS, ncov, use, offset_std_hand=0.0003,
                                        direction_std=std, directions=dirs)
    np.testing.assert_allclose(cc, c)
    np.testing.assert_allclose(ccov[1], np.eye(3) * 1e-8 + cov[1], rtol=1e-6)


def test_a_direction_error_moves_the_contact_at_most_as_a_uniform_direction_would():
    """The given direction's error term is the second moment of a von Mises-Fisher scatter: the first-order
    ``std²`` across (and ``2 std⁴`` along) while small, and a uniform direction's ``I/3 + u u^T`` for a direction
    not known at all, where the first-order term would put the contact metres away (a surface fit whose
    neighbours' nails are that uncertain)."""
    from scipy.stats import vonmises_fisher

    from dualgrasp_fg.calibration import direction_error_moments

    u = np.array([0.0, 0.0, -1.0])
    for std in (0.3, 1.5):
        x = vonmises_fisher(u, 1.0 / std**2).rvs(400_000, random_state=np.random.default_rng(2))
        e = x - u
        across, along = direction_error_moments(std)
        assert np.mean(e[:, 0] ** 2) == pytest.approx(across, rel=0.02)
        assert np.mean(e[:, 2] ** 2) == pytest.approx(along, rel=0.02)
    assert direction_error_moments(0.01) == pytest.approx((0.01**2, 2 * 0.01**4), rel=1e-3)
    assert direction_error_moments(np.inf) == (1 / 3, 4 / 3)
    assert direction_error_moments(1e6) == pytest.approx((1 / 3, 4 / 3), rel=1e-6)
    nails = np.array([[0.0, 0, 0], [0.05, 0, 0], [0.05, 0.02, 0], [0.05, -0.02, 0], [np.nan] * 3])
    fingers = np.array([True, True, True, True, False])
    dirs = np.tile(u, (5, 1))
    cov = contact_model_covariance(nails, fingers, OFFS, offset_std=0.0, direction_std=np.full(5, 1e3),
                                   directions=dirs)
    P = np.outer(u, u)
    np.testing.assert_allclose(cov[1], OFFS[1] ** 2 * ((np.eye(3) - P) / 3 + 4 / 3 * P), rtol=1e-3)
    assert np.sqrt(np.trace(cov[1])) < 2 * OFFS[1]


def test_direction_option_checked_and_flat_name():
    assert ContactUncertainty().direction == "surface"
    assert GraphParams().with_(contact_direction="paper").contacts.direction == "paper"
    with pytest.raises(EstimationError, match="direction must be one of"):
        ContactUncertainty(direction="normal")
    with pytest.raises(EstimationError, match="radius"):
        SurfaceParams(radius=0.0)


def test_graph_surface_beats_paper_rule_noise_free():
    from drivers.sim import simulate
    from dualgrasp_fg.evaluate import evaluate
    from dualgrasp_fg.pipeline import reconstruct

    rec = simulate("orange", seed=3, rate=30.0, noise="noise-free")
    got, models = {}, {}
    for rule in ("surface", "paper"):
        res = reconstruct(rec, "graph", estimator_params=GraphParams().with_(contact_direction=rule))
        got[rule] = evaluate(res.model, rec)["contact_rmse_m"]
        models[rule] = res.model
    assert got["surface"] < 1e-4 < 2e-3 < got["paper"]
    assert models["paper"].meta["contacts"]["shapes"] == []


def test_the_fitted_surface_is_part_of_the_model():
    """The surface rule's shapes go into MODEL.json (``meta["contacts"]["shapes"]``, in the object frame: each
    shape's contacts lie on it), the figure and the 3-D scene."""
    import json

    from drivers.sim import simulate
    from dualgrasp_fg.contact_surface import surface_meshes
    from dualgrasp_fg.export import scene
    from dualgrasp_fg.layout import FINGERS
    from dualgrasp_fg.model import ObjectModel
    from dualgrasp_fg.pipeline import reconstruct
    from dualgrasp_fg.plot import plot_model

    for obj, kinds in (("orange", {"sphere"}), ("bottle", {"cylinder"}), ("book", {"plane"})):
        rec = simulate(obj, seed=3 if obj != "book" else 2, rate=30.0, noise="noise-free")
        m = reconstruct(rec, "graph").model
        shapes = m.meta["contacts"]["shapes"]
        assert {sh["kind"] for sh in shapes} == kinds, (obj, shapes)
        for sh in shapes:
            P = np.array([m.grasps[g].contacts[FINGERS.index(f)] for g, f in sh["contacts"]])
            if sh["kind"] == "plane":
                r = P @ np.asarray(sh["normal"]) - sh["offset"]
            elif sh["kind"] == "sphere":
                r = np.linalg.norm(P - np.asarray(sh["center"]), axis=1) - sh["radius"]
            else:
                a, v = np.asarray(sh["axis"]), P - np.asarray(sh["point"])
                r = np.linalg.norm(v - np.outer(v @ a, a), axis=1) - sh["radius"]
            assert len(P) >= 5 and np.abs(r).max() < 1e-6, (obj, sh["kind"], np.abs(r).max())
        if obj == "orange":
            assert shapes[0]["radius"] == pytest.approx(0.040, abs=1e-4)
        back = ObjectModel.from_dict(json.loads(json.dumps(m.to_dict())))
        assert back.meta["contacts"]["shapes"] == shapes
        names = [n for n, _, _ in surface_meshes(back)]
        assert len(names) == len(shapes) and all(n.split("_")[-1] in kinds for n in names)
        assert set(names) <= set(scene(back).geometry)
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plot_model(back)                       # the book's planes, in every view
    drawn = [c for a in fig.axes for c in a.collections if isinstance(c, Poly3DCollection)]
    assert len(drawn) == len(fig.axes[:3]) * len(shapes)
    labels = [t.get_text() for t in fig.legends[0].get_texts()] if fig.legends else []
    assert any(t.startswith("fitted surface (plane)") for t in labels), labels


@pytest.mark.parametrize("shape", ["plane", "sphere", "cylinder"])
def test_residual_jacobian_is_the_residuals_derivative(shape):
    from dualgrasp_fg import contact_surface as cs

    rng = np.random.default_rng(11)
    X = rng.normal(0, 0.05, (9, 3))
    q = rng.normal(0, 0.05, cs._N_PARAMS[shape])
    e0 = _unit(rng.standard_normal(3))
    base = {"plane": {"n0": e0, "t": cs._basis(e0)}, "sphere": {},
            "cylinder": {"a0": e0, "t": cs._basis(e0), "o": rng.normal(0, 0.01, 3)}}[shape]
    J = cs._residual_jacobian(shape, q, base, X)
    h = 1e-7
    for i in range(q.size):
        a, b = q.copy(), q.copy()
        a[i] += h
        b[i] -= h
        fd = (cs._residual(shape, cs._unpack(shape, a, base), X, 0.0)
              - cs._residual(shape, cs._unpack(shape, b, base), X, 0.0)) / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, atol=1e-8)


def test_batched_robust_fits_find_scipys_minimum():
    """The candidates' batched soft-L1 fits reach the minimum ``scipy.optimize.least_squares`` finds one at a time,
    fits of different sizes padded into one batch, an outlier down-weighted the same way."""
    from scipy.optimize import least_squares

    from dualgrasp_fg import contact_surface as cs
    from dualgrasp_fg._batch_lsq import robust_fits

    rng = np.random.default_rng(4)
    sizes, B, scale = [6, 9, 12, 7], 4, 0.0005
    X = np.zeros((B, 12, 3))
    mask = np.arange(12)[None] < np.array(sizes)[:, None]
    q0 = np.zeros((B, 4))
    for b, n in enumerate(sizes):        # noisy patches of balls, one nail 5 mm off
        c, r = rng.normal(0, 0.02, 3), rng.uniform(0.02, 0.05)
        u = _unit(_unit(rng.standard_normal(3)) + 0.6 * rng.standard_normal((n, 3)))
        X[b, :n] = c + (r + rng.normal(0, 2e-4, (n, 1))) * u
        X[b, 0] += 0.005 * u[0]
        X[b, n:] = X[b, 0]
        q0[b] = np.r_[c + rng.normal(0, 0.003, 3), r * 1.1]

    def fun_jac(q, sel):
        return cs._batch_residuals("sphere", q, {}, X[sel], np.zeros((sel.size, 12)))

    q, cost = robust_fits(fun_jac, q0, mask, scale)
    for b, n in enumerate(sizes):
        ref = least_squares(lambda p, Xb=X[b, :n]: cs._residual("sphere", (p[:3], p[3]), Xb, 0.0), q0[b],
                            loss="soft_l1", f_scale=scale, method="trf", xtol=1e-12, ftol=1e-12)
        np.testing.assert_allclose(q[b], ref.x, atol=2e-6)
        assert cost[b] == pytest.approx(ref.cost, rel=1e-5)


def test_candidate_pairs_grow_with_the_grasps_not_their_square():
    """Each grasp seeds fits with its nearest neighbours only: on a ball 40 grasps all touch, twice the grasps
    make about twice the candidates (every pair of 40 would be four times those of 20), and the directions stay
    within a degree."""
    from dualgrasp_fg import contact_surface as cs

    def count(n):
        nails, normals = _sphere_grasps(np.random.default_rng(2), n=n)
        gi, fi = np.nonzero(np.ones((n, 5), bool))
        U = np.stack([offset_directions(nails[g], np.ones(5, bool)) for g in range(n)])[gi, fi]
        return len(cs._candidates(nails[gi, fi], U, gi, SurfaceParams())), nails, normals

    (c20, _, _), (c40, nails, normals) = count(20), count(40)
    assert c40 < 2.4 * c20, (c20, c40)
    fingers = np.ones(nails.shape[:2], bool)
    sd = surface_directions(nails, fingers, np.tile(OFFS, (40, 1)), 0.25)
    assert _angles_deg(sd.directions, normals, fingers).max() < 1.0


def _two_rows_on_a_slab(across: float):
    """Two pinches across a slab (faces z = ±15 mm) whose finger rows run along x, ``across`` metres apart in y."""
    nails = []
    for x0, y0 in [(0.0, 0.0), (0.03, across)]:
        row = [np.array([x0 + k * 0.019, y0, 0.0]) for k in (1.5, 0.5, -0.5, -1.5)]
        thumb = np.array([x0, y0 - 0.004, 0.0])
        n_ = np.array([[0, 0, -1.0]] + [[0, 0, 1.0]] * 4)
        nails.append(np.array([thumb] + row) + (0.015 + OFFS)[:, None] * n_)
    return np.array(nails)


@pytest.mark.parametrize("across, fitted", [(0.0015, False), (0.02, True)])
def test_a_plane_two_finger_rows_fix_along_one_line_is_not_taken_under_the_nails_errors(across, fitted):
    """The fit's residuals fix a plane through two finger rows 1.5 mm apart as well as through rows 20 mm apart;
    each grasp's nails off together by 1 mm (their pose chain) leave its tilt about the rows unknown in the first
    case only, where the contacts keep the rule."""
    nails = _two_rows_on_a_slab(across)
    fingers = np.ones((2, 5), bool)
    offs = np.tile(OFFS, (2, 1))
    alone = surface_directions(nails, fingers, offs, 0.25)
    assert np.all(alone.shape[:, 1:] == "plane"), alone.shape
    nail_cov = np.tile(np.kron(np.ones((5, 5)), np.eye(3)) * 1e-6 + np.eye(15) * 1e-10, (2, 1, 1))
    sd = surface_directions(nails, fingers, offs, 0.25, nail_cov=nail_cov)
    assert np.all(sd.shape[:, 1:] == ("plane" if fitted else "rule")), sd.shape
    listed = [c for sh in sd.shapes for c in sh["contacts"]]
    assert (len(listed) == 8) if fitted else not listed


@pytest.mark.parametrize("make, shape", [(_cylinder_grasps, "cylinder"), (_slab_grasps, "plane"),
                                         (_sphere_grasps, "sphere")])
def test_batched_candidate_fits_agree_with_scipys_one_at_a_time(make, shape):
    """``_fit_candidates`` (every start of every candidate batched, the lowest cost kept) gives the geometry
    ``_fit`` (scipy, one fit at a time) gives, on a shape's own nails with 0.2 mm of noise: a barrel from several
    axis guesses, a slab's face, a ball; in the candidates' order, two-grasp candidates (another bucket) among
    them."""
    from dualgrasp_fg import contact_surface as cs

    rng = np.random.default_rng(8)
    nails, _ = make(rng, n=6)
    nails = nails + rng.normal(0, 2e-4, nails.shape)
    gi, fi = np.nonzero(np.ones(nails.shape[:2], bool))
    if shape == "plane":     # the fingers' face
        gi, fi = gi[fi > 0], fi[fi > 0]
    X, L = nails[gi, fi], OFFS[fi]
    U = np.stack([offset_directions(nails[g], np.ones(5, bool)) for g in range(len(nails))])[gi, fi]
    todo = [(shape, np.arange(len(X)))] + [(shape, np.flatnonzero((gi == a) | (gi == a + 1))) for a in (0, 2)]
    batched = cs._fit_candidates(todo, X, L, U, 0.0005)
    assert [s for s, _ in batched] == [shape] * 3
    for (_, idx), (_, geo) in zip(todo, batched):
        ref = cs._fit(shape, X[idx], L[idx], U[idx], cs._unit(-U[idx].mean(axis=0)), 0.0005)
        assert ref is not None       # the same surface (a barrel's axis either way): residuals and normals
        np.testing.assert_allclose(cs._residual(shape, geo, X, L), cs._residual(shape, ref[0], X, L), atol=1e-7)
        np.testing.assert_allclose(cs._normals(shape, geo, X), cs._normals(shape, ref[0], X), atol=1e-6)
