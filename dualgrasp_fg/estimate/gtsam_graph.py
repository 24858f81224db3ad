"""The graph estimator's factor graph as ``gtsam`` objects: the reference the batch solve is tested against.

Each factor is a ``gtsam.CustomFactor`` whose error function calls the factor's kernel in
:mod:`dualgrasp_fg.estimate.factors` for that one factor and fills gtsam's Jacobians from the kernel's blocks, so
the oracle, the batch solve and the live window share one factor model. gtsam's noise models do the whitening
(the kernels are called with unit noise); the conventions are gtsam's: poses perturbed on the right,
``T ⊕ xi = T Exp(xi)``, tangent (rotation, translation).

Keys: :func:`X` (``world_T_object`` of a held frame, Pose3), :func:`P` (a grasp's diode in the object frame,
Point3), :func:`D` (a grasp's drift knot, a 1-vector in rad). :func:`build_gtsam_graph` builds the whole graph
of :mod:`dualgrasp_fg.estimate.graph` (whose docstring documents the model) for a block of held frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from . import factors as fx

if TYPE_CHECKING:
    from ..recording import Recording
    from ..timeline import Timeline
    from ._graph_params import GraphParams

__all__ = ["X", "P", "D", "sighting_factor", "constant_velocity_factor", "drift_factor", "build_gtsam_graph"]


def X(i: int) -> int:
    """gtsam key of ``world_T_object`` at local held frame ``i``."""
    import gtsam

    return gtsam.symbol("x", int(i))


def P(g: int, d: int) -> int:
    """gtsam key of diode ``d`` (0..7) of grasp ``g`` in the object frame (Point3)."""
    import gtsam

    return gtsam.symbol("p", 8 * int(g) + int(d))


def D(g: int, k: int) -> int:
    """gtsam key of drift knot ``k`` of grasp ``g`` (a 1-vector: the drift angle, rad)."""
    import gtsam

    return gtsam.symbol("d", 100000 * int(g) + int(k))


def _sighting_noise(sigma: float, robust_k: float | None, series_weight: float | None):
    """The noise model of :func:`sighting_factor`."""
    import gtsam

    w = 1.0 if series_weight is None else float(series_weight)
    if robust_k is None:
        return gtsam.noiseModel.Isotropic.Sigma(3, sigma / np.sqrt(w))
    base = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
    if w == 1.0:
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(float(robust_k)), base)
    k, s = float(robust_k), np.array([w])
    est = gtsam.noiseModel.mEstimator.Custom(
        lambda d: float(fx.weighted_huber(np.array([d]), k, s)[0][0]),
        lambda d: float(fx.weighted_huber(np.array([d]), k, s)[1][0]),
        gtsam.noiseModel.mEstimator.Base.ReweightScheme.Block, "weighted_huber")
    return gtsam.noiseModel.Robust.Create(est, base)


def sighting_factor(pose_key: int, point_key: int, z: np.ndarray, sigma: float, robust_k: float | None = None,
                    *, drift_keys: tuple[int | None, int | None] | None = None, alpha: float = 0.0,
                    centroid: np.ndarray | None = None, axis: np.ndarray | None = None,
                    series_weight: float | None = None):
    """A ``gtsam.CustomFactor``: ``z = world_T_object · (c + Exp(theta u) (p - c)) + N(0, sigma² I)``.

    Without ``drift_keys`` the hand is rigid (``z = world_T_object · p``). With ``drift_keys = (k_a, k_b)``
    (1-vector values; a key may be None for a knot fixed at 0) ``theta = (1 - alpha) theta_a + alpha theta_b``
    about the pivot ``axis`` ``u`` through ``centroid`` ``c``. The Huber loss is ``gtsam.noiseModel.Robust``
    with ``mEstimator.Huber(robust_k)`` over the whitened distance; with a ``series_weight`` (``Problem.s_weight``)
    it is :func:`.factors.weighted_huber`'s (an ``mEstimator.Custom``; the weight alone, without ``robust_k``, scales
    the noise by ``1 / sqrt(weight)``). The error is the world-frame residual ``T q - z`` (m) and its Jacobians
    (:meth:`.factors.SightingBlocks.world`: ``Pose3.transformFrom``'s).
    """
    import gtsam

    z = np.asarray(z, dtype=np.float64).reshape(1, 3)
    noise = _sighting_noise(float(sigma), robust_k, series_weight)
    c = np.zeros((1, 3)) if centroid is None else np.asarray(centroid, dtype=np.float64).reshape(1, 3)
    u = np.array([[0.0, 0.0, 1.0]]) if axis is None else np.asarray(axis, dtype=np.float64).reshape(1, 3)
    dk = [k for k in (drift_keys or ()) if k is not None]
    which = [j for j, k in enumerate(drift_keys or ()) if k is not None]
    beta = (1.0 - alpha, alpha)
    keys = [pose_key, point_key] + dk

    def error(this, values, jacobians):
        T = values.atPose3(this.keys()[0]).matrix()[None]
        p = np.asarray(values.atPoint3(this.keys()[1]), dtype=np.float64).reshape(1, 3)
        drift = None
        if drift_keys is not None:
            th = sum(beta[j] * float(values.atVector(kk)[0]) for j, kk in zip(which, this.keys()[2:]))
            drift = fx.HandDrift(rotation=fx.drift_rotation(np.array([th]), u), centre=c, axis=u)
        r, Jx, Jp, Jt = fx.sighting(T, p, z, 1.0, drift=drift).world(T)
        if jacobians is not None:
            jacobians[0] = Jx[0]
            jacobians[1] = Jp[0]
            for slot, j in enumerate(which):
                jacobians[2 + slot] = beta[j] * Jt[0].reshape(3, 1)
        return r[0]

    return gtsam.CustomFactor(noise, keys, error)


def constant_velocity_factor(k0: int, k1: int, k2: int, dt_a: float, dt_b: float, accel_psd=(400.0, 20.0)):
    """A ``gtsam.CustomFactor`` on three consecutive poses: the constant-velocity (WNOA) prior.

    ``e = Log(T1^-1 T2) / dt_b - Log(T0^-1 T1) / dt_a ~ N(0, Qc (dt_a + dt_b) / 3)``, ``Qc = diag(accel_psd)``
    (rotation, translation), in rad/s and m/s (:func:`.factors.constant_velocity`).
    """
    import gtsam

    q = np.repeat(np.asarray(accel_psd, dtype=np.float64), 3)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(q * (dt_a + dt_b) / 3.0))
    dt = np.array([dt_a, dt_b], dtype=np.float64)

    def error(this, values, jacobians):
        T = np.stack([values.atPose3(k).matrix() for k in this.keys()])
        cv = fx.constant_velocity(T, dt, None, jacobians=jacobians is not None)
        if jacobians is not None and cv.J is not None:
            for a in range(3):
                jacobians[a] = cv.J[a][0]
        return cv.r[0]

    return gtsam.CustomFactor(noise, [k0, k1, k2], error)


def drift_factor(ka: int, kb: int, a: float, sigma: float):
    """A ``gtsam.CustomFactor`` on two consecutive drift knots (1-vectors): ``theta_b - a theta_a ~ N(0, sigma^2)``.

    ``a = exp(-dt / tau)``, ``sigma = s sqrt(1 - a^2)`` for the Ornstein-Uhlenbeck prior (``a = 1``: a random
    walk, the same as ``BetweenFactorVector``); :func:`.factors.drift_prior`.
    """
    import gtsam

    def error(this, values, jacobians):
        blk = fx.drift_prior(values.atVector(this.keys()[0]), values.atVector(this.keys()[1]), a, 1.0)
        if jacobians is not None:
            jacobians[0] = np.array([[float(blk.ja[0])]])
            jacobians[1] = np.array([[float(blk.jb[0])]])
        return blk.r

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)), [ka, kb], error)


def build_gtsam_graph(rec: Recording, timeline: Timeline, params: GraphParams | None = None, *, filled=None,
                      frames: range | None = None, world_T_object: np.ndarray | None = None,
                      shapes: Sequence[np.ndarray] | None = None, centroids: np.ndarray | None = None,
                      axes: np.ndarray | None = None, gauge: bool = True):
    """The factor graph of :mod:`dualgrasp_fg.estimate.graph` as ``gtsam`` objects, for a block of held frames.

    Parameters
    ----------
    frames : range, optional
        Local held-frame indices (0 = ``timeline.grasps[0].start``) to build factors for (default: all). Sightings
        and motion-prior factors of frames in the block are added (a motion factor needs its three frames in the
        block), drift priors of the grasps' knots touched by the block; the gauge prior when frame 0 is in it and
        ``gauge``.
    world_T_object, shapes
        Initial values (``[N, 4, 4]``, per grasp ``[8, 3]``); default: ``graph.initial_guess``.
    centroids, axes
        Drift pivots ``[G, 3]`` (default: ``graph.pivots`` of ``shapes``).

    Returns
    -------
    graph : gtsam.NonlinearFactorGraph
    values : gtsam.Values
        Initial values of the keys :func:`X`, :func:`P`, :func:`D` the graph uses.
    problem
        The private problem layout (for bookkeeping: ``problem.fg_*``, ``problem.shape_index``, knots).

    This graph is what the batch solve optimises (the tests check that ``graph.error`` equals its cost and that
    gtsam's own optimiser reaches the same solution on small recordings); the batch solve is the fast path.
    """
    import gtsam

    from ._graph_params import GraphParams
    from ._graph_problem import build_problem, initial_guess

    params = params or GraphParams()
    if world_T_object is None or shapes is None:
        T0, sh0 = initial_guess(rec, timeline, params, filled=filled)
        world_T_object = T0 if world_T_object is None else world_T_object
        shapes = sh0 if shapes is None else shapes
    prob, _ = build_problem(rec, timeline, params, filled=filled, centroids=centroids, axes=axes, init_shapes=shapes)
    inblock = np.zeros(prob.N, dtype=bool)
    inblock[list(range(prob.N) if frames is None else frames)] = True
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i in np.flatnonzero(inblock).tolist():
        values.insert(X(i), gtsam.Pose3(np.asarray(world_T_object[i])))
    used_d = _add_sightings(graph, values, prob, params, inblock, shapes)
    dts = np.diff(prob.t)
    for i in range(1, prob.N - 1):
        if inblock[i - 1] and inblock[i] and inblock[i + 1]:
            graph.add(constant_velocity_factor(X(i - 1), X(i), X(i + 1), float(dts[i - 1]), float(dts[i]),
                                               params.motion.accel_psd))
    if prob.drift:
        _add_drift_priors(graph, values, prob, used_d)
    if gauge and inblock[0]:
        graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, params.gauge_sigma)))
    return graph, values, prob


def _add_sightings(graph, values, prob, params, inblock: np.ndarray, shapes) -> set:
    """The sighting factors of the frames in the block and the initial values of their diodes; returns the
    drift knots ``(g, k)`` they touch."""
    used_p: set[tuple[int, int]] = set()
    used_d: set[tuple[int, int]] = set()
    for s in range(prob.s_fg.size):
        f = prob.s_fg[s]
        i = int(prob.fg_i[f])
        if not inblock[i]:
            continue
        g = int(prob.fg_g[f])
        d = int(prob.s_slot[s])
        dkeys: tuple[int | None, int | None] | None = None
        if prob.drift:
            kv = prob.knot_var[g]
            k = int(prob.fg_k[f])
            dkeys = (D(g, k) if kv[k] >= 0 else None, D(g, k + 1) if kv[k + 1] >= 0 else None)
            used_d.update((g, kk) for kk in (k, k + 1) if kv[kk] >= 0)
        # the sighting's series weight (Problem.s_weight), as the batch weighs it (factors.weighted_huber)
        w = None if prob.s_weight is None else float(prob.s_weight[s])
        if w is not None and w <= 0.0:
            continue
        huber_k = params.noise.robust_k
        if g >= prob.n_hand_grasps:   # an object marker: the rigid sighting of its own noise, no drift
            graph.add(sighting_factor(X(i), P(g, d), prob.s_z[s], params.noise.marker_sigma, huber_k,
                                      series_weight=w))
        else:
            graph.add(sighting_factor(X(i), P(g, d), prob.s_z[s], params.noise.sigma, huber_k,
                                      drift_keys=dkeys, alpha=float(prob.fg_alpha[f]), centroid=prob.centroid[g],
                                      axis=prob.axis[g], series_weight=w))
        used_p.add((g, d))
    for (g, d) in sorted(used_p):
        values.insert(P(g, d), np.asarray(shapes[g][d], dtype=np.float64))
    return used_d


def _add_drift_priors(graph, values, prob, used_d: set) -> None:
    """The drift knots' initial values (0) and the drift priors between the knots in ``used_d``."""
    import gtsam

    from . import _graph_core as core

    knots = sorted(used_d)
    for (g, k) in knots:
        values.insert(D(g, k), np.zeros(1))
    kset = set(knots)
    pairs = iter(core.drift_pairs(prob))
    for g in range(prob.n_hand_grasps):
        kv = prob.knot_var[g]
        for k in range(len(kv) - 1):
            _, _, a, var = next(pairs)
            if k == 0 and (g, 1) in kset:
                graph.add(gtsam.PriorFactorVector(D(g, 1), np.zeros(1),
                                                  gtsam.noiseModel.Isotropic.Sigma(1, float(np.sqrt(var)))))
            elif (g, k) in kset and (g, k + 1) in kset:
                graph.add(drift_factor(D(g, k), D(g, k + 1), a, float(np.sqrt(var))))
