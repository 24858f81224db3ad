"""The live estimator's final covariance under correlated errors (``estimate/_live_errors.py``): exactly the white
model's where the errors are white, larger where they are correlated in time, and the batch sandwich's within a
stated factor on the same recording."""

from __future__ import annotations

import numpy as np
import pytest

from dualgrasp_fg.estimate._live_errors import TAU_GRID, WOBBLE_TAU_GRID, ErrorPropagation, _interpolate
from dualgrasp_fg.estimate.graph import ErrorModel, GraphParams
from dualgrasp_fg.estimate.live import LiveParams, estimate_live

from .test_live import handmade_demo


@pytest.fixture(scope="module")
def white_demo():
    rec, _ = handmade_demo(seconds=6.0, rate=120.0, seed=1)   # white 0.5 mm diode noise, rigid hands
    return rec


def test_a_white_error_of_sigma_gives_the_white_models_covariance_exactly(white_demo):
    """Propagated through every window's solve and marginalisation, the true covariance under white errors of the
    model's own ``sigma`` (no Huber down-weighting: each sighting's weight 1) is the inverse of the prior's
    information: the algebra of the propagation (A, M, Y, the priors' model part) against the window's own."""
    gp = GraphParams().with_(robust_k=None, outlier_gate=None)
    white = estimate_live(white_demo, params=LiveParams(graph=gp.with_(covariance="white")))
    told = estimate_live(white_demo, params=LiveParams(graph=gp.with_(errors=ErrorModel(white=gp.noise.sigma))))
    np.testing.assert_array_equal(told.world_T_object, white.world_T_object)   # the estimate is not changed
    P, Q = white.final_covariance, told.final_covariance
    assert np.max(np.abs(Q - P)) < 1e-9 * np.max(np.abs(P))
    assert told.meta["error_model"]["source"] == "told"
    np.testing.assert_allclose(told.meta["error_model"]["white_final_covariance"], P, rtol=0, atol=1e-15)
    # white is today's: no error model recorded, the covariance the inverse of the prior's information
    assert "error_model" not in white.meta
    # linear in the errors' variance: white 2 sigma and 3 sigma add 3 and 8 times the sightings' part
    R, S = (estimate_live(white_demo, params=LiveParams(graph=gp.with_(errors=ErrorModel(white=k * gp.noise.sigma))))
            .final_covariance for k in (2, 3))
    np.testing.assert_allclose(S - P, 8.0 / 3.0 * (R - P), rtol=1e-7, atol=1e-12 * np.max(np.abs(P)))
    assert np.all(np.diag(R) > 1.5 * np.diag(P))


def test_with_drift_knots_a_white_error_of_sigma_gives_the_white_models_covariance_exactly(white_demo):
    """The same identity with the hand's drift knots in the window (their columns of the sighting Jacobians)."""
    gp = GraphParams().with_(robust_k=None, outlier_gate=None, drift=True)
    white = estimate_live(white_demo, params=LiveParams(graph=gp.with_(covariance="white")))
    told = estimate_live(white_demo, params=LiveParams(graph=gp.with_(errors=ErrorModel(white=gp.noise.sigma))))
    assert white.solver.extra["n_drift_knots"] > 0
    P = white.final_covariance
    assert np.max(np.abs(told.final_covariance - P)) < 1e-9 * np.max(np.abs(P))


def test_measured_on_white_errors_the_covariance_stays_the_white_one(white_demo):
    """Nothing told, on a recording whose errors are white: live measures them (the batch's functions, on the
    frames it received) and its covariance stays within a few percent of the white model's, but for the wobble
    the few handovers of six seconds cannot rule out (the posterior mean: a few mrad, most of it about one axis)."""
    m = estimate_live(white_demo)
    em = m.meta["error_model"]
    assert em["source"] == "measured"
    assert 0.45e-3 < em["white_m"] < 0.55e-3                     # the demo's 0.5 mm
    white = np.array(em["white_final_covariance"])
    ratio = np.sqrt(np.diag(m.final_covariance) / np.diag(white))
    assert np.all((ratio > 0.98) & (ratio < 1.2)), ratio
    assert np.sum(ratio > 1.1) <= 1 and em["wobble_rad"] < 5e-3, (ratio, em["wobble_rad"])


