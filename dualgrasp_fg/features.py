"""Grasp-related features (paper, Section IV): grasp directions and centers, bodies, approach vectors, GOBBs.

:func:`extract_features` reads an :class:`~dualgrasp_fg.model.ObjectModel` — from any estimator, ``svd`` or
``graph`` — and returns a new model with every grasp's features and the model's bodies filled. Everything is
in the model's object frame (metres). It uses only the model's contact points ``contacts``, their
covariances ``contact_cov`` (where given), and the hand configuration ``diodes_object`` (rows BACK1, BACK2 and
WRIST, with ``diodes_cov`` where given), so it works unchanged on either estimator's output.

The steps, and the exact reading of the paper this module implements:

1. **Grasp direction and center** (eqs. 10–11), for every grasp whose atom contains the thumb (with a finite
   contact point): the middle points ``m_j = (f'_thumb + f'_j) / 2`` between the thumb's and every other
   contacting finger's *contact* point (after calibration), ``c = mean(m_j)``, and ``D`` = the first
   principal component of the ``m_j``. ``D`` needs two middle points; with one (the others unseen), the
   grasp has a center but no direction. ``D`` is a unit vector with its sign fixed so that it points from
   the thumb–index side towards the little-finger side (``D · (m_last - m_first) >= 0``, fingers in
   :data:`~dualgrasp_fg.layout.FINGERS` order); eq. 12 ignores the sign.
2. **Center covariance** (``center_cov``): ``c`` is linear in the contact points,
   ``c = f'_thumb / 2 + sum_j f'_j / (2 (r - 1))``, so the *linearised* propagation
   ``Cov(c) = sum_kl w_k w_l C_kl`` is exact. The model gives one 3x3 covariance per contact point and no
   cross-covariances; :attr:`FeatureParams.contact_correlation` (``rho``) models them as
   ``C_kl = rho * S_k S_l`` (``S`` the symmetric square root of ``C``): ``rho = 0`` (default) takes the
   contacts of a grasp as independent, ``rho = 1`` as sharing one error (a pose error common to the hand),
   which is the upper bound. ``center_cov`` is None when any contact used lacks a finite covariance.
3. **Bodies** (eq. 12, Section IV-A), an unsupervised two-step nearest-neighbour clustering read as
   *single linkage*: step 1 links two grasps when the angle between their directions,
   ``arccos |D_a · D_b|``, is at most :attr:`~FeatureParams.angle_threshold_deg` (20°), and takes the
   connected components (beyond the paper, grasps whose centers lie within
   :attr:`~FeatureParams.colocation_m` (20 mm) of each other are linked in step 1 too, whatever their
   directions: on a sphere a grasp's direction is arbitrary, and without this an orange falls apart into
   unclustered grasps; 0 restores the paper's step 1); step 2 splits each step-1 component into the
   connected components of the graph that links two of its grasps when their centers are at most
   :attr:`~FeatureParams.distance_threshold_m` (80 mm) apart. A component with at least :attr:`~FeatureParams.min_body_size` (2) grasps is a body; the
   rest, and the grasps without a direction, are *unclustered* (``body=None``; the triangles of Fig. 8).
   Bodies are numbered 0, 1, ... in the order of their first grasp.

   3a. **Plates** (beyond the paper, :attr:`~FeatureParams.merge_slabs`, default on; off gives eq. 12's bodies
   exactly). A plate pinched across its thickness from outside its edges — the simulated book, 230 x 160 x 30 mm,
   thumb on one cover and fingers on the other — gives each grasp the direction of the edge it holds (eq. 10: the
   finger row), so the grasps of two perpendicular edges fail step 1 and those of opposite edges, 150–190 mm
   apart, fail step 2: eq. 12 makes a body per edge (3–4 on the simulated book). What the grasps of one plate
   share is how they squeeze it. A grasp's *squeeze axis* (:func:`squeeze_axis`) is the perpendicular from its
   thumb to the line of its finger row (the thumb presses between index and middle finger, so the line from the
   thumb to the fingers' mean leans along the row: 6–36° off the book's normal on the simulated graph models, the
   perpendicular 0.2–3.2°; seeds 0–9, 80 grasps). :func:`merge_slab_bodies` joins two *groups* — eq. 12 bodies, or
   fully observed grasps eq. 12 left alone — when (1) every grasp's squeeze axis lies within
   :attr:`~FeatureParams.angle_threshold_deg` (20°) of the normal of the two parallel planes fitted to their
   contact points (:func:`slab_fit`: total least squares, each grasp's thumb on one plane and its fingers on the
   other); (2) every grasp's thumb, and the mean of its fingers, lie within
   :attr:`~FeatureParams.slab_tolerance_m` (5 mm) of their plane; (3) a contact point of one lies within
   :attr:`~FeatureParams.distance_threshold_m` (80 mm) of a contact point of the other. Single linkage under (3),
   the pair with the nearest contact points first, each joined group tested anew as a whole, so every body the
   rule makes passes (1) and (2) as a whole.

   Why these. (1) and (2) are what a plate is to a pinching hand; the grasps of a cylinder held from all round
   squeeze along axes spread around its own axis, and a sphere's anyway, so (1) fails there. (2) is per grasp because the contact
   points of a grasp share most of their error (the object's and the hand's pose over the grasp): on the graph
   models of the simulated book the contact covariances give 0.4–2.5 mm (median 0.8) along the covers' normal,
   while a whole grasp's mid-plane sits a median 1.0 mm, at worst 6.6 mm, off the book's (svd models: median 2.3
   mm, 90th percentile 7.7 mm). 5 mm is a few times the former, and under half of what separates the faces of a 40
   mm handle and a 64 mm core squeezed along one axis (12 mm: any fit of the two leaves one group's faces at least
   6 mm off). (3) takes contact points, not centers: on a plate a grasp's center lies 20–35 mm in from the edge
   while its finger row spans ~60 mm along it, so grasps of adjacent edges touch the cover near the corner while
   their centers may be far apart (on the simulated book, graph models, seeds 0–9: nearest centers of adjacent
   edges' bodies 33–127 mm, nearest contact points 14–80 mm). Two plates on the same two planes with a gap between
   them — the telephone receiver's earpiece and mouthpiece, 60 mm boxes 120 mm apart pinched top to bottom — pass
   (1) and (2), but their contact points are 178–198 mm apart: they stay two bodies. The rule also joins, on a
   plate, grasps along one edge whose centers step 2 found more than 80 mm apart but whose touched regions are
   within 80 mm. It runs before 3b, so the partial grasps then join the bodies it made.

   Measured with ``benchmarks/bench_features.py --seeds 0 1 2 3 4 5 6 7 8 9`` (60 Hz, default profile; at
   75ce263, the book one true part): bodies per seed of the book, graph 1 on each of the eight seeds with a
   model (ARI 1; eq. 12 alone: 3–4 per seed), svd 2 1 1 2 1 2 3 2 1 2 (the svd models' whole-grasp offsets,
   median 2.3 mm and 90th percentile 7.7 mm, exceed (2) on those seeds); the drill, hammer, phone, bottle and
   orange as without the rule, but one svd phone model with two lone mouthpiece grasps joined. On models built
   from the true contacts with 1.5 mm noise (50 Hz, seeds 0–49) the drill, bottle and orange are unchanged, the
   rule only joined lone grasps of one part on the hammer (its head, a box pinched across: 10 seeds) and the
   phone (an end: 5 seeds), and the book was one body on 49. Limits: a plate whose touched regions are more
   than 80 mm apart on every path stays split (a synthetic book with two grasps per edge: one body on 93 of
   100 seeds; three per edge: 100); a thin plate pinched with the thumb off the finger row's perpendicular
   tilts the squeeze axis by atan(offset / thickness) and may fail (1); and contact geometry alone cannot tell
   a plate from a cylinder always held from the same side next to a box of about its thickness: a hammer
   whose 30 mm shaft is always pinched thumb on top, beside its 25 mm head pinched top to bottom, passes
   (1)–(3) (one body on 4 of 5 synthetic seeds, where eq. 12 keeps two; the simulator's hammer is held from
   all round its shaft and is unchanged); ``merge_slabs=False`` is the way out. ``meta["features_slabs"]``
   lists every body the rule made: its final id (``body``), the grasp ids of the groups it joined
   (``groups``), the planes' ``normal``, ``thickness_m``, and the largest residual and angle of (1)–(2)
   (``max_residual_m``, ``max_angle_deg``); its GOBBs lie in the plate (step 5).

   3b. **Partially observed grasps** (beyond the paper, :attr:`~FeatureParams.assign_partial`, default on;
   off gives the paper's step 3 exactly). A grasp whose thumb nail, or all but one of its finger nails,
   stayed hidden reaches the features with too few contact points for eqs. 10–11 and would be unclustered
   whatever its part. On the simulated default profile (five objects, seeds 0–4, 60 Hz; measured with
   ``benchmarks/bench_features.py --diagnose``) eq. 12 leaves 16 % of the graph models' grasps of the drill
   and the phone unclustered and 32–60 % of the svd models' grasps of the drill, hammer and phone; of
   all unclustered grasps, 17 of 20 (graph) and 74 of 86 (svd) lack the thumb's contact point (9 and 50),
   have a single thumb–finger pair (1 and 5) or no contact point at all (7 and 19). Eq. 10 still gives
   such a grasp's direction when the thumb is missing: the middle points differ only by the other fingers'
   differences, so ``D`` is the first principal component of the other fingers' contact points (:func:`partial_direction`; exact, reported in
   ``GraspEstimate.direction``). Its center (eq. 11) stays unknown (``center`` None, hence no approach vector
   and no GOBB of its own), and the mean of its fingers' contact points stands for it, half the grasp's
   thumb–fingers span away from where the center would be. :func:`assign_partial_grasps` then gives each
   partial grasp the body of the fully observed grasp that passes both of eq. 12's tests against it (20°,
   80 mm from that stand-in) and is nearest; failing that — or with no direction at all (one thumb–finger
   pair, a single contact) — the body that has a contact point within
   :attr:`~FeatureParams.assign_proximity_m` (20 mm, touching the same place) of one of its own. Partial
   grasps are leaves: they never link groups of fully observed grasps, nor make a body among themselves,
   so they cannot merge parts that eq. 12 keeps apart; a fully observed grasp that eq. 12 left alone makes
   a body with the partial grasps that match it. Their contact points join their body's (so the GOBBs
   bound them); the body axis uses the fully observed grasps. The partial grasps this pass placed are listed
   in ``meta["features_assigned"]``; ``meta["features_assignment"]`` gives the rule that placed each, and also
   lists (rule ``"anchor"``) the fully observed grasps that eq. 12 left alone and that now anchor a body.
   Measured with 3c (``benchmarks/bench_features.py --seeds 0 1 2 3 4 5 6 7 8 9``, 60 Hz, default profile,
   at commit 9a8c139), mean ``clustering_ari`` without -> with the pass: graph drill 0.64 -> 0.95, hammer
   0.90 -> 0.94, phone 0.75 -> 0.99; svd drill 0.34 -> 0.91, hammer 0.44 -> 0.88, phone 0.38 -> 0.88;
   of the 183 grasps it placed (six objects, both estimators), none went to a body of another part but 4 on
   the svd bottle, whose body and neck make one body anyway.

   3c. **The hand model** (beyond the paper, :attr:`~FeatureParams.hand_model`, default on with 3b): a
   grasp with no direction — no contact point at all (every nail hidden: 7 grasps of the 25 graph models
   above, 19 of the svd ones), or one thumb–finger pair — is matched (rule a of 3b) by the direction
   and the center that its back-of-hand diodes predict. In a precision grasp the hand holds the part in
   front of the palm with the finger row along the knuckles, so in the frame of BACK1–3
   (:func:`hand_frame`) the grasp direction and center change little from grasp to grasp; the relation is
   learned per hand from the same model's fully observed grasps (:func:`hand_models`; the mean center and
   the principal direction in that frame) and used only where those grasps show it (RMS scatter within
   :attr:`~FeatureParams.hand_model_max_deg`, 10°, and :attr:`~FeatureParams.hand_model_max_m`, 20 mm, from
   at least :attr:`~FeatureParams.hand_model_min_grasps`, 3). Measured on the graph models above (drill,
   hammer, phone, seeds 0–4, per hand): median scatter of the centers 5–15 mm, of the directions 1–5°. On
   real hands it may be larger — the check then turns the model off. A grasp placed this way has its body
   only: no direction, center, approach vector or GOBB of its own (a grasp with one thumb–finger pair keeps
   its eq. 11 center and so gets an approach vector and a GOBB).
4. **Approach vectors** (eq. 13): ``a_i = ((l_h1 + l_h2) / 2 + l_w) / 2`` from the hand configuration's
   BACK1, BACK2 and WRIST rows of ``diodes_object``, directed towards the grasp center ``c_i`` (unit
   vector). The wrist is not rigid with the hand (A2): the wrist row of ``diodes_object`` is, by the
   ObjectModel's convention, the *mean of the wrist diode over the grasp in the object frame*, and that is
   the ``l_w`` used here. A grasp whose BACK1, BACK2 or WRIST row is NaN (never seen) or that has no center
   gets no approach vector ("as long as proper diodes have been seen").
5. **GOBBs** (Section IV-C), for every grasp of a body that has an approach vector and a center: the box
   bounding *all* contact points of its body, with axes

   - ``v1``: the body's first principal vector (common to the body, ``Body.axis``). The paper takes the first
     principal component of the body's grasp centers. That is one estimate of the part's axis; the grasp
     directions ``D`` (eq. 10: the row of the fingers, which in a prismatic grasp lies along the part) are a
     second, independent one, and with few grasps the better: PC1 of two centers is only the line through
     them (89° off a drill handle on simulated seed 9, whose two grasps sit side by side), and with eight
     grasps on a drill core whose centers scatter ~5 mm across the axis against ~22 mm along it, PC1 is
     still 10.7° off (seed 2) while the principal axis of the eight directions is 0.8° off. Beyond the paper,
     :attr:`~FeatureParams.axis_source` ``"combined"`` (default) takes the inverse-variance weighted mean of
     the two estimates, each weighted by its own asymptotic angular variance computed from the data
     (:func:`_axis_and_se2`: the moment form of Anderson's formula for a principal eigenvector; the centers'
     estimate only from three grasps on, since two centers say nothing of their own scatter).
     Measured on truth-built models with 1.5 mm contact noise (drill, hammer, phone, bottle; seeds 0–5;
     bodies of >= 3 grasps): mean / max angle to the true part axis 1.5–1.8° / 3.6° combined, against
     1.5–4.5° / 14.3° for the paper's PC1 of centers. ``"centers"`` gives the paper's reading,
     ``"directions"`` the directions alone. Its sign is fixed so that its largest component is positive;
   - ``v2``: perpendicular to ``v1``, along the line from the body's axis — the line through the mean of the
     body's grasp centers along ``v1`` — to the approach origin ``a_i`` (``v2`` points towards ``a_i``);
   - ``v3 = v1 x v2``.

   A plate body (one step 3a made; beyond the paper) has its GOBBs in the plate: ``v1`` made perpendicular to
   the fitted normal (its grasp directions run along every edge, so the combined axis is some in-plane
   direction), and ``v2`` through the foot of ``a_i`` in the plate's mid-plane, so that ``v3`` is the normal.
   The paper's rule would tilt ``v2`` out of the covers towards the back of the hand above them: on the
   synthetic book the box axis nearest the normal was 9–44° off it and 62–159 mm long for a 30 mm book.

   The box is the tightest one in that frame (extents = max - min of the projections), so it contains
   every contact point of its body by construction; then, beyond the paper, it is widened to bound every
   contact point's confidence ellipsoid ``{x : (x - f)^T C^-1 (x - f) <= k^2}`` with ``k =``
   :attr:`~FeatureParams.margin_sigma` (default ``sqrt(chi2_3(0.95)) = 2.80``: the 95 % region of a 3-D
   Gaussian), where the model has that point's covariance ``C`` — face ``+-R_j`` at
   ``max_f (+-f.R_j + k sqrt(R_j C R_j))`` — and then by :attr:`~FeatureParams.margin_m` (0) on every face:
   the estimated points are only estimates, and a box meant as a pre-grasp hypothesis should bound the
   *true* contact region. Each true point lies inside its ellipsoid, hence inside the box, with probability
   >= 0.95 when ``C`` is right. (The first version padded each face by 2 sigma of the one point defining
   it: per face and per point a 2.3 % escape, which a small body — nine points, most of them on a face —
   shows as 8/9 contained, e.g. the simulated hammer's two-grasp head, seed 0.) ``margin_sigma=0`` gives
   the paper's box. A model without covariances (the ``svd`` estimator's) gets no widening but
   ``margin_m`` (0 by default), and ``meta["features_gobb_margin"]`` says so: such a model carries no
   statement of its own error, and none is invented here — its GOBBs bound its own contact points only,
   while its contact points are 5–10 mm from the true ones on the simulated default profile (graph: 2.5–9
   mm; ``contact_rmse_m``, drill/hammer/phone, seeds 0–4, 60 Hz). A user who knows the error of such an
   estimator (e.g. from a simulated campaign) can set ``margin_m`` to it.

   Degenerate cases: a body whose grasp centers coincide (RMS spread along their PC1 under
   :attr:`~FeatureParams.axis_min_spread_m`, 5 mm), including a one-grasp body (``min_body_size=1``), or
   whose centers are not elongated (second principal spread over
   :attr:`~FeatureParams.axis_max_roundness` (0.5) times the first — a short part grasped at one place,
   like a drill handle, where PC1 is an accident of the scatter), has no usable PC1 of centers; its axis is
   then the principal axis of its grasp directions (the dominant eigenvector of ``sum D D^T``, which for
   one grasp is its direction). Collinear centers are the best case, not a degenerate one: PC1 is their
   line. When ``a_i`` lies on the body's axis (no perpendicular through it),
   ``v2`` is the part of the approach direction perpendicular to ``v1``, and if that vanishes too, the
   coordinate axis least aligned with ``v1``, made perpendicular to it.
6. **GOBB extent uncertainty** (``GOBB.extents_std``): a *sampling* propagation (Monte Carlo,
   :attr:`~FeatureParams.n_samples` draws from a Generator seeded by :attr:`~FeatureParams.seed`): every
   contact point of the body is drawn from its covariance (with the correlation of step 2 inside a grasp,
   independent between grasps), the approach origin from the covariances of BACK1, BACK2 and WRIST where
   the model has them, and the whole box — body axis, ``v2``, extents — is rebuilt for each draw; the
   standard deviation of the extents over the draws is reported. Sampling rather than linearising because
   the extents are maxima and minima over points (not differentiable where the extreme point changes).
   The body membership is kept fixed. ``extents_std`` is None when some contact point of the body has no
   finite covariance.

Helpers for evaluation (``dualgrasp_fg.evaluate`` computes the CONTRACT metrics with them):
:func:`adjusted_rand_index`, :func:`body_labels`, :func:`gobb_containment`, :func:`approach_spread_deg`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Hashable, Mapping, Sequence

import numpy as np
from scipy.sparse.csgraph import connected_components

from .errors import FeatureError
from .layout import BACK1, BACK2, BACK3, FINGERS, WRIST
from .model import GOBB, Approach, Body, GraspEstimate, ObjectModel

__all__ = [
    "FeatureParams",
    "extract_features",
    "direction_and_center",
    "center_weights",
    "center_covariance",
    "cluster_grasps",
    "squeeze_axis",
    "slab_fit",
    "merge_slab_bodies",
    "partial_direction",
    "assign_partial_grasps",
    "hand_frame",
    "hand_models",
    "predict_from_hand",
    "approach_vector",
    "body_axis",
    "build_gobb",
    "adjusted_rand_index",
    "body_labels",
    "gobb_containment",
    "approach_spread_deg",
]

_EPS = 1e-9
#: sqrt of the 95 % quantile of chi-square with 3 degrees of freedom: a point's 95 % confidence ellipsoid
_CHI3_95 = 2.7954834829151074


@dataclasses.dataclass(frozen=True)
class FeatureParams:
    """Parameters of :func:`extract_features` (module docstring for what each step does).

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
        Beyond the paper (module docstring, step 3a): after eq. 12, join the bodies (and the fully observed
        grasps eq. 12 left alone) that pinch one plate — every grasp squeezing along one axis within
        ``angle_threshold_deg``, every grasp within ``slab_tolerance_m`` of two planes perpendicular to it
        (thumb on one, fingers on the other), and contact points of the two within ``distance_threshold_m`` of
        each other. Default True; False gives eq. 12's bodies.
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
        How the body's first principal vector ``v1`` is estimated (module docstring, step 5; :func:`body_axis`):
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
        Beyond the paper (module docstring, step 3b): a second pass that gives the grasps eq. 12 could not
        cluster because they lack a thumb contact or a second thumb–finger pair ("partial" grasps) the body
        of the fully observed grasp they match. Default True; False gives the paper's clustering, in which
        such grasps are unclustered.
    assign_proximity_m : float
        For a partial grasp that has no direction at all (one thumb–finger pair, or a single contact point), or
        whose direction matched no fully observed grasp: the largest distance (metres) from one of its contact points to a contact point of a body for it to
        join that body — touching the same place of the part. Default 20 mm, under the finger spacing (the
        scale of ``colocation_m``); 0 leaves such grasps unclustered.
    hand_model : bool
        Beyond the paper (module docstring, step 3c; only with ``assign_partial``): a grasp with no direction
        (no contact point, or one thumb–finger pair) is matched by the direction and center that the hand's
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


