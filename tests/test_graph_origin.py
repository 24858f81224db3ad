"""The point of the object the motion prior is on (``MotionParams.origin``, :func:`graph.prior_origin`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dualgrasp_fg.errors import EstimationError
from dualgrasp_fg.estimate import factors as fx
from dualgrasp_fg.estimate import graph as G
from dualgrasp_fg.estimate.graph import GraphParams, MotionParams
from dualgrasp_fg.geometry import so3_exp

from .test_graph import synthetic

PSD = (1e-4, 1e-4)   # a tight prior: the noise-free test motions cost it well above MIN_ORIGIN_GAIN


def _translate(c) -> np.ndarray:
    X = np.eye(4)
    X[:3, 3] = c
    return X


def _prior_residuals(T, t, c) -> np.ndarray:
    """``[n, 6]`` whitened residuals (rotation, translation) with the object frame's origin at ``c``."""
    return fx.constant_velocity(T @ _translate(c)[None], np.diff(t), np.repeat(PSD, 3), jacobians=False).r


def _prior_cost(T, t, c) -> float:
    return 0.5 * float(np.sum(_prior_residuals(T, t, c) ** 2))


def _turning_about(point, n=400, rate=100.0):
    """``(T, t)``: an object frame (origin at zero at t = 0) turning back and forth about two axes through the
    world point ``point``, which stays still: the motion is smoothest about ``point``."""
    t = np.arange(n) / rate
    rv = np.stack([0.4 * np.sin(1.3 * t), 0.3 * np.sin(0.7 * t + 0.5) - 0.3 * np.sin(0.5), 0.0 * t], axis=1)
    R = so3_exp(rv)
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, :3] = R
    T[:, :3, 3] = point - np.einsum("nij,j->ni", R, point)
    return T, t


def test_a_frame_turning_about_a_still_point_has_its_smoothest_origin_there():
    point = np.array([0.05, -0.12, 0.08])
    T, t = _turning_about(point)
    c = G.prior_origin(T, t, PSD)
    np.testing.assert_allclose(c, point, atol=1e-6)
    # what is left is the turn's own acceleration; the translation's, which the origin sets, is gone
    r, r0 = _prior_residuals(T, t, c), _prior_residuals(T, t, np.zeros(3))
    assert np.abs(r[:, 3:]).max() < 1e-6 * np.abs(r0[:, 3:]).max()
    np.testing.assert_allclose(r[:, :3], r0[:, :3], atol=1e-12)


def test_the_origin_is_the_prior_s_least_squares_minimum_and_moves_with_the_frame():
    rng = np.random.default_rng(3)
    T, t = _turning_about(np.array([0.02, 0.03, -0.04]))
    T = T.copy()
    T[:, :3, 3] += rng.normal(scale=2e-4, size=(T.shape[0], 3))   # a noisy estimate of it
    c = G.prior_origin(T, t, PSD)
    best = _prior_cost(T, t, c)
    for e in np.vstack([np.eye(3), -np.eye(3)]):
        assert _prior_cost(T, t, c + 1e-3 * e) > best
    # the same trajectory with its object frame's origin moved by d: the same world point
    d = np.array([0.04, -0.01, 0.02])
    np.testing.assert_allclose(G.prior_origin(T @ _translate(d)[None], t, PSD), c - d, atol=1e-9)


def test_a_motion_that_does_not_turn_leaves_the_origin_where_it_is():
    n, t = 200, np.arange(200) / 100.0
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, 0, 3] = 0.1 * np.sin(t)
    assert np.all(G.prior_origin(T, t, PSD) == 0.0)
    assert np.all(G.prior_origin(T[:2], t[:2], PSD) == 0.0)


def test_an_origin_beyond_the_hands_reach_is_shortened_to_it():
    point = np.array([2.0, 0.0, 0.0])
    T, t = _turning_about(point)
    c = G.prior_origin(T, t, PSD)
    assert np.linalg.norm(c) == pytest.approx(G.MAX_ORIGIN_SHIFT)
    np.testing.assert_allclose(c / np.linalg.norm(c), point / np.linalg.norm(point), atol=1e-6)


def test_an_unknown_origin_rule_is_refused():
    with pytest.raises(EstimationError, match="MotionParams.origin"):
        MotionParams(origin="centroid")


def test_the_shifted_guess_is_the_guess_of_the_shifted_world():
    rec, tl, _ = synthetic(seed=2, duration=3.0, n_grasps=2)
    gp = GraphParams()
    c = np.array([0.03, -0.05, 0.02])
    T, shapes = G.initial_guess(rec, tl, gp)
    T1, shapes1 = G._shift_guess(T, shapes, c)
    T2, shapes2 = G.initial_guess(G._shift(rec, c), tl, gp)
    np.testing.assert_allclose(T1, T2, atol=1e-9)
    for a, b in zip(shapes1, shapes2):
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_both_origin_rules_give_the_contract_s_object_frame_and_close_answers(monkeypatch):
    rec, tl, truth = synthetic(seed=1, duration=4.0, n_grasps=2)
    offsets = np.zeros((2, 5))
    gp = GraphParams()
    found = []
    real = G.prior_origin
    monkeypatch.setattr(G, "prior_origin", lambda *a: found.append(real(*a)) or found[-1])
    a = G.estimate_graph(rec, tl, offsets, gp)
    assert len(found) == 1 and np.linalg.norm(found[0]) > 1e-3   # the smoothest origin is not the diodes' centroid
    b = G.estimate_graph(rec, tl, offsets, dataclasses.replace(gp, motion=MotionParams(origin="diodes")))
    assert len(found) == 1
    for m in (a, b):
        np.testing.assert_allclose(np.asarray(m.world_T_object)[0], np.eye(4), atol=1e-12)
    dp = np.linalg.norm(np.asarray(a.world_T_object)[-1, :3, 3] - np.asarray(b.world_T_object)[-1, :3, 3])
    assert dp < 5e-4
    assert a.meta["params"]["motion"]["origin"] == "smoothest"
    assert b.meta["params"]["motion"]["origin"] == "diodes"
