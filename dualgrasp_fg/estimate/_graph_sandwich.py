"""The final pose's covariance under time-correlated errors: the sandwich ``H^-1 (J^T W Σ W J) H^-1``.

The solve weighs every sighting as an independent measurement (white noise of ``sigma``). Real mocap errors are
not independent: each diode's error has a slowly varying part (a first-order Gauss-Markov process of standard
deviation ``slow`` and correlation time ``tau``) on top of a white part, and a holding hand wobbles about its grasp
(an Ornstein-Uhlenbeck rotation about the grasp's pivot axis, ``wobble`` rad, ``wobble_tau`` s), which moves all of
its diodes together. The information ``H`` then overstates what the data know: at 120 Hz and ``tau = 1 s`` a diode's
slow error is counted 240 times over. The estimate itself stays unbiased; its covariance is

    Cov = G^T (J^T W Σ W J + H_prior) G,      G = H^-1 E_final,

with ``Σ`` the errors' true covariance (block Toeplitz in time per diode track and per grasp; an object marker
is a track of its own with the diodes' white and slow parts — the same capture system — and no wobble) and ``W`` the solve's
own (IRLS) weights. With ``Σ = sigma^2 I`` it is the model's marginal ``(H^-1)_final``. Everything is linear in the
data's size: ``G`` comes from one solve with six right-hand sides on the factorisation the solve already has, the
Toeplitz sums from first-order recursions along each track (``sum_ij phi^|i-j| X_i X_j^T`` from the forward filter
``F_i = phi F_{i-1} + X_i``).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from ..geometry import hat
from . import _graph_core as core
from . import factors as fx
from ._graph_params import ErrorModel
from ._graph_solve import _backward, _forward, _full_coupling

__all__ = ["influence", "final_influence", "sandwich_covariances", "sandwich_final_covariance"]

#: sightings whose responses are formed at a time, for six columns (with ``k`` columns ``6 / k`` of it: their
#: ``[n, 3, k]`` blocks and temporaries are the sandwich's largest arrays; all at once they would be several
#: hundred MiB at 120 s and 480 Hz)
SIGHTING_CHUNK = 100_000

#: columns of ``G`` formed at a time: bytes of the ``[N, 6, k]`` responses and the ``[N, k, 3]`` track sums per
#: pass (groups are never split; a group larger than this is one pass)
COLUMN_BYTES = 64 * 2**20


def influence(prob, lin, fact, dofs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``G = H^-1 E``: ``(Gx [N, 6, k], Gy [M, k])``, the response of every frame's pose and every global unknown
    to a unit gradient on each of the ``k`` reduced dofs ``dofs`` (separator frames' or globals', in the layout of
    ``fact``). The reduced system gives them directly; each piece's interior follows from its coupling to the
    reduced dofs, ``x_I = -A^-1 C d_R``, by one forward and backward pass on the piece factors (on ``C``'s columns
    or on the ``k`` columns, whichever are fewer)."""
    N = prob.N
    plan = fact.plan
    dofs = np.asarray(dofs, dtype=np.int64)
    k = dofs.size
    E = np.zeros((fact.n_red, k))
    E[dofs, np.arange(k)] = 1.0
    d_red = fact.lu.solve(E)
    nS = plan.nS
    Gx = np.zeros((N, 6, k))
    Gx[plan.sep_frames] = d_red[:nS].reshape(-1, 6, k)
    d_pad = np.vstack([d_red, np.zeros((1, k))])              # row -1: a padding column of C
    for bt, fac in zip(plan.batches, fact.factors):
        C, idx = _full_coupling(lin, bt)                      # [P, m, 6, c], [P, c]
        dR = d_pad[idx]                                       # [P, c, k]
        if k < C.shape[-1]:
            x = _backward(fac, _forward(fac, C @ dR[:, None]))
        else:
            x = _backward(fac, _forward(fac, C)) @ dR[:, None]
        Gx[bt.fr[bt.valid]] = -x[bt.valid]
        del C, x
    return Gx, d_red[nS:]


