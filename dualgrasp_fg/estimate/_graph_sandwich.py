"""Covariances under time-correlated errors: the sandwich ``H^-1 (J^T W Σ W J + H_prior) H^-1``, for the final pose
and for each grasp's diode set (from which the contact points' covariances, the GOBBs' margins and the features'
uncertainties follow).

The solve weighs every sighting as an independent measurement (white noise of ``sigma``). Real mocap errors are
not independent: each diode's error has a slowly varying part (a first-order Gauss-Markov process of standard
deviation ``slow`` and correlation time ``tau``) on top of a white part, and a holding hand wobbles about its grasp
(an Ornstein-Uhlenbeck rotation about the grasp's pivot axis, ``wobble`` rad, ``wobble_tau`` s), which moves all of
its diodes together. The information ``H`` then overstates what the data know: at 120 Hz and ``tau = 1 s`` a diode's
slow error is counted 240 times over. The estimate itself stays unbiased; the covariance of any group of unknowns
(columns ``E``) is

    Cov = G^T (J^T W Σ W J + H_prior) G,      G = H^-1 E,

with ``Σ`` the errors' true covariance (block Toeplitz in time per diode track and per grasp; an object marker
is a track of its own with the diodes' white and slow parts — the same capture system — and no wobble) and ``W`` the solve's
own (IRLS) weights. With ``Σ = sigma^2 I`` it is the model's marginal ``(H^-1)_EE``.

Linear in the data's size for a fixed number of columns: ``G`` at the separator frames and the globals is the
reduced system's solution (one solve with ``k`` right-hand sides on the factorisation the solve already has), and
each sighting's response is linear in the reduced dofs its *segment* (a piece's interior, or a separator frame)
couples to, ``u_s = Phi_s d``. The sums are therefore formed once per segment as small forms in those dofs
(:func:`_segments`) and each group's block follows from ``d`` (:func:`_sum_segments`); the Toeplitz sums within a
segment come from first-order recursions along each track (``sum_ij phi^|i-j| X_i X_j^T`` from the forward filter
``F_i = phi F_{i-1} + X_i``), those between segments from running sums in time. Only the blocks within a group
are formed: the diode sets' cross-covariances between grasps are not.
"""

from __future__ import annotations

import dataclasses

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


def _responses(prob, st, Gx: np.ndarray | None, Gy: np.ndarray, rejected, sl: slice | np.ndarray | None = None,
               g: np.ndarray | None = None):
    """Per sighting: ``u = J G`` ``[S, 3, k]`` (the whitened residual's response, sigma = 1 blocks), the solve's
    weights ``w`` ``[S]`` (``1 / sigma^2`` times the robust weight) and the blocks; of the sightings ``sl`` (a
    slice or indices) only where given. ``g`` ``[S, 6, k]``: the sightings' poses' response, if not ``Gx`` at
    their frames (a segment's, :func:`_segment`)."""
    if sl is None:
        sl = slice(0, prob.s_fg.shape[0])
        e, blk = core.sighting_residuals(prob, st, jacobians=True)
    else:
        e, blk = _sighting_blocks(prob, st, sl)
    k = Gy.shape[-1]
    s_fg = prob.s_fg[sl]
    w = core._irls(prob, e, None if rejected is None else rejected[sl], sl)[0]
    if g is None:
        g = np.asarray(Gx)[prob.fg_i[s_fg]]                       # [S, 6, k]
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


def _toeplitz_sum(X: np.ndarray, phi: float) -> np.ndarray:
    """``sum_ij phi^|i-j| X_i X_j^T`` over axis 0 of ``X`` ``[n, ..., k, a]`` (summed over the rest and ``a``)."""
    A, Xm = _toeplitz_half(X, phi)
    return A + A.T - Xm @ Xm.T


def _toeplitz_half(X: np.ndarray, phi: float) -> tuple[np.ndarray, np.ndarray]:
    """``(sum_i X_i F_i^T, X as rows)`` with ``F_i = phi F_{i-1} + X_i`` (the forward filter): the double sum is
    ``A + A^T - X X^T``."""
    F = lfilter([1.0], [1.0, -phi], X, axis=0)
    Xm = _rows(X)
    return Xm @ _rows(F).T, Xm


def _groups(labels: np.ndarray, n: int):
    """``(label, indices)`` of each label ``0 .. n-1`` that occurs, indices ascending (one sort, not one scan
    of all sightings per label)."""
    order = np.argsort(labels, kind="stable")
    cuts = np.searchsorted(labels[order], np.arange(n + 1))
    return [(k, order[cuts[k]:cuts[k + 1]]) for k in range(n) if cuts[k + 1] > cuts[k]]


