"""The parameters of the feature extraction (:func:`~dualgrasp_fg.features.extract_features`)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import FeatureError

__all__ = ["FeatureParams"]

#: Below this a singular value, a norm or a spread is taken as zero (metres or unitless).
_EPS = 1e-9
#: sqrt of the 95 % quantile of chi-square with 3 degrees of freedom: a point's 95 % confidence ellipsoid
_CHI3_95 = 2.7954834829151074


@dataclasses.dataclass(frozen=True)
class FeatureParams:
    """Parameters of :func:`extract_features` (:mod:`dualgrasp_fg.features` for what each step does).

    Attributes
    ----------
    angle_threshold_deg : float
        Step 1 of eq. 12: largest angle (degrees) between two grasp directions, ``arccos |cos|``, that links
        them. The paper's 20°.
    distance_threshold_m : float
        Step 2: largest distance (metres) between two grasp centers that links them. The paper's 80 mm.
    colocation_m : float
        Beyond the paper: two grasps whose centers are at most this far apart (metres) are also linked in
        step 1, whatever their directions — they hold the same place of the object, and their different
        directions say how that place can be held (a sphere: any way), not that it is another part.
        0 gives the paper's step 1 exactly. Default 20 mm, under the hand's finger spacing.
    merge_slabs : bool
        Beyond the paper (:mod:`~dualgrasp_fg.features.bodies`, the plate rule): after eq. 12, join the bodies
        (and the fully observed grasps eq. 12 left alone) that pinch one plate — every grasp squeezing along
        one axis within ``angle_threshold_deg``, every grasp within ``slab_tolerance_m`` of two planes
        perpendicular to it (thumb on one, fingers on the other), and contact points of the two within
        ``distance_threshold_m`` of each other. Default True; False gives eq. 12's bodies.
    slab_tolerance_m : float
        Step 3a: the largest distance (metres) of a grasp's thumb, or of its fingers' mean, from its plane.
        Default 5 mm: a few times the error of a contact point across a flat face, and under half the 12 mm
        by which the faces of a 40 mm handle and of a 64 mm core squeezed along one axis differ (module
        docstring, step 3a).
    min_body_size : int
        Fewest grasps in a body; smaller groups are unclustered. 2 by default (a body of one grasp is a
        grasp no other resembles: the paper's unclustered triangles).
    axis_min_spread_m : float
        Below this RMS spread of a body's grasp centers along their PC1 (metres; default 5 mm, about the
        scatter of one grasp's center), the centers are taken as coincident and the body axis comes from
        the grasp directions instead.
    axis_max_roundness : float
        Above this ratio of the centers' second to first principal spread (default 0.5), the centers are not
        elongated — their PC1 is an accident of the scatter — and the body axis comes from the grasp
        directions instead.
    axis_source : {"combined", "centers", "directions"}
        How the body's first principal vector ``v1`` is estimated (:func:`~dualgrasp_fg.features.gobb.body_axis`):
        ``"centers"`` the paper's PC1 of the grasp centers (with the fall-backs above), ``"directions"`` the
        principal axis of the grasp directions, ``"combined"`` (default, beyond the paper) their
        inverse-variance weighted mean.
    contact_correlation : float
        ``rho`` in [0, 1]: the correlation assumed between the errors of the contact points of one grasp
        (the model carries no cross-covariances). 0: independent; 1: one common error.
    margin_sigma : float
        A GOBB bounds every contact point's ``margin_sigma``-sigma ellipsoid (where the model gives its
        covariance), so that it bounds the *true* contact points too, not only the estimated ones. Default
        ``sqrt(chi2_3(0.95))`` = 2.80, the 95 % region in 3-D. 0 gives the paper's tight box.
    margin_m : float
        A fixed extra margin (metres) on every face (e.g. for a model without covariances). Default 0.
    n_samples : int
        Monte Carlo draws for ``GOBB.extents_std``; 0 turns the sampling off (``extents_std`` None).
    seed : int
        Seed of the Generator used for the draws (same seed, same numbers).
    assign_partial : bool
        Beyond the paper (:mod:`~dualgrasp_fg.features.partial`): a second pass that gives the grasps eq. 12 could not
        cluster because they lack a thumb contact or a second thumb–finger pair ("partial" grasps) the body
        of the fully observed grasp they match. Default True; False gives the paper's clustering, in which
        such grasps are unclustered.
    assign_proximity_m : float
        For a partial grasp that has no direction at all (one thumb–finger pair, or a single contact point), or
        whose direction matched no fully observed grasp: the largest distance (metres) from one of its contact
        points to a contact point of a body for it to join that body — touching the same place of the part.
        Default 20 mm, under the finger spacing (the
        scale of ``colocation_m``); 0 leaves such grasps unclustered.
    hand_model : bool
        Beyond the paper (:mod:`~dualgrasp_fg.features.partial`, the hand model; only with ``assign_partial``): a
        grasp with no direction (no contact point, or one thumb–finger pair) is matched by the direction and
        center that the hand's
        back diodes (BACK1–3) predict, learned from the same hand's fully observed grasps in the model —
        when they show that relation to be stable (the three limits below). Default True.
    hand_model_min_grasps : int
        Fewest fully observed grasps of a hand (with BACK1–3 seen) to learn it from. Default 3.
    hand_model_max_deg, hand_model_max_m : float
        The hand model is used only when its grasps' directions lie within this RMS angle (degrees; default
        10°, half of eq. 12's 20°) of their mean in the hand's back frame, and their centers within this RMS
        distance (metres; default 20 mm, a quarter of eq. 12's 80 mm) of their mean.
    """

    angle_threshold_deg: float = 20.0
    distance_threshold_m: float = 0.080
    colocation_m: float = 0.020
    merge_slabs: bool = True
    slab_tolerance_m: float = 0.005
    min_body_size: int = 2
    axis_min_spread_m: float = 0.005
    axis_max_roundness: float = 0.5
    axis_source: str = "combined"
    contact_correlation: float = 0.0
    margin_sigma: float = _CHI3_95
    margin_m: float = 0.0
    n_samples: int = 256
    seed: int = 0
    assign_partial: bool = True
    assign_proximity_m: float = 0.020
    hand_model: bool = True
    hand_model_min_grasps: int = 3
    hand_model_max_deg: float = 10.0
    hand_model_max_m: float = 0.020

    def __post_init__(self) -> None:
        checks = [
            (0.0 <= self.angle_threshold_deg <= 90.0, "angle_threshold_deg must be in [0, 90] degrees"),
            (self.distance_threshold_m >= 0.0, "distance_threshold_m must be >= 0 metres"),
            (self.colocation_m >= 0.0, "colocation_m must be >= 0 metres"),
            (isinstance(self.merge_slabs, (bool, np.bool_)), "merge_slabs must be True or False"),
            (self.slab_tolerance_m >= 0.0, "slab_tolerance_m must be >= 0 metres"),
            (int(self.min_body_size) == self.min_body_size and self.min_body_size >= 1, "min_body_size must be an integer >= 1"),
            (self.axis_min_spread_m >= 0.0, "axis_min_spread_m must be >= 0 metres"),
            (0.0 < self.axis_max_roundness <= 1.0, "axis_max_roundness must be in (0, 1]"),
            (self.axis_source in ("combined", "centers", "directions"),
             "axis_source must be 'combined', 'centers' or 'directions'"),
            (0.0 <= self.contact_correlation <= 1.0, "contact_correlation must be in [0, 1]"),
            (self.margin_sigma >= 0.0 and self.margin_m >= 0.0, "margin_sigma and margin_m must be >= 0"),
            (int(self.n_samples) == self.n_samples and self.n_samples >= 0, "n_samples must be an integer >= 0"),
            (isinstance(self.assign_partial, (bool, np.bool_)), "assign_partial must be True or False"),
            (self.assign_proximity_m >= 0.0, "assign_proximity_m must be >= 0 metres"),
            (isinstance(self.hand_model, (bool, np.bool_)), "hand_model must be True or False"),
            (int(self.hand_model_min_grasps) == self.hand_model_min_grasps and self.hand_model_min_grasps >= 2,
             "hand_model_min_grasps must be an integer >= 2"),
            (0.0 <= self.hand_model_max_deg <= 90.0 and self.hand_model_max_m >= 0.0,
             "hand_model_max_deg must be in [0, 90] degrees and hand_model_max_m >= 0 metres"),
        ]
        for ok, msg in checks:
            if not (ok is True or ok == True):  # noqa: E712  (numpy bools)
                raise FeatureError(f"FeatureParams: {msg}; got {self!r}")
        if not all(math.isfinite(float(v)) for v in (self.angle_threshold_deg, self.distance_threshold_m, self.colocation_m,
                                                       self.slab_tolerance_m,
                                                       self.axis_min_spread_m, self.contact_correlation,
                                                       self.margin_sigma, self.margin_m,
                                                       self.assign_proximity_m, self.hand_model_max_deg,
                                                       self.hand_model_max_m)):
            raise FeatureError(f"FeatureParams: thresholds must be finite numbers; got {self!r}")
        for k in ("merge_slabs", "assign_partial", "hand_model"):  # numpy bools as Python bools (JSON in meta)
            object.__setattr__(self, k, bool(getattr(self, k)))