@pytest.fixture(scope="module")
def correlated():
    """A default-profile simulated recording (slow diode error 0.4 mm with a 1 s correlation time, the hands'
    wobble), the batch front end's timeline and the default batch graph (covariance under the measured errors)."""
    import drivers.sim as sim
    from dualgrasp_fg.calibration import DEFAULT_OFFSETS
    from dualgrasp_fg.estimate.graph import estimate_graph
    from dualgrasp_fg.timeline import build_timeline, detect_contacts

    rec = sim.simulate("bottle", seed=5, rate=120.0, duration=16.0)
    tl = build_timeline(rec, detect_contacts(rec))
    # the batch weighed as live weighs (every sighting alike): the same estimate up to linearisation
    return rec, tl, estimate_graph(rec, tl, DEFAULT_OFFSETS, GraphParams().with_(weights="white"))


def test_correlated_is_larger_than_white_and_agrees_with_the_batch_sandwich(correlated):
    """On the same grasp periods and under the batch's measured error model, live's final covariance is the
    batch sandwich's within 10 % in standard deviation per Pose3 component (the live estimate is the batch's up to
    linearisation), and more than 1.3x the white model's (this 16 s recording: 1.46-1.87x; 2.3-3.3x on the
    honesty campaign's 24 s ones); measuring the errors itself, within 15 %."""
    rec, tl, batch = correlated
    em = batch.meta["error_model"]
    assert em["slow_m"] > 0 and em["wobble_rad"] > 0
    told = ErrorModel(white=em["white_m"], slow=em["slow_m"], tau=em["tau_s"], wobble=em["wobble_rad"],
                      wobble_tau=em["wobble_tau_s"])
    live = estimate_live(rec, timeline=tl, params=LiveParams(graph=GraphParams().with_(errors=told)))
    assert live.frames[-1] == batch.frames[-1]
    sd_b = np.sqrt(np.diag(batch.final_covariance))
    sd_l = np.sqrt(np.diag(live.final_covariance))
    assert np.all(np.abs(sd_l / sd_b - 1.0) < 0.10), sd_l / sd_b
    sd_w = np.sqrt(np.diag(live.meta["error_model"]["white_final_covariance"]))
    assert np.all(sd_l > 1.3 * sd_w), sd_l / sd_w
    measured = estimate_live(rec, timeline=tl)
    lem = measured.meta["error_model"]
    assert lem["source"] == "measured" and lem["wobble_in_covariance"]
    # the same diodes' figures as the batch (the same function on the same frames, raw here, conditioned there)
    assert abs(lem["white_m"] / em["white_m"] - 1) < 0.05 and abs(lem["slow_m"] / em["slow_m"] - 1) < 0.05
    ratio = np.sqrt(np.diag(measured.final_covariance)) / sd_b
    assert np.all(np.abs(ratio - 1.0) < 0.15), ratio


def test_interpolation_follows_a_power_law_and_takes_the_ends_outside():
    B0 = np.array([[2.0, 0.5], [0.5, 1.0]])
    grid = np.array([0.1, 0.2, 0.4])
    blocks = [g**0.7 * B0 for g in grid]
    np.testing.assert_allclose(_interpolate(grid, blocks, 0.2, "tau", []), blocks[1])
    np.testing.assert_allclose(_interpolate(grid, blocks, 0.3, "tau", []), 0.3**0.7 * B0, rtol=1e-12)
    notes: list[str] = []
    np.testing.assert_allclose(_interpolate(grid, blocks, 5.0, "tau", notes), blocks[-1])
    assert notes and "outside" in notes[0]
    assert _interpolate(grid[:1], blocks[:1], 7.0, "tau", []) is blocks[0]


def test_told_times_are_propagated_alone_and_drift_knots_leave_the_wobble_out():
    told = ErrorModel(white=1e-4, slow=2e-4, tau=0.3, wobble=5e-3, wobble_tau=0.4)
    ep = ErrorPropagation(GraphParams().with_(errors=told))
    assert ep.taus.tolist() == [0.3] and ep.wtaus.tolist() == [0.4]
    assert ErrorPropagation(GraphParams().with_(errors=ErrorModel(white=1e-4))).taus.size == 0
    measured = ErrorPropagation(GraphParams())
    np.testing.assert_array_equal(measured.taus, TAU_GRID)
    np.testing.assert_array_equal(measured.wtaus, WOBBLE_TAU_GRID)
    assert ErrorPropagation(GraphParams().with_(drift=True)).wtaus.size == 0