def _rows(X: np.ndarray) -> np.ndarray:
    """``[k, rest]``: the column axis of ``X`` ``[..., k, a]`` first, everything else flattened (sums by BLAS)."""
    return np.moveaxis(X, -2, 0).reshape(X.shape[-2], -1)


@dataclasses.dataclass
class _Segment:
    """A piece's interior frames or one separator frame, with what the sandwich needs of its sightings, in terms
    of the reduced dofs ``idx`` it couples to (the response of its sightings to any right-hand side is linear in
    those: ``u_s = Phi_s d_red[idx]``)."""

    lo: int                 # frames lo .. hi-1
    hi: int
    idx: np.ndarray         # [c] reduced dofs (-1: padding)
    M: np.ndarray           # [c, c] the segment's own terms: white less the model's, slow and wobble inside it
    slow: list              # (track, a [c, 3], b [c, 3]): phi-weighted sums towards its last / from its first frame
    wobble: list            # (grasp, a [c], b [c])


def _segment(prob, st, rejected, model: ErrorModel, phi_b: float, phi_w: float, lo: int, hi: int,
             idx: np.ndarray, sel: np.ndarray, g: np.ndarray) -> _Segment:
    """:class:`_Segment` of frames ``lo .. hi-1`` from its sightings ``sel`` and their poses' response ``g``
    ``[n, 6, c]`` to the reduced dofs ``idx`` (the globals' response is the unit selection)."""
    nS = 6 * int(prob.sep.sum())
    c = idx.size
    if sel.size == 0:
        return _Segment(lo=lo, hi=hi, idx=idx, M=np.zeros((c, c)), slow=[], wobble=[])
    Gy = np.zeros((prob.M, c))
    glob = np.flatnonzero(idx >= nS)
    Gy[idx[glob] - nS, glob] = 1.0
    u, w, blk = _responses(prob, st, None, Gy, rejected, sel, g=g)
    fr = prob.fg_i[prob.s_fg[sel]]
    # the errors' white part less the model's own sightings term; and the slow part's own-lag term, X_s X_s^T =
    # w^2 u^T u (the Toeplitz sum's diagonal, taken out of its A + A^T below)
    cw = (model.white**2 - (model.slow**2 if phi_b > 0 else 0.0)) * w**2 - w
    U = u.reshape(-1, c)
    M = (np.repeat(cw, 3)[:, None] * U).T @ U
    slow: list = []
    wob: list = []
    n = hi - lo
    if phi_b > 0:
        X = w[:, None, None] * (np.swapaxes(u, 1, 2) @ np.swapaxes(st.T[fr, :3, :3], 1, 2))  # world error
        track = prob.grasp_hand[prob.fg_g[prob.s_fg[sel]]] * core.N_SLOTS + prob.s_slot[sel]
        back = phi_b ** np.arange(n)
        tracks, pos = np.unique(track, return_inverse=True)
        Xt = np.zeros((c, tracks.size, 3, n))                     # the segment's tracks side by side, time last
        Xt[:, pos, :, fr - lo] = X
        F = lfilter([1.0], [1.0, -phi_b], Xt, axis=-1)
        A = Xt.reshape(c, -1) @ F.reshape(c, -1).T                # sum_i X_i F_i^T (its diagonal is in cw)
        M += model.slow**2 * (A + A.T)
        a_, b_ = Xt @ back[::-1], Xt @ back                       # [c, tracks, 3]
        slow = [(int(t), a_[:, i], b_[:, i]) for i, t in enumerate(tracks)]
    if phi_w > 0:
        gs = prob.fg_g[prob.s_fg[sel]]
        j = np.cross(prob.axis[gs], blk.lever - prob.centroid[gs])
        v = w[:, None] * (np.swapaxes(u, 1, 2) @ j[:, :, None])[:, :, 0]
        back = phi_w ** np.arange(n)
        hand = gs < prob.n_hand_grasps                     # the object markers' sets have no hand to wobble
        hs, pos = np.unique(gs[hand], return_inverse=True)
        Vg = np.zeros((c, hs.size, n))                            # time last
        np.add.at(Vg.transpose(1, 2, 0), (pos, fr[hand] - lo), v[hand])   # (a view: adds into Vg)
        F = lfilter([1.0], [1.0, -phi_w], Vg, axis=-1)
        Vm = Vg.reshape(c, -1)
        A = Vm @ F.reshape(c, -1).T
        M += model.wobble**2 * (A + A.T - Vm @ Vm.T)
        a_, b_ = Vg @ back[::-1], Vg @ back                       # [c, grasps]
        wob = [(int(h), a_[:, i], b_[:, i]) for i, h in enumerate(hs)]
    return _Segment(lo=lo, hi=hi, idx=idx, M=0.5 * (M + M.T), slow=slow, wobble=wob)