# -- eqs. 10-11 ------------------------------------------------------------------------------------------


def atom_rows(grasp: GraspEstimate) -> list[int]:
    """Rows of ``grasp.contacts`` (FINGERS order) of the fingers in the atom that have a finite contact."""
    c = np.asarray(grasp.contacts, float)
    return [k for k, f in enumerate(FINGERS) if f in grasp.fingers and np.all(np.isfinite(c[k]))]


_atom_rows = atom_rows  # the old name, still used inside this module


def center_weights(rows: Sequence[int]) -> np.ndarray | None:
    """Weights ``w`` ``[len(rows)]`` with ``c = sum_k w_k f'_k`` (eq. 11 written on the contact points).

    ``rows`` are finger rows (FINGERS order) with a contact point, thumb (row 0) first. ``w_thumb = 1/2`` and
    ``w_j = 1 / (2 (r - 1))`` for the ``r - 1`` other fingers. None without the thumb or without another finger.
    """
    rows = list(rows)
    if not rows or rows[0] != 0 or len(rows) < 2:
        return None
    n = len(rows) - 1
    w = np.full(len(rows), 1.0 / (2 * n))
    w[0] = 0.5
    return w


def direction_and_center(contacts: np.ndarray, fingers: Sequence[str]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Grasp direction ``D`` ``[3]`` (unit) and center ``c`` ``[3]`` of one grasp (eqs. 10–11).

    Parameters
    ----------
    contacts : (5, 3) array
        Contact points f' in FINGERS order (metres, any frame), NaN where unknown.
    fingers : sequence of str
        The fingers in contact (the atom).

    Returns
    -------
    (D, c)
        ``c`` is None when the thumb or every other finger lacks a contact point; ``D`` is None when fewer
        than two middle points exist or they coincide. ``D``'s sign: from the thumb–index side to the
        little-finger side.
    """
    contacts = np.asarray(contacts, float)
    rows = [k for k, f in enumerate(FINGERS) if f in fingers and np.all(np.isfinite(contacts[k]))]
    if not rows or rows[0] != 0 or len(rows) < 2:
        return None, None
    mids = (contacts[0] + contacts[rows[1:]]) / 2.0  # eq. 10
    c = mids.mean(axis=0)  # eq. 11
    if len(mids) < 2:
        return None, c
    X = mids - c
    _, s, vt = np.linalg.svd(X, full_matrices=False)
    if s[0] < _EPS:
        return None, c
    D = vt[0]
    if D @ (mids[-1] - mids[0]) < 0:
        D = -D
    return D / np.linalg.norm(D), c


def _sqrtm_psd(C: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh((C + C.T) / 2)
    return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def center_covariance(grasp: GraspEstimate, contact_correlation: float = 0.0) -> np.ndarray | None:
    """``[3, 3]`` covariance of the grasp center (m²), linearised (exact: eq. 11 is linear in the contacts).

    ``Cov(c) = sum_kl w_k w_l C_kl`` with ``C_kk = contact_cov[k]`` and ``C_kl = rho S_k S_l`` (module
    docstring, step 2). None when the model has no covariance for one of the contacts used.
    """
    if grasp.contact_cov is None:
        return None
    rows = _atom_rows(grasp)
    w = center_weights(rows)
    if w is None:
        return None
    C = np.asarray(grasp.contact_cov, float)[rows]
    if not np.all(np.isfinite(C)):
        return None
    indep = np.einsum("k,kij->ij", w**2, C)
    if contact_correlation == 0.0:
        return indep
    # sum_{k != l} w_k w_l rho S_k S_l = rho ((sum w S)(sum w S)^T - sum w^2 C)
    S = np.einsum("k,kij->ij", w, np.stack([_sqrtm_psd(Ck) for Ck in C]))
    return (1 - contact_correlation) * indep + contact_correlation * (S @ S.T)


# -- eq. 12 ----------------------------------------------------------------------------------------------


def cluster_grasps(
    directions: Sequence[np.ndarray | None],
    centers: Sequence[np.ndarray | None],
    params: FeatureParams | None = None,
) -> np.ndarray:
    """Two-step single-linkage clustering of grasps into bodies (eq. 12; module docstring, step 3).

    Parameters
    ----------
    directions, centers : sequences of (3,) arrays or None, one per grasp
        Grasp directions (any sign) and centers (metres). A grasp with either None is unclustered.

    Returns
    -------
    labels : (G,) int array
        Body number of each grasp (0, 1, ... in the order of each body's first grasp), ``-1`` unclustered.
    """
    p = params or FeatureParams()
    G = len(directions)
    if len(centers) != G:
        raise FeatureError(f"cluster_grasps: {G} directions but {len(centers)} centers; give one of each per grasp")
    ok = [i for i in range(G) if directions[i] is not None and centers[i] is not None
          and np.all(np.isfinite(directions[i])) and np.all(np.isfinite(centers[i]))]
    labels = np.full(G, -1, dtype=int)
    if not ok:
        return labels
    D = np.stack([np.asarray(directions[i], float) / np.linalg.norm(directions[i]) for i in ok])
    C = np.stack([np.asarray(centers[i], float) for i in ok])
    cos_min = math.cos(math.radians(p.angle_threshold_deg))
    # step 1: |cos| of eq. 12 (a small tolerance so that exactly 20° links, whatever the rounding) ...
    A1 = np.abs(D @ D.T) >= cos_min - 1e-12
    # ... or co-located centers (beyond the paper, FeatureParams.colocation_m)
    if p.colocation_m > 0:
        A1 |= np.linalg.norm(C[:, None, :] - C[None, :, :], axis=-1) <= p.colocation_m
    _, step1 = connected_components(A1, directed=False)
    groups: list[list[int]] = []
    for g in np.unique(step1):
        members = np.flatnonzero(step1 == g)
        # step 2: distance between the grasp centers, within the step-1 group only
        dist = np.linalg.norm(C[members, None, :] - C[None, members, :], axis=-1)
        _, step2 = connected_components(dist <= p.distance_threshold_m + 1e-12, directed=False)
        for h in np.unique(step2):
            sub = members[step2 == h]
            if len(sub) >= p.min_body_size:
                groups.append(sorted(ok[i] for i in sub))
    groups.sort(key=lambda m: m[0])
    for b, m in enumerate(groups):
        labels[m] = b
    return labels


# -- step 3a (beyond the paper): plates ------------------------------------------------------------------


def squeeze_axis(contacts: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """The squeeze axis ``n_i`` ``[3]`` (unit) of a fully observed grasp: from the thumb to its finger row.

    ``contacts`` ``[r, 3]`` are the grasp's contact points, thumb first (rows of the atom, FINGERS order);
    ``direction`` is its eq. 10 direction ``D`` (the finger row). ``n_i`` is ``mean_j f'_j - f'_thumb`` with
    its component along ``D`` removed: the thumb presses between the index and the middle finger, not
    opposite the fingers' mean (on the simulated book's graph models, the raw thumb-to-mean line is 6–36° off
    the cover's normal, the perpendicular 0.2–3.2°), and on a plate the part of that line along the row is
    only that offset. None when the thumb lies on the line of the finger row, or a point is not finite.
    """
    P = np.asarray(contacts, float)
    if P.ndim != 2 or len(P) < 2 or not np.all(np.isfinite(P)) or not np.all(np.isfinite(direction)):
        return None
    D = np.asarray(direction, float) / np.linalg.norm(direction)
    v = P[1:].mean(axis=0) - P[0]
    v = v - (v @ D) * D
    n = float(np.linalg.norm(v))
    return None if n < 1e-6 else v / n


def slab_fit(
    contacts: Sequence[np.ndarray], axes: Sequence[np.ndarray], min_spread: float = 0.005,
) -> dict[str, object]:
    """Two parallel planes through the contact points of pinch grasps (module docstring, step 3a).

    Parameters
    ----------
    contacts : sequence of (r_i, 3) arrays
        Per grasp, its contact points, thumb first (metres).
    axes : sequence of (3,) arrays
        Per grasp, its squeeze axis (:func:`squeeze_axis`), thumb -> fingers.
    min_spread : float
        Below this RMS spread (metres) of the points about a line in their planes, the points do not fix the
        planes' tilt about that line; the normal then comes from the squeeze axes.

    Returns
    -------
    dict
        ``normal`` ``[3]`` (unit; from the thumb side of the first grasp towards its fingers), ``offsets``
        ``(d_lo, d_hi)`` of the two planes ``normal . x = d``, ``thickness`` ``d_hi - d_lo`` (m),
        ``max_residual`` (m) the largest, over the grasps, distance of a grasp's thumb from the thumb's plane
        and of its fingers' mean from the fingers' plane (along ``normal``), ``max_angle_deg`` the largest angle
        between a grasp's squeeze axis and ``normal``.

    The planes are the total least-squares fit: a grasp's thumb lies on one plane and its fingers on the
    other, the thumb on the ``d_lo`` plane when its squeeze axis points along the axes' principal direction
    ``n0`` (dominant eigenvector of ``sum n_i n_i^T``); ``normal`` minimises the sum of squared distances of
    the points from their plane — the eigenvector of the smallest eigenvalue of the points' scatter about
    their plane's mean, pooled over the two planes — unless the points lie on a line within ``min_spread``
    (then ``n0`` made perpendicular to that line). The residual is taken per grasp — its thumb, and its
    fingers' mean — because a grasp's contact points share most of their error (the object's and the hand's
    pose over the grasp shift them together) while the points' own scatter would make the largest of 40–50
    point residuals grow with their number.
    """
    N = np.stack([np.asarray(a, float) for a in axes])
    _, V = np.linalg.eigh(N.T @ N)
    n0 = V[:, -1] if V[:, -1] @ N[0] >= 0 else -V[:, -1]
    lo, hi = [], []
    for P, a in zip(contacts, N):
        P = np.asarray(P, float)
        thumb, fingers = P[:1], P[1:]
        (lo, hi)[0 if a @ n0 >= 0 else 1].append(thumb)
        (hi, lo)[0 if a @ n0 >= 0 else 1].append(fingers)
    lo, hi = np.concatenate(lo), np.concatenate(hi)
    X = np.concatenate([lo - lo.mean(axis=0), hi - hi.mean(axis=0)])
    L, U = np.linalg.eigh(X.T @ X)
    if math.sqrt(max(L[1], 0.0) / len(X)) >= min_spread:
        n = U[:, 0]
    else:  # the points lie on a line: its tilt about that line is the squeeze axes'
        n = n0 - (n0 @ U[:, 2]) * U[:, 2]
    n = n / np.linalg.norm(n)
    n = n if n @ n0 >= 0 else -n
    d_lo, d_hi = float(lo.mean(axis=0) @ n), float(hi.mean(axis=0) @ n)
    # per grasp: its thumb's distance from the thumb's plane, and its fingers' mean distance from theirs
    res = []
    for P, a in zip(contacts, N):
        P = np.asarray(P, float)
        d_thumb, d_fingers = (d_lo, d_hi) if a @ n0 >= 0 else (d_hi, d_lo)
        res.extend([P[0] @ n - d_thumb, float(np.mean(P[1:] @ n)) - d_fingers])
    ang = np.degrees(np.arccos(np.clip(np.abs(N @ n), 0.0, 1.0)))
    return {"normal": n, "offsets": (d_lo, d_hi), "thickness": d_hi - d_lo,
            "max_residual": float(np.max(np.abs(res))), "max_angle_deg": float(np.max(ang))}


def merge_slab_bodies(
    labels: np.ndarray,
    directions: Sequence[np.ndarray | None],
    centers: Sequence[np.ndarray | None],
    contacts: Sequence[np.ndarray],
    params: FeatureParams | None = None,
) -> tuple[np.ndarray, list[dict[str, object]]]:
    """Join the bodies (and lone fully observed grasps) that pinch one plate (beyond the paper; module
    docstring, step 3a).

    Parameters
    ----------
    labels : (G,) int array
        Eq. 12's labels (:func:`cluster_grasps`), ``-1`` unclustered.
    directions, centers : sequences of (3,) arrays or None
        Per grasp; the grasps with both (fully observed) take part.
    contacts : sequence of (r, 3) arrays
        Per grasp, its finite contact points in the atom, thumb first (metres).

    Returns
    -------
    (labels, merges)
        New labels (bodies renumbered in the order of their first grasp) and, for every body the rule made,
        a dict: ``groups`` (the grasp indices of each eq. 12 body or lone grasp it joined), ``normal``,
        ``thickness_m``, ``max_residual_m``, ``max_angle_deg`` (:func:`slab_fit` of the whole body).

    A *group* is an eq. 12 body or a fully observed grasp eq. 12 left alone. Two groups are joined when

    1. every grasp of the two squeezes along one axis: its squeeze axis (:func:`squeeze_axis`) lies within
       ``angle_threshold_deg`` of the normal of the planes fitted to both groups' contact points;
    2. every grasp of the two lies on the two planes within ``slab_tolerance_m``: its thumb on one, its
       fingers (their mean) on the other (:func:`slab_fit`);
    3. they touch the plate near each other: a contact point of one within ``distance_threshold_m`` of a
       contact point of the other.

    Agglomerative, single linkage under 3: the pair of groups with the nearest contact points among those
    that pass 1–3 is joined first, and the joined group is tested anew, as a whole, against the others, until
    no pair passes; so every body the rule makes passes 1 and 2 as a whole. A joined group of lone grasps is
    a body when it has ``min_body_size`` grasps.
    """
    p = params or FeatureParams()
    labels = np.asarray(labels, dtype=int).copy()
    G = len(labels)
    full = [i for i in range(G) if directions[i] is not None and centers[i] is not None]
    axes = {i: squeeze_axis(contacts[i], directions[i]) for i in full}
    full = [i for i in full if axes[i] is not None]
    groups: list[list[int]] = [sorted(i for i in full if labels[i] == b) for b in np.unique(labels[labels >= 0])]
    groups = [m for m in groups if m] + [[i] for i in full if labels[i] < 0]
    if len(groups) < 2:
        return labels, []
    parts: dict[tuple, list[list[int]]] = {tuple(m): [m] for m in groups}
    pts = {tuple(m): np.concatenate([np.asarray(contacts[i], float).reshape(-1, 3) for i in m]) for m in groups}
    angle_ok = p.angle_threshold_deg + 1e-9
    tested: dict[frozenset, dict | None] = {}

    def fit(a: list[int], b: list[int]) -> dict | None:
        key = frozenset(a) | frozenset(b)
        if key not in tested:
            m = sorted(key)
            s = slab_fit([contacts[i] for i in m], [axes[i] for i in m])
            ok = s["max_angle_deg"] <= angle_ok and s["max_residual"] <= p.slab_tolerance_m + 1e-12
            tested[key] = s if ok else None
        return tested[key]

    # the nearest contact points of every pair of groups; under single linkage a joined group's gap to another
    # is the smaller of its two parts' gaps, so the gaps are computed once
    gaps: dict[frozenset, float] = {}
    for x in range(len(groups)):
        for y in range(x + 1, len(groups)):
            a, b = tuple(groups[x]), tuple(groups[y])
            gaps[frozenset((a, b))] = float(np.min(np.linalg.norm(pts[a][:, None, :] - pts[b][None, :, :], axis=-1)))
    while True:
        best = None
        for x in range(len(groups)):
            for y in range(x + 1, len(groups)):
                a, b = groups[x], groups[y]
                gap = gaps[frozenset((tuple(a), tuple(b)))]
                if gap > p.distance_threshold_m + 1e-12 or (best is not None and gap >= best[0]):
                    continue
                s = fit(a, b)
                if s is not None:
                    best = (gap, x, y, s)
        if best is None:
            break
        _, x, y, _ = best
        a, b = groups[x], groups[y]
        m = sorted(a + b)
        parts[tuple(m)] = parts.pop(tuple(a)) + parts.pop(tuple(b))
        pts[tuple(m)] = np.concatenate([pts.pop(tuple(a)), pts.pop(tuple(b))])
        for c in groups:
            if c is not a and c is not b:
                gaps[frozenset((tuple(m), tuple(c)))] = min(gaps[frozenset((tuple(a), tuple(c)))],
                                                            gaps[frozenset((tuple(b), tuple(c)))])
        groups = [g for k, g in enumerate(groups) if k not in (x, y)] + [m]
    merges = []
    for m in groups:
        if len(parts[tuple(m)]) < 2:
            continue
        if len(m) < p.min_body_size:  # lone grasps joined, still too few for a body
            continue
        # a fresh label (renumbered below) for its grasps and for every other grasp of the bodies it joined (a
        # grasp whose thumb lies on its finger row has no squeeze axis, takes no part, and stays with its body)
        joined = np.isin(labels, [labels[g[0]] for g in parts[tuple(m)] if labels[g[0]] >= 0])
        joined[m] = True
        labels[joined] = G + len(merges)
        s = tested[frozenset(m)]  # the fit that joined its last two parts, of the whole body
        merges.append({"groups": sorted(parts[tuple(m)]), "normal": s["normal"], "thickness_m": s["thickness"],
                       "max_residual_m": s["max_residual"], "max_angle_deg": s["max_angle_deg"]})
    order = sorted(np.unique(labels[labels >= 0]), key=lambda b: int(np.flatnonzero(labels == b)[0]))
    remap = {int(b): n for n, b in enumerate(order)}
    labels = np.array([remap[int(l)] if l >= 0 else -1 for l in labels], dtype=int)
    return labels, merges


def partial_direction(contacts: np.ndarray, fingers: Sequence[str]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Eq. 10's direction ``D`` ``[3]`` and a location ``[3]`` of a grasp *without* a thumb contact point.

    The middle points of eq. 10 differ only by the other fingers' differences, ``m_j - m_k = (f'_j - f'_k) / 2``,
    whatever the thumb's position: their first principal component — ``D`` — is that of the other fingers'
    contact points, so ``D`` is exact without the thumb (same sign rule as :func:`direction_and_center`). The
    center (eq. 11), ``c = f'_thumb / 2 + mean_j f'_j / 2``, is not: the location returned is ``mean_j f'_j``,
    which lies half the thumb–fingers span (half the part's width in a precision grasp) from ``c``.

    Returns
    -------
    (D, location)
        ``(None, None)`` when the thumb has a contact point (use :func:`direction_and_center`) or no other
        finger has one; ``D`` is None with fewer than two other fingers or when they coincide.
    """
    contacts = np.asarray(contacts, float)
    rows = [k for k, f in enumerate(FINGERS) if f in fingers and np.all(np.isfinite(contacts[k]))]
    if not rows or rows[0] == 0:
        return None, None
    P = contacts[rows]
    loc = P.mean(axis=0)
    if len(P) < 2:
        return None, loc
    _, s, vt = np.linalg.svd(P - loc, full_matrices=False)
    if s[0] < _EPS:
        return None, loc
    D = vt[0] if vt[0] @ (P[-1] - P[0]) >= 0 else -vt[0]
    return D / np.linalg.norm(D), loc


def hand_frame(diodes_object: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The back-of-hand frame of a grasp from rows BACK1, BACK2, BACK3 of ``diodes_object`` ``[9, 3]``.

    Returns ``(origin [3], R [3, 3])``: origin the three diodes' mean, rows of ``R`` the frame's axes in the
    object frame — x from BACK1 to BACK2, z normal to the three, y = z x x — so ``R @ (p - origin)`` is ``p``
    in the hand frame. None when a row is not finite or the three are (nearly) collinear.
    """
    b = np.asarray(diodes_object, float)[[BACK1, BACK2, BACK3]]
    if not np.all(np.isfinite(b)):
        return None
    x = b[1] - b[0]
    n = np.cross(x, b[2] - b[0])
    nx, nn = np.linalg.norm(x), np.linalg.norm(n)
    if nx < 1e-6 or nn < 1e-6 * nx:
        return None
    x, n = x / nx, n / nn
    return b.mean(axis=0), np.stack([x, np.cross(n, x), n])


def hand_models(
    grasps: Sequence[GraspEstimate], directions: Sequence[np.ndarray | None], centers: Sequence[np.ndarray | None],
    params: FeatureParams | None = None,
) -> dict[int, dict[str, tuple[np.ndarray, float, int]]]:
    """Per hand, the grasp direction and the grasp center in the back-of-hand frame (:func:`hand_frame`),
    learned from the hand's grasps in the model (module docstring, step 3c).

    Returns
    -------
    dict hand -> {"direction": (D_local [3], rms_angle_deg, n), "center": (c_local [3], rms_m, n)}
        Learned from the hand's fully observed grasps (eqs. 10–11; a thumbless grasp's direction is exact but,
        from fewer fingers, less certain: on simulated phone seed 0 one lay 26° off the others) with BACK1–3
        seen: ``"direction"`` the principal axis of their ``sum D D^T`` in the hand frame, ``"center"`` the
        mean of their centers there. Each only with at least ``hand_model_min_grasps`` grasps whose RMS
        scatter about it is within ``hand_model_max_deg`` / ``hand_model_max_m``.
    """
    p = params or FeatureParams()
    out: dict[int, dict[str, tuple[np.ndarray, float, int]]] = {}
    for hand in sorted({g.hand for g in grasps}):
        Ds, Cs = [], []
        for i, g in enumerate(grasps):
            if g.hand != hand or directions[i] is None or centers[i] is None:
                continue
            f = hand_frame(g.diodes_object)
            if f is None:
                continue
            Ds.append(f[1] @ np.asarray(directions[i], float))
            Cs.append(f[1] @ (np.asarray(centers[i], float) - f[0]))
        model = {}
        if len(Ds) >= p.hand_model_min_grasps:
            Ds = np.stack(Ds)
            _, V = np.linalg.eigh(Ds.T @ Ds)
            D = V[:, -1]
            rms_deg = float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(np.abs(Ds @ D), 0.0, 1.0))) ** 2)))
            if rms_deg <= p.hand_model_max_deg:
                model["direction"] = (D, rms_deg, len(Ds))
        if len(Cs) >= p.hand_model_min_grasps:
            Cs = np.stack(Cs)
            c = Cs.mean(axis=0)
            rms_m = float(np.sqrt(np.mean(np.sum((Cs - c) ** 2, axis=1))))
            if rms_m <= p.hand_model_max_m:
                model["center"] = (c, rms_m, len(Cs))
        if model:
            out[hand] = model
    return out


def predict_from_hand(
    grasps: Sequence[GraspEstimate], directions: Sequence[np.ndarray | None], centers: Sequence[np.ndarray | None],
    params: FeatureParams | None = None,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Grasp index -> (direction [3], center [3]) predicted from the hand model (:func:`hand_models`) for every
    grasp without a direction whose BACK1–3 were seen and whose hand has a model; the center is the grasp's
    own eq. 11 center where it has one (one thumb–finger pair), the predicted one otherwise."""
    models = hand_models(grasps, directions, centers, params)
    out = {}
    for i, g in enumerate(grasps):
        model = models.get(g.hand, {})
        if directions[i] is not None or "direction" not in model or (centers[i] is None and "center" not in model):
            continue
        f = hand_frame(g.diodes_object)
        if f is None:
            continue
        c = np.asarray(centers[i], float) if centers[i] is not None else f[0] + f[1].T @ model["center"][0]
        out[i] = (f[1].T @ model["direction"][0], c)
    return out


def assign_partial_grasps(
    labels: np.ndarray,
    directions: Sequence[np.ndarray | None],
    centers: Sequence[np.ndarray | None],
    contacts: Sequence[np.ndarray],
    params: FeatureParams | None = None,
    predicted: Mapping[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[np.ndarray, dict[int, str]]:
    """The second pass of the clustering (beyond the paper; module docstring, step 3b).

    Parameters
    ----------
    labels : (G,) int array
        Eq. 12's labels (:func:`cluster_grasps`), ``-1`` unclustered.
    directions, centers : sequences of (3,) arrays or None
        Per grasp. A grasp with both is *fully observed*; a grasp with a direction and no center is a
        thumbless one, whose direction comes from :func:`partial_direction`.
    contacts : sequence of (r, 3) arrays
        Per grasp, its finite contact points in the atom (metres).
    predicted : mapping grasp index -> (D [3], location [3]), optional
        For grasps without a direction: the direction and center that the hand model predicts (step 3c;
        :func:`predict_from_hand`); they then go through rule a with these.

    Returns
    -------
    (labels, assigned)
        New labels (bodies renumbered in the order of their first grasp) and, for every grasp the pass gave a
        body, by which rule: ``"direction"`` (a, its own eq. 10 direction), ``"hand"`` (a, the hand model's
        prediction), ``"anchor"`` (a fully observed grasp that eq. 12 left alone, now the anchor of a body)
        or ``"proximity"`` (b).

    Rules, for each grasp that eq. 12 left unclustered and is not fully observed:

    a. With a direction (no thumb, >= 2 other fingers): the fully observed grasps that pass both tests of
       eq. 12 against it — angle ``arccos |D_i . D_j| <=`` ``angle_threshold_deg``, and the distance from its
       location (:func:`partial_direction`) to their center ``<=`` ``distance_threshold_m`` — are candidates;
       the nearest is its anchor. It joins the anchor's body; an anchor that eq. 12 left unclustered forms a
       body with the partial grasps it anchors when they are at least ``min_body_size`` together.
    b. Otherwise (one thumb–finger pair, a single contact point, or no candidate in a): it joins the body
       one of whose contact points is nearest to one of its own, if within ``assign_proximity_m``.

    Partial grasps are leaves: they never link two groups of fully observed grasps, nor form a body among
    themselves, so they cannot merge parts that eq. 12 keeps apart. Grasps without any contact point stay
    unclustered here (the hand model, step 3c, may place them).
    """
    p = params or FeatureParams()
    labels = np.asarray(labels, dtype=int).copy()
    G = len(labels)
    full = [j for j in range(G) if directions[j] is not None and centers[j] is not None]
    predicted = dict(predicted or {})
    fullset = set(full)
    partial = [i for i in range(G) if labels[i] < 0 and i not in fullset and (len(contacts[i]) > 0 or i in predicted)]
    if not partial or not full:
        return labels, {}
    cos_min = math.cos(math.radians(p.angle_threshold_deg))
    Df = np.stack([np.asarray(directions[j], float) for j in full])
    Cf = np.stack([np.asarray(centers[j], float) for j in full])
    anchored: dict[int, list[int]] = {}
    rest = []
    for i in partial:
        probe = None
        if directions[i] is not None:
            probe = (directions[i], np.asarray(contacts[i], float).mean(axis=0))
        elif i in predicted:
            probe = predicted[i]
        if probe is not None:
            d = np.linalg.norm(Cf - np.asarray(probe[1], float), axis=1)
            ok = (np.abs(Df @ np.asarray(probe[0], float)) >= cos_min - 1e-12) & (d <= p.distance_threshold_m + 1e-12)
            if ok.any():
                anchored.setdefault(full[int(np.flatnonzero(ok)[np.argmin(d[ok])])], []).append(i)
                continue
        rest.append(i)
    assigned: dict[int, str] = {}
    next_label = int(labels.max()) + 1
    for j, leaves in anchored.items():
        if labels[j] < 0:
            if 1 + len(leaves) < p.min_body_size:
                rest.extend(leaves)
                continue
            labels[j] = next_label
            next_label += 1
            assigned[j] = "anchor"
        labels[leaves] = labels[j]
        assigned.update({i: "direction" if directions[i] is not None else "hand" for i in leaves})
    if p.assign_proximity_m > 0:
        body_pts = {b: np.concatenate([np.asarray(contacts[k], float).reshape(-1, 3) for k in np.flatnonzero(labels == b)])
                    for b in np.unique(labels[labels >= 0])}
        for i in rest:
            P = np.asarray(contacts[i], float).reshape(-1, 3)
            if len(P) == 0:
                continue
            best = None
            for b, Q in body_pts.items():  # the bodies as they were before this step: leaves do not chain
                if len(Q) == 0:
                    continue
                dmin = float(np.min(np.linalg.norm(P[:, None, :] - Q[None, :, :], axis=-1)))
                if dmin <= p.assign_proximity_m + 1e-12 and (best is None or dmin < best[0]):
                    best = (dmin, b)
            if best is not None:
                labels[i] = best[1]
                assigned[i] = "proximity"
    # renumber: bodies 0, 1, ... in the order of their first grasp
    order = sorted(np.unique(labels[labels >= 0]), key=lambda b: int(np.flatnonzero(labels == b)[0]))
    remap = {int(b): n for n, b in enumerate(order)}
    labels = np.array([remap[int(l)] if l >= 0 else -1 for l in labels], dtype=int)
    return labels, dict(sorted(assigned.items()))


# -- eq. 13 ----------------------------------------------------------------------------------------------


def approach_vector(grasp: GraspEstimate, center: np.ndarray | None) -> Approach | None:
    """Approach vector of one grasp (eq. 13): origin ``((l_h1 + l_h2)/2 + l_w)/2``, unit direction to ``center``.

    ``l_h1, l_h2, l_w`` are rows BACK1, BACK2, WRIST of ``grasp.diodes_object``; the wrist row is the mean of
    the wrist diode over the grasp in the object frame (ObjectModel convention). None when one of the three
    rows is not finite, when ``center`` is None, or when the origin coincides with the center.
    """
    if center is None:
        return None
    d = np.asarray(grasp.diodes_object, float)
    rows = d[[BACK1, BACK2, WRIST]]
    if not np.all(np.isfinite(rows)):
        return None
    origin = ((rows[0] + rows[1]) / 2.0 + rows[2]) / 2.0
    v = np.asarray(center, float) - origin
    n = float(np.linalg.norm(v))
    if n < _EPS:
        return None
    return Approach(origin=origin, direction=v / n)


def _origin_covariance(grasp: GraspEstimate) -> np.ndarray | None:
    """Covariance of the approach origin from ``diodes_cov`` (BACK1, BACK2, WRIST taken as independent)."""
    if grasp.diodes_cov is None:
        return None
    C = np.asarray(grasp.diodes_cov, float)[[BACK1, BACK2, WRIST]]
    if not np.all(np.isfinite(C)):
        return None
    return (C[0] + C[1]) / 16.0 + C[2] / 4.0


# -- Section IV-C ----------------------------------------------------------------------------------------


def _canonical_sign(v: np.ndarray) -> np.ndarray:
    return v if v[int(np.argmax(np.abs(v)))] >= 0 else -v


def _axis_and_se2(X: np.ndarray, dof_lost: int) -> tuple[np.ndarray, float]:
    """First principal axis of the rows of ``X`` ``[k, 3]`` (second moments about the origin) and its squared
    angular standard error (rad²), the asymptotic formula for a principal eigenvector
    ``se² = sum_{j>1} mean_i[(x_i.e1)² (x_i.ej)²] / ((k - dof_lost) (l1 - lj)²)`` (Anderson 1963, in its
    moment form that needs no normality; Prentice 1984 for axial data). ``inf`` when it is undefined."""
    k = len(X)
    L, V = np.linalg.eigh(X.T @ X / k)
    e1 = V[:, -1]
    n_eff = k - dof_lost
    if n_eff <= 0:
        return e1, math.inf
    p1 = X @ e1
    se2 = 0.0
    for j in (0, 1):
        gap = L[-1] - L[j]
        if gap <= 1e-300:
            return e1, math.inf
        se2 += float(np.mean(p1**2 * (X @ V[:, j]) ** 2)) / (n_eff * gap**2)
    return e1, se2


def body_axis(
    centers: np.ndarray, directions: np.ndarray, min_spread: float = 0.005, max_roundness: float = 0.5,
    source: str = "combined",
) -> tuple[np.ndarray, bool]:
    """The body's first principal vector ``v1`` ``[3]`` (Section IV-C) and whether the centers gave it.

    ``source="centers"`` (the paper): the first principal component of the grasp centers ``[k, 3]``; when the
    centers give no axis — their RMS spread along PC1 is under ``min_spread`` metres (coincident centers, or
    one grasp), or they are not elongated (second principal spread over ``max_roundness`` times the first) —
    the dominant eigenvector of ``sum D D^T`` over the grasp directions ``[k, 3]`` instead.
    ``source="directions"``: always the latter. ``source="combined"`` (default; module docstring, step 5): the
    inverse-variance weighted mean of the two estimates of the same axis, each weighted by its own asymptotic
    angular variance (:func:`_axis_and_se2`); the centers' estimate only from three grasps on and only where
    ``source="centers"`` would use it. Sign: largest component positive. The flag is True when the
    centers' estimate took part.
    """
    if source not in ("combined", "centers", "directions"):
        raise FeatureError(f"body_axis: source must be 'combined', 'centers' or 'directions', got {source!r}")
    centers = np.atleast_2d(np.asarray(centers, float))
    directions = np.atleast_2d(np.asarray(directions, float))
    a_c = None
    if len(centers) >= 2 and source != "directions":
        X = centers - centers.mean(axis=0)
        _, s, vt = np.linalg.svd(X, full_matrices=False)
        second = s[1] if len(s) > 1 else 0.0
        if s[0] / math.sqrt(len(centers)) >= min_spread and second <= max_roundness * s[0]:
            a_c = vt[0]
    if source == "centers" and a_c is not None:
        return _canonical_sign(a_c), True
    a_d, se2_d = _axis_and_se2(directions, 1)
    if source == "combined" and a_c is not None and len(centers) >= 3:
        a_c, se2_c = _axis_and_se2(centers - centers.mean(axis=0), 2)
        if math.isfinite(se2_c):
            if not math.isfinite(se2_d):
                return _canonical_sign(a_c), True
            a_c = a_c if a_c @ a_d >= 0 else -a_c
            eps = 1e-12
            v = a_d / (se2_d + eps) + a_c / (se2_c + eps)
            return _canonical_sign(v / np.linalg.norm(v)), True
    return _canonical_sign(a_d), False


def _perp_unit(v: np.ndarray, axis: np.ndarray) -> np.ndarray | None:
    u = v - (v @ axis) * axis
    n = np.linalg.norm(u)
    return None if n < 1e-7 else u / n


def _in_plate(axis: np.ndarray, normal: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """A plate body's axis: ``axis`` with its component along the plate's ``normal`` removed; when that leaves
    little (an axis along the normal), the centers' in-plane principal direction."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.asarray(axis, float)
    r = a - (a @ n) * n
    if np.linalg.norm(r) > 0.5:
        return r / np.linalg.norm(r)
    X = np.asarray(centers, float) - np.mean(centers, axis=0)
    X = X - np.outer(X @ n, n)
    _, _, vt = np.linalg.svd(X if len(X) > 1 else np.eye(3) - np.outer(n, n), full_matrices=False)
    return _canonical_sign(_perp_unit(vt[0], n))


def _second_axis(axis: np.ndarray, axis_point: np.ndarray, approach: Approach) -> np.ndarray:
    u = _perp_unit(np.asarray(approach.origin) - axis_point, axis)
    if u is None:
        u = _perp_unit(-np.asarray(approach.direction), axis)
    if u is None:
        e = np.eye(3)[int(np.argmin(np.abs(axis)))]
        u = _perp_unit(e, axis)
    return u


def build_gobb(
    points: np.ndarray, axis: np.ndarray, axis_point: np.ndarray, approach: Approach,
    covariances: np.ndarray | None = None, margin_sigma: float = 0.0, margin_m: float = 0.0,
) -> GOBB:
    """The GOBB of one grasp (Section IV-C) bounding ``points`` ``[M, 3]`` (all contact points of its body).

    ``axis`` is the body's ``v1``, ``axis_point`` a point of the body's axis line (the mean of its grasp
    centers); ``v2`` points from that line to ``approach.origin`` (module docstring, step 5). With
    ``covariances`` ``[M, 3, 3]`` (NaN rows: unknown), the box bounds every point's ``margin_sigma``-sigma
    ellipsoid (face ``+-R_j`` at ``max (+-p.R_j + margin_sigma sqrt(R_j C R_j))``); every face is then pushed
    out by ``margin_m`` metres.
    """
    points = np.atleast_2d(np.asarray(points, float))
    if points.shape[0] == 0 or not np.all(np.isfinite(points)):
        raise FeatureError("build_gobb: needs at least one finite contact point to bound")
    v1 = np.asarray(axis, float) / np.linalg.norm(axis)
    v2 = _second_axis(v1, np.asarray(axis_point, float), approach)
    v3 = np.cross(v1, v2)
    R = np.stack([v1, v2, v3])
    local = points @ R.T
    half = np.zeros_like(local)  # [M, 3]: margin_sigma standard deviations of each point along each axis
    if covariances is not None and margin_sigma > 0:
        var = np.einsum("ki,mij,kj->mk", R, np.asarray(covariances, float), R)
        half = margin_sigma * np.sqrt(np.clip(np.where(np.isfinite(var), var, 0.0), 0.0, None))
    # the box bounds every point's ellipsoid {x: (x - p)^T C^-1 (x - p) <= margin_sigma^2} (its support
    # function along +-R_k is p.R_k +- margin_sigma sqrt(R_k C R_k)), plus margin_m on every face
    lo = (local - half).min(axis=0) - margin_m
    hi = (local + half).max(axis=0) + margin_m
    return GOBB(center=((lo + hi) / 2) @ R, axes=R, extents=hi - lo)


def _batched_extents(
    pts: np.ndarray, W: np.ndarray, origins: np.ndarray, dirs: np.ndarray, v1: np.ndarray,
) -> np.ndarray:
    """Extents ``[S, n_gobb, 3]`` of every GOBB of a body for ``S`` draws of its points ``pts`` ``[S, M, 3]``.

    ``W`` ``[k, M]`` maps points to grasp centers; ``origins`` ``[S, n_gobb, 3]`` approach origins;
    ``dirs`` ``[n_gobb, 3]`` nominal approach directions (for the degenerate v2 fall-back); ``v1`` ``[S, 3]``
    the body axis of each draw.
    """
    centers = np.einsum("km,smi->ski", W, pts)
    mean = centers.mean(axis=1)  # [S, 3]
    rel = origins - mean[:, None, :]  # [S, n, 3]
    u = rel - np.einsum("sni,si->sn", rel, v1)[..., None] * v1[:, None, :]
    nu = np.linalg.norm(u, axis=-1, keepdims=True)
    fallback = -dirs[None] - np.einsum("ni,si->sn", -dirs, v1)[..., None] * v1[:, None, :]
    u = np.where(nu >= 1e-7, u / np.maximum(nu, 1e-300), fallback / np.maximum(np.linalg.norm(fallback, axis=-1, keepdims=True), 1e-300))
    v3 = np.cross(v1[:, None, :], u)
    R = np.stack([np.broadcast_to(v1[:, None, :], u.shape), u, v3], axis=-2)  # [S, n, 3, 3]
    local = np.einsum("snai,smi->snma", R, pts)
    return local.max(axis=2) - local.min(axis=2)


def _axis_draws(draws: np.ndarray, W: np.ndarray, sizes: Sequence[int], starts: Sequence[int],
                nominal_axis: np.ndarray, p: FeatureParams) -> np.ndarray:
    """The body axis ``[S, 3]`` rebuilt (:func:`body_axis`) from each draw ``[S, M, 3]`` of the body's contact
    points: every grasp's center and direction (eqs. 10-11) recomputed, signs aligned with ``nominal_axis``."""
    S = draws.shape[0]
    centers = np.einsum("km,smi->ski", W, draws)  # [S, k, 3]
    dirs = np.empty_like(centers)
    for r, (start, n) in enumerate(zip(starts, sizes)):
        thumb, others = draws[:, start], draws[:, start + 1 : start + n]
        mids = (thumb[:, None, :] + others) / 2.0
        X = mids - mids.mean(axis=1, keepdims=True)
        _, V = np.linalg.eigh(np.einsum("smi,smj->sij", X, X))
        dirs[:, r] = V[:, :, -1]
    out = np.empty((S, 3))
    for s_ in range(S):
        a, _ = body_axis(centers[s_], dirs[s_], p.axis_min_spread_m, p.axis_max_roundness, p.axis_source)
        out[s_] = a if a @ nominal_axis >= 0 else -a
    return out


# -- the whole of Section IV -----------------------------------------------------------------------------


def extract_features(model: ObjectModel, params: FeatureParams | None = None) -> ObjectModel:
    """A copy of ``model`` with every grasp's ``direction``, ``center``, ``center_cov``, ``body``, ``approach``
    and ``gobb``, and the model's ``bodies``, computed from its contact points (Section IV; eqs. 10–13).

    The input is not changed (``dataclasses.replace``); features already in it are recomputed. See the module
    docstring for the exact reading of each step, the uncertainty propagation and the degenerate cases.

    Raises
    ------
    FeatureError
        ``model`` is not an ObjectModel, or a grasp's arrays have the wrong shape.
    """
    if not isinstance(model, ObjectModel):
        raise FeatureError(f"extract_features: expected an ObjectModel, got {type(model).__name__}")
    p = params or FeatureParams()
    if not isinstance(p, FeatureParams):
        raise FeatureError(f"extract_features: params must be a FeatureParams, got {type(p).__name__}")
    grasps = list(model.grasps)
    for g in grasps:
        if np.shape(g.contacts) != (5, 3) or np.shape(g.diodes_object) != (9, 3):
            raise FeatureError(
                f"grasp {g.id}: contacts must be [5, 3] and diodes_object [9, 3], got "
                f"{list(np.shape(g.contacts))} and {list(np.shape(g.diodes_object))}"
            )
        if g.contact_cov is not None and np.shape(g.contact_cov) != (5, 3, 3):
            raise FeatureError(f"grasp {g.id}: contact_cov must be [5, 3, 3], got {list(np.shape(g.contact_cov))}")
        if g.diodes_cov is not None and np.shape(g.diodes_cov) != (9, 3, 3):
            raise FeatureError(f"grasp {g.id}: diodes_cov must be [9, 3, 3], got {list(np.shape(g.diodes_cov))}")

    dirs, centers, ccovs, approaches = [], [], [], []
    for g in grasps:
        D, c = direction_and_center(g.contacts, g.fingers)
        dirs.append(D)
        centers.append(c)
        ccovs.append(center_covariance(g, p.contact_correlation) if c is not None else None)
        approaches.append(approach_vector(g, c))
    labels = cluster_grasps(dirs, centers, p)
    atom_contacts = [np.asarray(g.contacts, float)[_atom_rows(g)] for g in grasps]
    slabs: list[dict[str, object]] = []
    if p.merge_slabs:
        # step 3a (beyond the paper): the bodies that pinch one plate are one body
        labels, slabs = merge_slab_bodies(labels, dirs, centers, atom_contacts, p)
    assigned: dict[int, str] = {}
    if p.assign_partial:
        # step 3b (beyond the paper): thumbless grasps get eq. 10's direction from their other fingers (exact),
        # then the partial grasps are given the bodies of the fully observed grasps they match
        for i, g in enumerate(grasps):
            if centers[i] is None:
                dirs[i] = partial_direction(g.contacts, g.fingers)[0]
        predicted = predict_from_hand(grasps, dirs, centers, p) if p.hand_model else {}
        labels, assigned = assign_partial_grasps(labels, dirs, centers, atom_contacts, p, predicted)

    rng = np.random.default_rng(p.seed)
    gobbs: list[GOBB | None] = [None] * len(grasps)
    bodies = []
    # the plate normal of every body step 3a made: its GOBBs lie in the plate (module docstring, step 5)
    plate_normal = {int(labels[sl["groups"][0][0]]): np.asarray(sl["normal"], float) for sl in slabs}
    for b in range(int(labels.max()) + 1 if len(labels) else 0):
        members = [i for i in range(len(grasps)) if labels[i] == b]
        # the body's axis comes from its fully observed grasps (direction and center, eqs. 10-11); the partial
        # grasps of step 3b add their contact points to the box only
        full = [i for i in members if dirs[i] is not None and centers[i] is not None]
        if not full:  # cannot happen (step 3b anchors every body at a fully observed grasp); kept as a guard
            raise FeatureError(f"body {b} (grasps {[grasps[i].id for i in members]}) has no fully observed grasp")
        C = np.stack([centers[i] for i in full])
        Dm = np.stack([dirs[i] for i in full])
        axis, from_centers = body_axis(C, Dm, p.axis_min_spread_m, p.axis_max_roundness, p.axis_source)
        nrm = plate_normal.get(b)
        if nrm is not None:
            axis = _in_plate(axis, nrm, C)
        bodies.append(Body(id=b, grasps=tuple(grasps[i].id for i in members), axis=axis))
        boxed = [i for i in members if approaches[i] is not None]
        if not boxed:
            continue
        # the body's contact points, and W: the full grasps' centers as weighted sums of them (eq. 11)
        pts, covs, W_rows, owner = [], [], [], []
        for i in members:
            rows = _atom_rows(grasps[i])
            start = len(pts)
            pts.extend(np.asarray(grasps[i].contacts, float)[rows])
            cc = grasps[i].contact_cov
            covs.extend(np.asarray(cc, float)[rows] if cc is not None else [np.full((3, 3), np.nan)] * len(rows))
            owner.extend([i] * len(rows))
            if i in full:
                W_rows.append((start, center_weights(rows)))
        pts = np.asarray(pts)
        W = np.zeros((len(full), len(pts)))
        for r, (start, w) in enumerate(W_rows):
            W[r, start : start + len(w)] = w
        axis_point = C.mean(axis=0)
        covs = np.asarray(covs)
        for i in boxed:
            ap = approaches[i]
            if nrm is not None:  # v2 through the approach origin's foot in the plate's mid-plane: v3 is the normal
                ap = dataclasses.replace(ap, origin=ap.origin - ((ap.origin - axis_point) @ nrm) * nrm)
            gobbs[i] = build_gobb(pts, axis, axis_point, ap, covs, p.margin_sigma, p.margin_m)
        if p.n_samples == 0 or not np.all(np.isfinite(covs)):
            continue
        # Monte Carlo propagation of the extents (module docstring, step 6)
        S = int(p.n_samples)
        roots = np.stack([_sqrtm_psd(Ck) for Ck in covs])  # [M, 3, 3]
        rho = p.contact_correlation
        owner = np.asarray(owner)
        z_ind = rng.standard_normal((S, len(pts), 3))
        z_com = rng.standard_normal((S, len(members), 3))
        member_index = {g: r for r, g in enumerate(members)}
        z = math.sqrt(1 - rho) * z_ind + math.sqrt(rho) * z_com[:, [member_index[o] for o in owner], :]
        draws = pts[None] + np.einsum("mij,smj->smi", roots, z)
        origins = np.stack([approaches[i].origin for i in boxed])
        origin_draws = np.broadcast_to(origins, (S,) + origins.shape).copy()
        for n, i in enumerate(boxed):
            oc = _origin_covariance(grasps[i])
            if oc is not None:
                origin_draws[:, n] += rng.standard_normal((S, 3)) @ _sqrtm_psd(oc)
        adirs = np.stack([approaches[i].direction for i in boxed])
        v1_draws = _axis_draws(draws, W, [len(W_rows[r][1]) for r in range(len(full))],
                               [W_rows[r][0] for r in range(len(full))], axis, p)
        if nrm is not None:  # the plate's GOBBs, as above (the normal held at its fit)
            v1_draws = v1_draws - (v1_draws @ nrm)[:, None] * nrm
            v1_draws /= np.maximum(np.linalg.norm(v1_draws, axis=1, keepdims=True), 1e-12)
            v1_draws[np.linalg.norm(v1_draws, axis=1) < 0.5] = axis
            origin_draws -= ((origin_draws - axis_point) @ nrm)[..., None] * nrm
        ext = _batched_extents(draws, W, origin_draws, adirs, v1_draws)
        std = ext.std(axis=0, ddof=1) if S > 1 else np.zeros((len(boxed), 3))
        for n, i in enumerate(boxed):
            gobbs[i] = dataclasses.replace(gobbs[i], extents_std=std[n])

    new = []
    for i, g in enumerate(grasps):
        body = int(labels[i]) if labels[i] >= 0 else None
        new.append(dataclasses.replace(
            g, direction=dirs[i], center=centers[i], center_cov=ccovs[i], body=body,
            approach=approaches[i], gobb=gobbs[i] if body is not None else None,
        ))
    has_cov = any(g.contact_cov is not None and np.isfinite(np.asarray(g.contact_cov, float)[_atom_rows(g)]).all()
                  and len(_atom_rows(g)) > 0 for g in grasps)
    margin = (f"{p.margin_sigma:.3g}-sigma contact ellipsoids" if has_cov and p.margin_sigma > 0
              else "none: the model has no contact covariances" if p.margin_sigma > 0 else "none: margin_sigma = 0")
    if p.margin_m > 0:
        margin += f", plus {p.margin_m:.4g} m on every face"
    meta = {**dict(model.meta), "features": dataclasses.asdict(p),
            "features_assigned": [int(grasps[i].id) for i, rule in assigned.items() if rule != "anchor"],
            "features_assignment": [[int(grasps[i].id), rule] for i, rule in assigned.items()],
            "features_slabs": [{"body": int(labels[s["groups"][0][0]]),
                                "groups": [[int(grasps[i].id) for i in m] for m in s["groups"]],
                                "normal": [float(x) for x in s["normal"]], "thickness_m": float(s["thickness_m"]),
                                "max_residual_m": float(s["max_residual_m"]),
                                "max_angle_deg": float(s["max_angle_deg"])} for s in slabs],
            "features_gobb_margin": margin}
    return dataclasses.replace(model, grasps=tuple(new), bodies=tuple(bodies), meta=meta)


# -- helpers for evaluation ------------------------------------------------------------------------------


def adjusted_rand_index(a: Sequence[Hashable], b: Sequence[Hashable]) -> float:
    """Adjusted Rand index (Hubert & Arabie, 1985) of two labelings of the same items.

    ``ARI = (sum_ij C(n_ij, 2) - E) / ((sum_i C(a_i, 2) + sum_j C(b_j, 2)) / 2 - E)`` with
    ``E = sum_i C(a_i, 2) sum_j C(b_j, 2) / C(n, 2)`` over the contingency table ``n_ij``. Labels are any
    hashable values. 1.0 for identical partitions (also when both are one cluster, or both all singletons,
    where the formula is 0/0), about 0 for chance, negative below chance.
    """
    a, b = list(a), list(b)
    if len(a) != len(b):
        raise FeatureError(f"adjusted_rand_index: {len(a)} labels against {len(b)}; label the same items")
    n = len(a)
    if n < 2:
        return 1.0
    ia = {v: i for i, v in enumerate(dict.fromkeys(a))}
    ib = {v: i for i, v in enumerate(dict.fromkeys(b))}
    table = np.zeros((len(ia), len(ib)))
    np.add.at(table, ([ia[v] for v in a], [ib[v] for v in b]), 1.0)

    def c2(x):
        return x * (x - 1) / 2.0

    index = c2(table).sum()
    sa, sb = c2(table.sum(axis=1)).sum(), c2(table.sum(axis=0)).sum()
    expected = sa * sb / c2(n)
    top = (sa + sb) / 2.0
    if top == expected:
        return 1.0
    return float((index - expected) / (top - expected))


def body_labels(model: ObjectModel) -> list[Hashable]:
    """One label per grasp for :func:`adjusted_rand_index`: the body id, or a label of its own
    (``("unclustered", grasp id)``) for an unclustered grasp — an unclustered grasp is its own singleton."""
    return [g.body if g.body is not None else ("unclustered", g.id) for g in model.grasps]


def gobb_containment(
    model: ObjectModel, points: Mapping[int, np.ndarray] | None = None, tol: float = 0.0
) -> float | None:
    """Mean over the bodies of the fraction of the body's points inside its grasps' GOBBs.

    For each body, every GOBB of the body is tested against the points of *all* the body's grasps and the
    fractions are averaged over the body's GOBBs; the result is the mean over the bodies (the CONTRACT's
    ``gobb_containment``).

    Parameters
    ----------
    model : ObjectModel
        With features (:func:`extract_features`).
    points : mapping grasp id -> (N, 3) array, optional
        The points of each grasp, in the model's object frame (metres; rows with NaN ignored), e.g. the true
        contact points of the true grasp matched to it. Default: the model's own contact points, for which
        the result is 1.0 by construction.
    tol : float
        Slack in metres added to every half-extent.

    Returns
    -------
    float or None
        None when no body has both a GOBB and points to test.
    """
    if points is None:
        points = {g.id: g.contact_points() for g in model.grasps}
    by_id = {g.id: g for g in model.grasps}
    fractions = []
    for body in model.bodies:
        P = [np.atleast_2d(np.asarray(points[i], float)).reshape(-1, 3) for i in body.grasps if i in points]
        P = np.concatenate(P) if P else np.zeros((0, 3))
        P = P[np.all(np.isfinite(P), axis=1)]
        boxes = [by_id[i].gobb for i in body.grasps if i in by_id and by_id[i].gobb is not None]
        if len(P) == 0 or not boxes:
            continue
        fractions.append(float(np.mean([box.contains(P, tol=max(tol, 1e-9)).mean() for box in boxes])))
    return float(np.mean(fractions)) if fractions else None


def approach_spread_deg(model: ObjectModel) -> dict[int, float]:
    """Body id -> spread of its approach vectors: the RMS angle (degrees) between each grasp's approach
    direction and the body's mean approach direction (the normalised sum). Small: one way to grasp the part
    (the paper's drill handle); large: no strict approach (the drill core). Bodies with fewer than two
    approach vectors are left out."""
    out = {}
    by_id = {g.id: g for g in model.grasps}
    for body in model.bodies:
        A = [by_id[i].approach.direction for i in body.grasps if i in by_id and by_id[i].approach is not None]
        if len(A) < 2:
            continue
        A = np.stack(A)
        m = A.sum(axis=0)
        nm = np.linalg.norm(m)
        if nm < _EPS:
            out[body.id] = 90.0
            continue
        ang = np.degrees(np.arccos(np.clip(A @ (m / nm), -1.0, 1.0)))
        out[body.id] = float(np.sqrt(np.mean(ang**2)))
    return out
