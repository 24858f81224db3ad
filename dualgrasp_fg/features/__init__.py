"""Grasp-related features (paper, Section IV): grasp directions and centers, bodies, approach vectors, GOBBs.

:func:`extract_features` reads an :class:`~dualgrasp_fg.model.ObjectModel` — from either estimator, ``svd``
or ``graph`` — and returns a new model with every grasp's features and the model's bodies filled, all in the
model's object frame (metres). It uses only the model's contact points ``contacts``, their covariances
``contact_cov`` (where given) and the hand configuration ``diodes_object`` (rows BACK1, BACK2, WRIST, with
``diodes_cov`` where given).

What the paper defines, and where:

- **Grasp direction and center** (eqs. 10–11; :mod:`.grasp`): the first principal component and the mean of
  the middle points between the thumb's and every other finger's contact point; the center's covariance is
  propagated exactly (eq. 11 is linear in the contacts).
- **Bodies** (eq. 12, Section IV-A; :mod:`.bodies`): a two-step single-linkage clustering, on the angle
  between grasp directions (20°) and then on the distance between grasp centers (80 mm).
- **Approach vectors** (eq. 13, Section IV-B; :mod:`.approach`): from the mid-hand diodes and the wrist
  towards the grasp center.
- **GOBBs** (Section IV-C; :mod:`.gobb`): per grasp of a body, the box bounding all of the body's contact
  points, with axes the body's first principal vector, the perpendicular through the approach origin, and
  their cross product.

Rules beyond the paper, one sentence each (each can be turned off in :class:`FeatureParams`):

- *Co-location* (``colocation_m``): grasps whose centers nearly coincide are linked in eq. 12's first step
  whatever their directions, so that a sphere stays one body.
- *Plates* (``merge_slabs``; :mod:`.bodies`): the eq. 12 bodies whose grasps all pinch one plate across its
  thickness — squeeze axes along the normal of two fitted parallel planes, thumbs on one, fingers on the
  other — are joined, since eq. 12 splits a book into one body per edge.
- *Partial grasps* (``assign_partial``; :mod:`.partial`): a grasp with too few contact points for eqs. 10–11
  joins the body of the fully observed grasp it matches, or one it touches, without ever linking bodies.
- *Hand model* (``hand_model``; :mod:`.partial`): a grasp with no direction is matched by the direction and
  center its back-of-hand diodes predict, learned from the same hand's fully observed grasps when stable.
- *Body axis* (``axis_source``; :mod:`.gobb`): ``v1`` combines the principal axis of the grasp centers with
  that of the grasp directions, inverse-variance weighted, as the centers alone are unreliable with few grasps.
- *Margins* (``margin_sigma``, ``margin_m``; :mod:`.gobb`): a GOBB is widened to bound every contact point's
  95 % confidence ellipsoid, so that it bounds the true contact region, not only the estimated one.
- *Extent uncertainty* (``n_samples``; :mod:`.uncertainty`): ``GOBB.extents_std`` by Monte Carlo over the
  contact and approach-origin covariances, as the extents are not differentiable.

Where the rules come from and how they were measured: ``docs/features-notes.md``.

Helpers for evaluation (:mod:`dualgrasp_fg.evaluate` computes the CONTRACT metrics with them):
:func:`adjusted_rand_index`, :func:`body_labels`, :func:`gobb_containment`, :func:`approach_spread_deg`.
"""

from __future__ import annotations

from .approach import approach_vector
from .bodies import cluster_grasps, merge_slab_bodies, slab_fit, squeeze_axis
from .extract import extract_features
from .gobb import body_axis, build_gobb
from .grasp import _sqrtm_psd as _sqrtm_psd  # re-exported: tests use it
from .grasp import (
    atom_rows,  # public: benchmarks/bench_features.py uses it
    center_covariance,
    center_weights,
    direction_and_center,
    partial_direction,
)
from .metrics import adjusted_rand_index, approach_spread_deg, body_labels, gobb_containment
from .params import FeatureParams
from .partial import assign_partial_grasps, hand_frame, hand_models, predict_from_hand

__all__ = [
    "atom_rows",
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