def _segments(prob, st, lin, fact, rejected, model: ErrorModel, phi_b: float, phi_w: float) -> list[_Segment]:
    """Every piece (its interior's response to its reduced dofs, ``-A^-1 C``, from the piece factors) and every
    separator frame as a :class:`_Segment`, in time order."""
    plan = fact.plan
    fr_all = prob.fg_i[prob.s_fg]
    order = np.argsort(fr_all, kind="stable")
    fs = fr_all[order]

    def sightings(lo: int, hi: int) -> np.ndarray:
        return order[np.searchsorted(fs, lo):np.searchsorted(fs, hi)]

    out = []
    for bt, fac in zip(plan.batches, fact.factors):
        C, idx = _full_coupling(lin, bt)
        Xc = _backward(fac, _forward(fac, C))              # [P, m, 6, c]
        del C
        for q in range(bt.fr.shape[0]):
            lo, n = int(bt.a[q]), int(bt.n[q])
            sel = sightings(lo, lo + n)
            out.append(_segment(prob, st, rejected, model, phi_b, phi_w, lo, lo + n, idx[q], sel,
                                -Xc[q][fr_all[sel] - lo]))
        del Xc
    six = np.arange(6)
    for f in plan.sep_frames:
        sel = sightings(int(f), int(f) + 1)
        pairs = slice(np.searchsorted(prob.fg_i, f), np.searchsorted(prob.fg_i, f, side="right"))
        cols = np.unique(lin.Bcols[pairs])
        idx = np.concatenate([fact.red_index[f] + six, plan.nS + cols[cols >= 0]])
        g = np.zeros((sel.size, 6, idx.size))
        g[:, six, six] = 1.0
        out.append(_segment(prob, st, rejected, model, phi_b, phi_w, int(f), int(f) + 1, idx, sel, g))
    out.sort(key=lambda sg: sg.lo)
    return out


