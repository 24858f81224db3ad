"""The graph estimator's parameters, in groups (:class:`GraphParams`), and its warning class.

Every group is a frozen dataclass that checks itself on construction (:class:`~dualgrasp_fg.errors.EstimationError`
naming the field, what it must be and what came). SI units throughout: metres, seconds, radians.

>>> GraphParams(noise=NoiseParams(sigma=4e-4))                      # doctest: +SKIP
>>> GraphParams().with_(sigma=4e-4, drift=True)                     # the same by the flat names, doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np

from ..calibration import CONTACT_DIRECTION_STD, RULE_ERRORS
from ..contact_surface import DIRECTIONS
from ..errors import EstimationError

__all__ = ["GraphWarning", "ErrorModel", "NoiseParams", "MotionParams", "DriftParams", "SolverParams", "HandoverParams",
           "ContactUncertainty", "GraphParams"]

DriftModel = Literal["ou", "brownian"]
CovarianceModel = Literal["correlated", "white"]
SightingWeights = Literal["auto", "series", "white"]
WeakHandoverPolicy = Literal["error", "longest", "bridge"]


class GraphWarning(UserWarning):
    """A part of the graph is only weakly constrained (frames bridged by the motion prior alone, ...)."""


def _positive(group: str, name: str, v) -> None:
    if not (np.isfinite(v) and v > 0):
        raise EstimationError(f"{group}.{name} must be a positive number, got {v!r}")


def _at_least(group: str, name: str, v, low: int) -> None:
    if int(v) < low:
        raise EstimationError(f"{group}.{name} must be >= {low}, got {v!r}")


def _non_negative(group: str, name: str, v, unit: str) -> None:
    if not (np.isfinite(v) and v >= 0):
        raise EstimationError(f"{group}.{name} must be >= 0 {unit}, got {v!r}")


@dataclasses.dataclass(frozen=True)
class ErrorModel:
    """What the sightings' errors are, for the final pose's covariance (SI units).

    A diode's error is white noise plus a slowly varying part, a first-order Gauss-Markov process (what
    ``dualgrasp noise`` measures on real recordings); a holding hand wobbles about its grasp, an Ornstein-Uhlenbeck
    rotation about the grasp's pivot axis that moves all its diodes together.

    Attributes
    ----------
    white : float
        White part of a diode's error per axis [m].
    slow : float
        Stationary standard deviation of the slowly varying part per axis [m] (0: none).
    tau : float
        Its correlation time [s].
    wobble : float
        Stationary standard deviation of a holding hand's rotation about its grasp's pivot axis [rad] (0: none).
        Left out of the covariance where the graph models the wobble itself (``DriftParams.enabled``).
    wobble_tau : float
        Its time constant [s].
    """

    white: float
    slow: float = 0.0
    tau: float = 1.0
    wobble: float = 0.0
    wobble_tau: float = 0.5

    def __post_init__(self) -> None:
        _positive("ErrorModel", "white", self.white)
        _non_negative("ErrorModel", "slow", self.slow, "m")
        _non_negative("ErrorModel", "wobble", self.wobble, "rad")
        _positive("ErrorModel", "tau", self.tau)
        _positive("ErrorModel", "wobble_tau", self.wobble_tau)


@dataclasses.dataclass(frozen=True)
class NoiseParams:
    """The sightings' noise model.

    Attributes
    ----------
    sigma : float
        Standard deviation of a diode sighting per axis [m] (the mocap noise).
    robust_k : float or None
        Huber threshold on the whitened 3-D distance ``|z - ẑ| / sigma`` (None: plain least squares). 3.0 keeps
        97 % of Gaussian sightings in the quadratic region (chi with 3 dof), so the covariances stay honest.
    outlier_gate : float or None
        After the first (loose) convergence, sightings farther than this many sigmas, and more than three times
        the median distance of their hand's sightings in that frame, are rejected (None: never).
    covariance : {"correlated", "white"}
        The final pose's covariance (and every frame's, with ``SolverParams.frame_covariances``). ``"correlated"``
        (default): under the errors as they are — time-correlated
        diode errors and the hands' wobble (:class:`ErrorModel`) — the sandwich ``H^-1 J^T W Σ W J H^-1`` of the
        solve (``_graph_sandwich``); ``"white"``: the inverse information of the graph's own model (every sighting
        an independent measurement of ``sigma``), over-confident wherever the errors are correlated in time.
    correlated_diodes : bool
        With ``"correlated"``: each grasp's diode set (so its contact points, the GOBB margins and the features'
        uncertainties) gets the same sandwich as the final pose (True, default). Its cost grows with the number of
        grasps times the recording's length — about a third more estimator time at 120 s and 480 Hz, more on long
        recordings (docs/results.md); False gives the diode sets the white model's marginals and keeps the
        final pose's sandwich.
    errors : ErrorModel or None
        The errors' model for ``"correlated"``; None (default): measured from the recording being solved (the
        gloves' back-of-hand diodes or the grasps' rigid diodes for the diodes' error, the handovers for the
        wobble; ``_graph_errors``), recorded in the model's ``meta["error_model"]``.
    object_markers : bool
        Where the recording has markers fixed on the object (``Recording.object_markers``), their sightings join
        the solve (True, default): one more rigid point set, seen in every held frame, robustly weighted and
        gated as the diodes are. False leaves them out (to score the model against them).
    object_marker_sigma : float or None
        Standard deviation of an object marker's sighting per axis [m]; None (default): ``sigma`` (the same
        capture system sees diodes and markers).
    weights : {"auto", "series", "white"}
        How the solve weighs a point's sightings against each other. ``"series"``: by the generalised least
        squares of the point's position from its time series under the diodes' error (told in ``errors``, else
        measured from the recording as for the covariance): a series' ends and the edges of its gaps weigh more,
        its frames in between less where the slowly varying error dominates, so that the solve stops counting the
        same slow error once per frame (``_graph_errors.series_weights``; a sample inside a long series keeps the
        white model's weight). ``"white"``: every sighting alike, an independent measurement of ``sigma``.
        ``"auto"`` (default): ``"series"`` with the ``"correlated"`` covariance (the sandwich gives the weighted
        solve's covariance under the error model) and rigid grasps; ``"white"`` with the ``"white"`` covariance (the
        inverse information is the covariance only of a solve that weighs its sightings as the white model does)
        and with ``DriftParams.enabled`` (the drift knots take up the slowly varying errors themselves; with the
        series weights on top the paper campaign's errors grew, docs/results.md).
    """

    sigma: float = 0.5e-3
    robust_k: float | None = 3.0
    outlier_gate: float | None = 8.0
    covariance: CovarianceModel = "correlated"
    correlated_diodes: bool = True
    errors: ErrorModel | None = None
    object_markers: bool = True
    object_marker_sigma: float | None = None
    weights: SightingWeights = "auto"

    def __post_init__(self) -> None:
        _positive("NoiseParams", "sigma", self.sigma)
        if self.weights not in ("auto", "series", "white"):
            raise EstimationError(f"NoiseParams.weights must be 'auto', 'series' or 'white', got {self.weights!r}")
        if self.robust_k is not None:
            _positive("NoiseParams", "robust_k", self.robust_k)
        if self.outlier_gate is not None:
            _positive("NoiseParams", "outlier_gate", self.outlier_gate)
        if self.covariance not in ("correlated", "white"):
            raise EstimationError(f"NoiseParams.covariance must be 'correlated' or 'white', got {self.covariance!r}")
        if not isinstance(self.correlated_diodes, bool):
            raise EstimationError(f"NoiseParams.correlated_diodes must be True or False, got {self.correlated_diodes!r}")
        if isinstance(self.errors, dict):
            object.__setattr__(self, "errors", ErrorModel(**self.errors))
        if self.errors is not None and not isinstance(self.errors, ErrorModel):
            raise EstimationError(f"NoiseParams.errors must be an ErrorModel or None, got {self.errors!r}")
        if not isinstance(self.object_markers, (bool, np.bool_)):
            raise EstimationError(f"NoiseParams.object_markers must be True or False, got {self.object_markers!r}")
        if self.object_marker_sigma is not None:
            _positive("NoiseParams", "object_marker_sigma", self.object_marker_sigma)

    @property
    def marker_sigma(self) -> float:
        """The object markers' sighting noise [m]: ``object_marker_sigma``, else ``sigma``."""
        return float(self.sigma if self.object_marker_sigma is None else self.object_marker_sigma)


@dataclasses.dataclass(frozen=True)
class MotionParams:
    """The constant-velocity (white-noise-on-acceleration) motion prior.

    Attributes
    ----------
    accel_psd : (2,) floats
        ``Qc``: power spectral densities of the white-noise angular acceleration [rad²/s³] and linear
        acceleration [m²/s³] (GTSAM order: rotation, then translation). Larger is weaker.
    origin : {"smoothest", "diodes"}
        The point of the object whose motion the prior is on (the object frame's origin; the prior is on body
        twists, whose translational part depends on that point through the lever arm ``omega x r``). The solve
        puts the origin there when ``SolverParams.centre`` is set, and the model is mapped back to the object
        frame of the contract (the world at the first held frame) afterwards. ``"smoothest"`` (default): the
        point whose motion along the initial trajectory the prior finds smoothest, a least-squares problem in
        three unknowns (:func:`~dualgrasp_fg.estimate.graph.prior_origin`). ``"diodes"``: the centroid of both
        hands' rigid diodes seen in the first held frame, wherever that lies on or off the object (the live
        estimator's; on long recordings the solve then bends the first frames away from their sightings to move
        the origin, docs/limits.md *Convergence*).
    """

    accel_psd: tuple[float, float] = (400.0, 20.0)
    origin: str = "smoothest"

    def __post_init__(self) -> None:
        if self.origin not in ("smoothest", "diodes"):
            raise EstimationError(f"MotionParams.origin must be 'smoothest' or 'diodes', got {self.origin!r}")
        if len(self.accel_psd) != 2:
            raise EstimationError(f"MotionParams.accel_psd must be (rotation, translation), got {self.accel_psd!r}")
        for v in self.accel_psd:
            _positive("MotionParams", "accel_psd", v)
        object.__setattr__(self, "accel_psd", tuple(float(v) for v in self.accel_psd))


@dataclasses.dataclass(frozen=True)
class DriftParams:
    """The hand's slow drift inside a grasp (Section III-B): a wobble about the grasp's squeeze axis on knots.

    Attributes
    ----------
    enabled : bool
        Model the drift; False (default): each grasp's diode set is rigid (the paper's assumption A2). Off by
        default because the knots also fit the slowly varying (time-correlated) mocap error, which the white
        sighting model over-counts, and carry it through the handovers; it also doubles the solve time. Turn it
        on where the hands visibly wobble and the mocap error is close to white.
    interval : float
        Seconds between drift knots.
    model : {"ou", "brownian"}
        The drift's prior between knots. ``"ou"`` (default): a bounded, mean-reverting wobble about the grasp's
        start configuration (a firm grip has an elastic equilibrium), the Ornstein-Uhlenbeck process sampled at
        the knots, AR(1): ``theta_{k+1} = a theta_k + w``, ``a = exp(-dt / tau)``,
        ``var(w) = amplitude² (1 - a²)``, ``theta_0 = 0``. ``"brownian"``: the random walk
        ``theta_{k+1} - theta_k ~ N(0, rate² dt)``.
    amplitude : float
        Stationary standard deviation of the OU drift angle [rad]. Default 0.0076: 0.8 mm at the back of the
        hand over a lever of 0.105 m (the simulator's default ``hand_drift``).
    tau : float
        Time constant of the OU drift [s] (the simulator's default ``hand_drift_tau``).
    rate : float
        Random-walk intensity of the drift angle [rad/√s] (``model="brownian"``): 0.8 mm/√s at the back of the
        hand over a lever of 0.105 m.
    """

    enabled: bool = False
    interval: float = 0.25
    model: DriftModel = "ou"
    amplitude: float = 0.0076
    tau: float = 0.5
    rate: float = 0.0076

    def __post_init__(self) -> None:
        for name in ("rate", "amplitude", "tau"):
            _positive("DriftParams", name, getattr(self, name))
        if self.model not in ("ou", "brownian"):
            raise EstimationError(f"DriftParams.model must be 'ou' or 'brownian', got {self.model!r}")
        _positive("DriftParams", "interval", self.interval)

    @property
    def sigma(self) -> float:
        """The prior's scale: ``amplitude`` [rad] for ``"ou"``, ``rate`` [rad/√s] for ``"brownian"``."""
        return float(self.amplitude if self.model == "ou" else self.rate)


@dataclasses.dataclass(frozen=True)
class SolverParams:
    """The Gauss-Newton solve and what it computes.

    Attributes
    ----------
    max_iterations : int
        Gauss-Newton iterations at most per phase (before the outlier gate: at most ``gate_after``; after it).
        A well-linked recording converges in a few; a handover the motion prior alone bridges can take tens,
        hence the default of 100. Stopping short is reported as a :class:`GraphWarning` and
        ``solver.converged = False``.
    rel_tol : float
        Convergence: relative decrease of the cost below this (the one the Gauss-Newton model predicts for the
        next step, or the one an accepted full step achieved when that was at least a quarter of its prediction:
        :func:`~dualgrasp_fg.estimate.graph.step_converged`).
    gate_tol : float
        The outlier gate is applied once the relative decrease is below this (a loose first convergence: the
        residuals are then within a fraction of a sigma of their final values); the solve then continues to
        ``rel_tol`` without the rejected sightings.
    gate_after : int
        ... or after at most this many Gauss-Newton iterations, whichever comes first (the first steps carry the
        poses to within a fraction of the gate of their final values; outliers are tens of sigmas off).
    max_piece : int
        Longest run of frames eliminated as one banded block (a separator pair is put every ``max_piece``).
    min_sightings : int
        A diode of a grasp becomes a variable when it is seen at least this often during the grasp.
    frame_covariances : bool
        Compute the covariance of every frame's pose; otherwise only the final pose's. With the correlated
        covariance it is the sandwich at separators at least every 0.25 s and interpolated between them, about five
        times the covariance step's time.
    stretch_newton : float or None
        Seconds: stretches at least this long in which no holding hand shows three diodes (the motion prior alone
        carries the rotation about the diodes seen) are solved alone by Newton's method after every Gauss-Newton
        step once the solve is near its solution (:mod:`._graph_stretch`), where Gauss-Newton alone converges
        only linearly (docs/results.md, "Speed and memory"). None (the default): not; the pass is opt-in: it lowers the
        cost, but has not been shown to save iterations on the 600 s speed trial.
    centre : bool
        Solve in a world shifted to the object (its origin at ``MotionParams.origin``) and map the result back,
        so that the model does not depend on where the mocap origin is (the motion prior is on body twists,
        whose translational part depends on the frame origin). False solves in the recording's world as it is.
    """

    max_iterations: int = 100
    rel_tol: float = 1e-6
    gate_tol: float = 1e-4
    gate_after: int = 2
    max_piece: int = 480
    min_sightings: int = 3
    frame_covariances: bool = False
    stretch_newton: float | None = None
    centre: bool = True

    def __post_init__(self) -> None:
        _at_least("SolverParams", "min_sightings", self.min_sightings, 1)
        _at_least("SolverParams", "max_piece", self.max_piece, 4)
        _at_least("SolverParams", "max_iterations", self.max_iterations, 1)
        _positive("SolverParams", "rel_tol", self.rel_tol)
        _positive("SolverParams", "gate_tol", self.gate_tol)
        _at_least("SolverParams", "gate_after", self.gate_after, 1)
        if self.stretch_newton is not None:
            _positive("SolverParams", "stretch_newton", self.stretch_newton)


@dataclasses.dataclass(frozen=True)
class HandoverParams:
    """What the graph does where only the motion prior carries the object frame.

    Attributes
    ----------
    max_bridge : float
        Warn (:class:`GraphWarning`) when the motion prior alone carries the pose for longer than this [s].
    min_spread : float
        Metres: diodes spread less than this across the line that fits them best do not fix the rotation about
        it (:func:`~dualgrasp_fg.estimate.graph.pinned_frames`); stretches without such a set longer than
        ``max_bridge`` are warned about.
    max_handover_gap : float
        Seconds. A *weak handover* is one in which no frame shows three rigid diodes of both hands, so that only
        the motion prior ties the new grasp's diode set to the object frame, across the time between the last
        frame the old hand pins and the first the new hand shows
        (:func:`~dualgrasp_fg.estimate.graph.weak_handovers`). Across a few tenths of a second the prior lets the
        object turn tens of degrees at almost no cost while its linearised covariance claims a few. Up to this
        gap the prior bridges it, with a warning; beyond it, ``on_weak_handover`` decides.
    on_weak_handover : {"error", "longest", "bridge"}
        ``"error"`` (default) raises an EstimationError naming the handover; ``"longest"`` solves the longest run
        of grasps linked by sound handovers, cut at its ends where the hand there stops showing three diodes,
        and warns which grasps were left out; ``"bridge"`` lets the prior bridge it anyway, with a warning.
    """

    max_bridge: float = 0.5
    min_spread: float = 5e-3
    max_handover_gap: float = 0.1
    on_weak_handover: WeakHandoverPolicy = "error"

    def __post_init__(self) -> None:
        _positive("HandoverParams", "max_bridge", self.max_bridge)
        _non_negative("HandoverParams", "min_spread", self.min_spread, "metres")
        _non_negative("HandoverParams", "max_handover_gap", self.max_handover_gap, "seconds")
        if self.on_weak_handover not in ("error", "longest", "bridge"):
            raise EstimationError("HandoverParams.on_weak_handover must be 'error', 'longest' or 'bridge', got "
                                  f"{self.on_weak_handover!r}")


@dataclasses.dataclass(frozen=True)
class ContactUncertainty:
    """The contact rule's own error (:func:`dualgrasp_fg.calibration.contact_model_covariance`), added to the
    contact covariances propagated from the diode sets.

    Attributes
    ----------
    direction_std : float
        Angular uncertainty [rad] of the paper's pad direction (with ``direction="surface"``: where no surface
        fit takes a contact; a fitted direction carries the fit's own).
    direction : {"surface", "paper"}
        Where the pad direction comes from: the object's surface as every grasp's nails sample it
        (:mod:`dualgrasp_fg.contact_surface`; the default), or the paper's rule from the grasp's own geometry
        (:func:`dualgrasp_fg.calibration.offset_directions`, what the SVD baseline and the live estimator use).
        Noise-free, the surface gives a contact RMSE below 0.15 mm on six objects where the paper's rule gives
        2-5 mm; on the default noise profile it lowers the median contact RMSE on five objects of six and its
        contact covariances are nearer honest (docs/results.md, *Contact points*).
    offset_std : float, [2, 5] nested sequences or None
        Offset uncertainty [m]: one value, or one per finger (hand x thumb..little; ``pipeline.reconstruct``
        passes the calibration session's own), or None: the rule of
        :func:`dualgrasp_fg.estimate._common.offset_std` (the default offsets' uncertainty when the offsets are
        the defaults, that of calibrated offsets otherwise). Stored as nested tuples (hashable, JSON-ready).
    rule_error : {"fixed", "geometry", "calibrated"} or None
        The error model of the contacts where the paper's rule stands
        (:func:`dualgrasp_fg.calibration.rule_direction_moments`): ``"fixed"``, ``direction_std`` everywhere (the
        first-order model); ``"geometry"``, that angle with its pull along the pad (a Rayleigh angle's second
        moment), except where the rule cannot tell the direction (no thumb nail and the fingers' nails in a row: the pad faces somewhere across the row, and the rule's direction
        runs along it, :func:`~dualgrasp_fg.calibration.rule_across_row`); ``"calibrated"``, as ``"geometry"``
        with the rule's error moments measured on the recording where a surface fit takes a contact
        (:func:`dualgrasp_fg.contact_surface.rule_error_from_comparisons`; with ``direction="paper"`` this runs
        the surface fit, 1-5 s CPU per 10 grasps, for the comparisons only). None (default): ``"calibrated"``
        with ``direction="surface"``, ``"geometry"`` with ``"paper"``. The live estimator has no surface fit of
        the whole recording: it takes the paper's rule whatever ``direction`` says, ``"geometry"`` for
        ``"calibrated"`` (and for None), ``"fixed"`` when told.
    """

    direction_std: float = CONTACT_DIRECTION_STD
    offset_std: float | tuple | None = None
    direction: str = "surface"
    rule_error: str | None = None

    def __post_init__(self) -> None:
        _non_negative("ContactUncertainty", "direction_std", self.direction_std, "radians")
        if self.rule_error is not None and self.rule_error not in RULE_ERRORS:
            raise EstimationError(f"ContactUncertainty.rule_error must be None or one of {', '.join(RULE_ERRORS)}, "
                                  f"got {self.rule_error!r}")
        if self.direction not in DIRECTIONS:
            raise EstimationError(f"ContactUncertainty.direction must be one of {', '.join(DIRECTIONS)}, got "
                                  f"{self.direction!r}")
        if self.offset_std is None:
            return
        try:
            a = np.broadcast_to(np.asarray(self.offset_std, float), (2, 5))
        except (TypeError, ValueError):
            raise EstimationError("ContactUncertainty.offset_std must be one number or [2, 5] (hand x finger) "
                                  f"metres, got {self.offset_std!r}") from None
        if not np.all(np.isfinite(a) & (a >= 0)):
            raise EstimationError(f"ContactUncertainty.offset_std must be finite and >= 0 metres, got {self.offset_std!r}")
        if isinstance(self.offset_std, (list, np.ndarray)):
            object.__setattr__(self, "offset_std", tuple(tuple(float(x) for x in row) for row in np.asarray(a)))


#: the flat names of :meth:`GraphParams.with_`: name -> (group, field)
FLAT_NAMES: dict[str, tuple[str, str]] = {
    "sigma": ("noise", "sigma"), "robust_k": ("noise", "robust_k"), "outlier_gate": ("noise", "outlier_gate"),
    "covariance": ("noise", "covariance"), "correlated_diodes": ("noise", "correlated_diodes"),
    "errors": ("noise", "errors"), "weights": ("noise", "weights"),
    "object_markers": ("noise", "object_markers"), "object_marker_sigma": ("noise", "object_marker_sigma"),
    "accel_psd": ("motion", "accel_psd"), "origin": ("motion", "origin"),
    "drift": ("drift", "enabled"), "drift_interval": ("drift", "interval"), "drift_model": ("drift", "model"),
    "drift_amplitude": ("drift", "amplitude"), "drift_tau": ("drift", "tau"), "drift_rate": ("drift", "rate"),
    **{k: ("solver", k) for k in ("max_iterations", "rel_tol", "gate_tol", "gate_after", "max_piece",
                                  "min_sightings", "frame_covariances", "stretch_newton", "centre")},
    **{k: ("handover", k) for k in ("max_bridge", "min_spread", "max_handover_gap", "on_weak_handover")},
    "contact_direction_std": ("contacts", "direction_std"),
    "contact_direction": ("contacts", "direction"), "offset_std": ("contacts", "offset_std"),
    "contact_rule_error": ("contacts", "rule_error"),
}


@dataclasses.dataclass(frozen=True)
class GraphParams:
    """Parameters of the graph estimator, in groups (SI units; each group documents its fields).

    Attributes
    ----------
    noise : NoiseParams
        The sightings' noise: ``sigma`` [m], the Huber ``robust_k`` and the ``outlier_gate`` [sigmas].
    motion : MotionParams
        The constant-velocity prior's ``accel_psd`` [rad²/s³, m²/s³] and the point of the object it is on
        (``origin``).
    drift : DriftParams
        The hand's drift inside a grasp (off by default).
    solver : SolverParams
        Iterations, tolerances, the outlier gate's timing, the banded pieces, what is computed.
    handover : HandoverParams
        Warnings and the policy where only the motion prior carries the object frame.
    contacts : ContactUncertainty
        The contact rule's own error.
    gauge_sigma : float
        Standard deviation of the gauge prior in ``build_gtsam_graph`` [rad and m] (the batch solve fixes the
        gauge exactly).

    ``dataclasses.replace(params, noise=NoiseParams(sigma=1e-3))`` changes a group; :meth:`with_` changes fields
    by their flat names (:data:`FLAT_NAMES`, e.g. ``sigma``, ``drift``, ``on_weak_handover``).
    """

    noise: NoiseParams = dataclasses.field(default_factory=NoiseParams)
    motion: MotionParams = dataclasses.field(default_factory=MotionParams)
    drift: DriftParams = dataclasses.field(default_factory=DriftParams)
    solver: SolverParams = dataclasses.field(default_factory=SolverParams)
    handover: HandoverParams = dataclasses.field(default_factory=HandoverParams)
    contacts: ContactUncertainty = dataclasses.field(default_factory=ContactUncertainty)
    gauge_sigma: float = 1e-9

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            want = f.default_factory if f.default_factory is not dataclasses.MISSING else None
            if isinstance(want, type) and not isinstance(v, want):
                raise EstimationError(f"GraphParams.{f.name} must be a {want.__name__}, got {v!r} (the fields are "
                                      "grouped: e.g. GraphParams(noise=NoiseParams(sigma=4e-4)), or "
                                      "GraphParams().with_(sigma=4e-4))")
        _positive("GraphParams", "gauge_sigma", self.gauge_sigma)

    def with_(self, **changes: Any) -> "GraphParams":
        """A copy with fields changed by their flat names (:data:`FLAT_NAMES`; ``gauge_sigma`` and the group
        names themselves too): ``GraphParams().with_(sigma=4e-4, drift=True)``."""
        groups: dict[str, dict[str, Any]] = {}
        top: dict[str, Any] = {}
        for name, v in changes.items():
            if name in FLAT_NAMES:
                g, f = FLAT_NAMES[name]
                groups.setdefault(g, {})[f] = v
            elif name in {f.name for f in dataclasses.fields(self)}:
                top[name] = v
            else:
                raise EstimationError(f"GraphParams has no parameter {name!r}; the flat names are "
                                      f"{', '.join(sorted(FLAT_NAMES))}")
        for g, fields in groups.items():
            top[g] = dataclasses.replace(top.get(g, getattr(self, g)), **fields)
        return dataclasses.replace(self, **top)