def final_influence(prob, lin, fact) -> tuple[np.ndarray, np.ndarray]:
    """:func:`influence` of the final pose's six dofs (the final frame is a separator)."""
    return influence(prob, lin, fact, fact.red_index[prob.N - 1] + np.arange(6))


def _responses(prob, st, Gx: np.ndarray, Gy: np.ndarray, rejected, sl: slice | np.ndarray | None = None):
    """Per sighting: ``u = J G`` ``[S, 3, k]`` (the whitened residual's response, sigma = 1 blocks), the solve's
    weights ``w`` ``[S]`` (``1 / sigma^2`` times the robust weight) and the blocks; of the sightings ``sl`` (a
    slice or indices) only where given (the sandwich takes them in chunks, which bounds its memory)."""
    if sl is None:
        sl = slice(0, prob.s_fg.shape[0])
        e, blk = core.sighting_residuals(prob, st, jacobians=True)
    else:
        e, blk = _sighting_blocks(prob, st, sl)
    k = Gx.shape[-1]
    s_fg = prob.s_fg[sl]
    w = core._irls(prob, e, None if rejected is None else rejected[sl], sl)[0]
    fr = prob.fg_i[s_fg]
    g = Gx[fr]                                                    # [S, 6, k]
    u = -hat(blk.lever) @ g[:, :3, :] + g[:, 3:, :]
    Gp = Gy[:3 * prob.n_shape].reshape(prob.n_shape, 3, k)
    u += blk.point_jacobian() @ Gp[prob.s_var[sl]]
    if prob.drift and prob.n_knot and blk.jt is not None:
        kv = prob.knot_slots()[s_fg]
        al = prob.fg_alpha[s_fg]
        off = 3 * prob.n_shape
        Gk = np.vstack([Gy[off:], np.zeros((1, k))])              # row -1: the fixed knot 0
        dk = (1 - al)[:, None] * Gk[kv[:, 0]] + al[:, None] * Gk[kv[:, 1]]
        u += blk.jt[:, :, None] * dk[:, None, :]
    return u, w, blk


def _sighting_blocks(prob, st, sl: slice | np.ndarray):
    """:func:`._graph_core.sighting_residuals` (with Jacobians) of the sightings ``sl`` only."""
    s_fg = prob.s_fg[sl]
    drift = None
    if prob.drift and prob.n_knot:
        pairs = np.unique(s_fg)
        Ra = fx.drift_rotation(core.drift_at(prob, st.K)[pairs], prob.axis[prob.fg_g[pairs]])
        g = prob.fg_g[s_fg]
        drift = fx.HandDrift(rotation=Ra[np.searchsorted(pairs, s_fg)], centre=prob.centroid[g], axis=prob.axis[g])
    blk = fx.sighting(st.T[prob.fg_i[s_fg]], st.P[prob.s_var[sl]], prob.s_z[sl], 1.0, drift=drift, jacobians=True)
    return blk.e, blk


def _toeplitz_sum(X: np.ndarray, phi: float, spans=None):
    """``sum_ij phi^|i-j| X_i X_j^T`` over axis 0 of ``X`` ``[n, ..., k, a]`` (summed over the rest and ``a``);
    with ``spans`` (``(lo, hi)`` column ranges) only those diagonal blocks, as a list."""
    F = lfilter([1.0], [1.0, -phi], X, axis=0)
    Xm, Fm = _rows(X), _rows(F)
    if spans is None:
        A = Xm @ Fm.T
        return A + A.T - Xm @ Xm.T
    out = []
    for a, b in spans:
        A = Xm[a:b] @ Fm[a:b].T
        out.append(A + A.T - Xm[a:b] @ Xm[a:b].T)
    return out


def _gram(Xm: np.ndarray, spans) -> list[np.ndarray]:
    """The diagonal blocks ``Xm[a:b] Xm[a:b]^T`` of the row matrix ``Xm`` ``[k, r]`` (one per span)."""
    return [Xm[a:b] @ Xm[a:b].T for a, b in spans]