def _column_chunks(groups: list, n_red: int) -> list[list[int]]:
    """Groups taken together: at most :data:`COLUMN_BYTES` of ``[n_red, k]`` responses (each group padded to the
    largest one's width), whole groups."""
    k_max = max(6, COLUMN_BYTES // (8 * max(n_red, 1)))
    chunks: list[list[int]] = []
    width = 0
    for i, g in enumerate(groups):
        w = max(width, g.size)
        if not chunks or (w * (len(chunks[-1]) + 1) > k_max and chunks[-1]):
            chunks.append([])
            w = g.size
        chunks[-1].append(i)
        width = w
    return chunks


def sandwich_covariances(prob, st, lin, fact, rejected, model: ErrorModel, groups) -> list[np.ndarray]:
    """The joint covariance of each group of reduced dofs (``[k_g, k_g]``, as :func:`._graph_core.reduced_marginals`
    gives the model's own) under ``model`` (module docstring): e.g. the final pose's six dofs (Pose3 tangent,
    body frame) or a grasp's diode set (object frame).

    Every sighting's response is linear in the reduced dofs its segment couples to (a piece's interior, or one
    separator frame): ``u_s = Phi_s d``, ``d = S^-1 E`` the reduced system's solution. So the sums are formed once
    per segment as ``[c, c]`` forms in those dofs, whatever the columns (:func:`_segments`), and each group's
    block is ``sum d^T M d`` plus the slow part's and the wobble's cross-segment terms, by first-order recursions
    in time (:func:`_sum_segments`). Only the blocks within a group are formed (all groups at once, each padded
    to the widest)."""
    groups = [np.asarray(g, dtype=np.int64).ravel() for g in groups]
    out: list = [np.zeros((g.size, g.size)) for g in groups]
    N = prob.N
    dt = float(np.median(np.diff(prob.t))) if N > 1 else 1.0
    phi_b = float(np.exp(-dt / model.tau)) if model.slow > 0 else 0.0
    phi_w = float(np.exp(-dt / model.wobble_tau)) if model.wobble > 0 and not prob.drift else 0.0
    segs = _segments(prob, st, lin, fact, rejected, model, phi_b, phi_w)
    for chunk in _column_chunks(groups, fact.n_red):
        chunk = [i for i in chunk if groups[i].size]
        if not chunk:
            continue
        w = max(groups[i].size for i in chunk)
        E = np.zeros((fact.n_red, len(chunk), w))
        dofs = np.full((len(chunk), w), -1)
        for q, i in enumerate(chunk):
            E[groups[i], q, np.arange(groups[i].size)] = 1.0
            dofs[q, :groups[i].size] = groups[i]
        d = fact.lu.solve(E.reshape(fact.n_red, -1)).reshape(fact.n_red, len(chunk), w)
        covs = _sum_segments(prob, segs, d, dofs, model, phi_b, phi_w)
        for q, i in enumerate(chunk):
            out[i] = covs[q, :groups[i].size, :groups[i].size]
    return out


def _sum_segments(prob, segs: list[_Segment], d: np.ndarray, dofs: np.ndarray, model: ErrorModel,
                  phi_b: float, phi_w: float) -> np.ndarray:
    """The groups' blocks ``[G, w, w]`` of the sandwich for the columns ``d = S^-1 E`` ``[n_red, G, w]`` (group
    ``q``'s unit columns at its reduced dofs ``dofs[q]``, -1 padding; time-ordered ``segs``): the model's
    marginal ``d[dofs]``, each segment's ``d^T M d``, and between segments the slow part per track and the wobble
    per grasp (``sum_{i<j} phi^(j-i) X_i X_j^T = sum phi^gap a b^T``, a running sum of the earlier segments'
    ``a``), the wobble's start at 0 last."""
    n_red, G, w = d.shape
    d_pad = np.concatenate([d, np.zeros((1, G, w))])
    q = np.arange(G)
    cov = d_pad[dofs, q[:, None], :]                              # [G, w, w]: each group's rows at its own dofs
    run_b: dict = {}    # track -> (frame, running sum [G, w, 3])
    run_w: dict = {}    # grasp -> (frame, running sum [G, w])
    start: dict = {}    # grasp -> sum phi^(t - t0) v_t [G, w]
    for sg in segs:
        D = d_pad[sg.idx]                                         # [c, G, w]
        Dg = np.moveaxis(D, 0, 2)                                 # [G, w, c]
        cov += Dg @ np.swapaxes(Dg @ sg.M, 1, 2)                  # D^T M D per group (M symmetric)
        for t, a_, b_ in sg.slow:
            bk = np.tensordot(D, b_, axes=(0, 0))                 # [G, w, 3]
            f, R = run_b.get(t, (sg.lo, None))
            if R is not None:
                A = (phi_b ** (sg.lo - f) * R) @ np.swapaxes(bk, 1, 2)
                cov += model.slow**2 * (A + np.swapaxes(A, 1, 2))
                R = phi_b ** (sg.hi - 1 - f) * R
            run_b[t] = (sg.hi - 1, np.tensordot(D, a_, axes=(0, 0)) + (0.0 if R is None else R))
        for h, a_, b_ in sg.wobble:
            bk = np.tensordot(D, b_, axes=(0, 0))                 # [G, w]
            start[h] = start.get(h, 0.0) + phi_w ** (sg.lo - int(prob.grasp_range[h, 0])) * bk
            f, R = run_w.get(h, (sg.lo, None))
            if R is not None:
                A = (phi_w ** (sg.lo - f) * R)[:, :, None] * bk[:, None, :]
                cov += model.wobble**2 * (A + np.swapaxes(A, 1, 2))
                R = phi_w ** (sg.hi - 1 - f) * R
            run_w[h] = (sg.hi - 1, np.tensordot(D, a_, axes=(0, 0)) + (0.0 if R is None else R))
    for s0 in start.values():                                     # the OU starts at 0 at the grasp's start
        cov -= model.wobble**2 * s0[:, :, None] * s0[:, None, :]
    return 0.5 * (cov + np.swapaxes(cov, 1, 2))


def sandwich_final_covariance(prob, st, lin, fact, rejected, model: ErrorModel) -> np.ndarray:
    """The final pose's ``6 x 6`` covariance (Pose3 tangent, body frame) under ``model``
    (:func:`sandwich_covariances` of its six dofs)."""
    dofs = fact.red_index[prob.N - 1] + np.arange(6)
    return sandwich_covariances(prob, st, lin, fact, rejected, model, [dofs])[0]