def _groups(labels: np.ndarray, n: int):
    """``(label, indices)`` of each label ``0 .. n-1`` that occurs, indices ascending (one sort, not one scan
    of all sightings per label)."""
    order = np.argsort(labels, kind="stable")
    cuts = np.searchsorted(labels[order], np.arange(n + 1))
    return [(k, order[cuts[k]:cuts[k + 1]]) for k in range(n) if cuts[k + 1] > cuts[k]]


def _rows(X: np.ndarray) -> np.ndarray:
    """``[k, rest]``: the column axis of ``X`` ``[..., k, a]`` first, everything else flattened (sums by BLAS)."""
    return np.moveaxis(X, -2, 0).reshape(X.shape[-2], -1)


def _at_dofs(fact, Gx: np.ndarray, Gy: np.ndarray, dofs: np.ndarray) -> np.ndarray:
    """Rows ``dofs`` (reduced dofs) of ``G = H^-1 E`` ``[k', k]``: ``E_dofs^T H^-1 E``, the model's own marginal."""
    nS = fact.plan.nS
    out = np.empty((dofs.size, Gx.shape[-1]))
    sep = dofs < nS
    fr = fact.plan.sep_frames[dofs[sep] // 6]
    out[sep] = Gx[fr, dofs[sep] % 6]
    out[~sep] = Gy[dofs[~sep] - nS]
    return out


def _column_chunks(groups: list, n_frames: int) -> list[list[int]]:
    """Groups taken together per pass: at most :data:`COLUMN_BYTES` of ``[N, 6 + 3, k]`` arrays, whole groups."""
    k_max = max(6, COLUMN_BYTES // (8 * 9 * max(n_frames, 1)))
    chunks: list[list[int]] = []
    k = 0
    for i, g in enumerate(groups):
        if not chunks or (k + g.size > k_max and k > 0):
            chunks.append([])
            k = 0
        chunks[-1].append(i)
        k += g.size
    return chunks


def sandwich_covariances(prob, st, lin, fact, rejected, model: ErrorModel, groups) -> list[np.ndarray]:
    """The joint covariance of each group of reduced dofs (``[k_g, k_g]``, as :func:`._graph_core.reduced_marginals`
    gives the model's own) under ``model`` (module docstring): e.g. the final pose's six dofs (Pose3 tangent,
    body frame) or a grasp's diode set (object frame). Only the blocks within a group are formed: the sums cost
    ``sum k_g^2`` per sighting, the responses ``sum k_g``. Groups are taken in passes of at most
    :data:`COLUMN_BYTES`; within one, the sightings one track at a time (:func:`_sandwich_pass`)."""
    groups = [np.asarray(g, dtype=np.int64).ravel() for g in groups]
    out: list = [np.zeros((g.size, g.size)) for g in groups]
    for chunk in _column_chunks(groups, prob.N):
        chunk = [i for i in chunk if groups[i].size]
        if not chunk:
            continue
        sizes = np.array([groups[i].size for i in chunk])
        ends = np.cumsum(sizes)
        spans = list(zip((ends - sizes).tolist(), ends.tolist()))
        for i, c in zip(chunk, _sandwich_pass(prob, st, lin, fact, rejected, model,
                                              np.concatenate([groups[i] for i in chunk]), spans)):
            out[i] = c
    return out


def sandwich_final_covariance(prob, st, lin, fact, rejected, model: ErrorModel) -> np.ndarray:
    """The final pose's ``6 x 6`` covariance (Pose3 tangent, body frame) under ``model``
    (:func:`sandwich_covariances` of its six dofs)."""
    dofs = fact.red_index[prob.N - 1] + np.arange(6)
    return sandwich_covariances(prob, st, lin, fact, rejected, model, [dofs])[0]


def _sandwich_pass(prob, st, lin, fact, rejected, model: ErrorModel, dofs: np.ndarray, spans) -> list[np.ndarray]:
    """The diagonal blocks ``spans`` of ``G^T (J^T W Σ W J + H_prior) G`` for the columns ``dofs``.

    ``E^T H^-1 E`` (the model's marginal) less the model's own sightings term ``G^T H_sight G``, plus the errors'
    true one; the sightings one track (a diode of a hand, or an object marker) at a time, in chunks of
    :data:`SIGHTING_CHUNK` ``* 6 / k``: the slow part has no cross-track terms, the wobble's sums are kept per
    grasp, so no per-sighting array of the whole recording is formed."""
    N = prob.N
    Gx, Gy = influence(prob, lin, fact, dofs)
    k = dofs.size
    base = _at_dofs(fact, Gx, Gy, dofs)
    cov = [base[a:b, a:b].copy() for a, b in spans]
    dt = float(np.median(np.diff(prob.t))) if N > 1 else 1.0
    wob = model.wobble > 0 and not prob.drift
    V = ({gi: np.zeros((int(b) - int(a), k)) for gi, (a, b) in enumerate(prob.grasp_range[:prob.n_hand_grasps])}
         if wob else None)
    model_term, white, slow = _track_sums(prob, st, Gx, Gy, rejected, model, dt, spans, V)
    for c, m, w_, s_ in zip(cov, model_term, white, slow):
        c += model.white**2 * w_ + model.slow**2 * s_ - m
    if V is not None:
        phi = float(np.exp(-dt / model.wobble_tau))
        for Vg in V.values():
            if not Vg.any():
                continue
            start = np.sum(phi ** np.arange(Vg.shape[0])[:, None] * Vg, axis=0)  # the OU starts at 0
            for c, t_, (a, b) in zip(cov, _toeplitz_sum(Vg[:, :, None], phi, spans), spans):
                c += model.wobble**2 * (t_ - np.outer(start[a:b], start[a:b]))
    return [0.5 * (c + c.T) for c in cov]


def _track_sums(prob, st, Gx, Gy, rejected, model: ErrorModel, dt: float, spans, V):
    """Per span: the model's sightings term ``G^T H_sight G``, the white and the slow parts' sums (per unit
    variance), summed track by track; the wobble's per-frame responses added into ``V`` (per grasp) if given."""
    k = Gx.shape[-1]
    fr = prob.fg_i[prob.s_fg]
    g_all = prob.fg_g[prob.s_fg]
    phi_b = float(np.exp(-dt / model.tau)) if model.slow > 0 else 0.0
    zero = [np.zeros((b - a, b - a)) for a, b in spans]
    model_term, white, slow = [z.copy() for z in zero], [z.copy() for z in zero], [z.copy() for z in zero]
    chunk = max(1000, SIGHTING_CHUNK * 6 // max(k, 1))
    # a track per diode of each hand and per object marker (grasp_hand 2 + set): the same capture system's errors
    track = prob.grasp_hand[g_all] * core.N_SLOTS + prob.s_slot
    for _t, idx in _groups(track, (2 + prob.n_marker_sets) * core.N_SLOTS):
        f0 = int(fr[idx].min())
        Xt = np.zeros((int(fr[idx].max()) - f0 + 1, k, 3)) if model.slow > 0 else None
        for lo in range(0, idx.size, chunk):
            sel = idx[lo:lo + chunk]
            u, w, blk = _responses(prob, st, Gx, Gy, rejected, sel)
            # the model's own sightings term G^T H_sight G, replaced by the errors' true one
            for acc, blk_sum in zip(model_term, _gram(_rows(np.sqrt(w)[:, None, None] * np.swapaxes(u, 1, 2)), spans)):
                acc += blk_sum
            X = w[:, None, None] * np.einsum("sai,sba->sib", u, st.T[fr[sel], :3, :3])  # world error -> pose
            for acc, blk_sum in zip(white, _gram(_rows(X), spans)):
                acc += blk_sum
            if Xt is not None:
                Xt[fr[sel] - f0] = X
            if V is not None:
                g = g_all[sel]
                j = np.cross(prob.axis[g], blk.lever - prob.centroid[g])
                v = w[:, None] * np.einsum("sai,sa->si", u, j)
                for gi, m in _groups(g, prob.n_hand_grasps):   # the object markers' sets have no hand to wobble
                    np.add.at(V[gi], fr[sel[m]] - int(prob.grasp_range[gi, 0]), v[m])
            del u, w, blk, X
        if Xt is not None:
            for acc, blk_sum in zip(slow, _toeplitz_sum(Xt, phi_b, spans)):
                acc += blk_sum
    return model_term, white, slow
