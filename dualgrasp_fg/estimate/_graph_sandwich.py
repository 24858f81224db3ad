"""Covariances under time-correlated errors: the sandwich ``H^-1 (J^T W Σ W J + H_prior) H^-1``, for the final pose
and for each grasp's diode set (from which the contact points' covariances, the GOBBs' margins and the features'
uncertainties follow).

The solve weighs every sighting as an independent measurement (white noise of ``sigma``, at its series weight
``Problem.s_weight`` where it has one: ``W`` holds both). Real mocap errors are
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
are formed: the diode sets' cross-covariances between grasps are not. With a group per grasp, forming ``d`` and
passing it over every segment grows with the square of the length; :mod:`._graph_sandwich_band` takes the same
sums along the reduced system's band in time order, for every group at once, and is used wherever it applies.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.signal import lfilter

from ..geometry import hat
from . import _graph_core as core
from . import factors as fx
from ._graph_params import ErrorModel
from ._graph_sandwich_band import band_sandwich
from ._graph_solve import PieceFactor, _backward, _forward, _full_coupling

__all__ = ["influence", "final_influence", "sandwich_covariances", "sandwich_final_covariance"]

#: sightings whose responses are formed at a time, for six columns (with ``k`` columns ``6 / k`` of it: their
#: ``[n, 3, k]`` blocks and temporaries are the sandwich's largest arrays; all at once they would be several
#: hundred MiB at 120 s and 480 Hz)
SIGHTING_CHUNK = 100_000

#: pieces of a batch whose responses ``-A^-1 C`` are formed at a time (each worker thread holds its batch's ``C``
#: and this many pieces' substitutions: with all of a batch at once, two threads doubled the sandwich's memory)
PIECES_AT_ONCE = 8

#: columns of ``d = S^-1 E`` formed at a time: bytes of the ``[n_red, k]`` solution kept through a pass's sums
#: (while it is formed, the right-hand sides or SuperLU's own output as well: about twice this). Groups are
#: never split; a group larger than this is one pass. Every pass runs over every segment, so fewer, wider passes
#: are faster on long recordings.
COLUMN_BYTES = 128 * 2**20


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
    slow: tuple             # (tracks [t], a [t, 3, c], b [t, 3, c]): phi-weighted sums towards its last / from its
                            # first frame, per track
    wobble: tuple           # (grasps [h], a [h, c], b [h, c]), the same per holding grasp


def _no_terms(c: int, dims: tuple[int, ...]) -> tuple:
    """An empty ``(keys, a, b)`` of :class:`_Segment`'s cross-segment terms (no track or grasp seen)."""
    return (np.zeros(0, np.int64), np.zeros((0,) + dims + (c,)), np.zeros((0,) + dims + (c,)))


def _segment(prob, st, rejected, model: ErrorModel, phi_b: float, phi_w: float, lo: int, hi: int,
             idx: np.ndarray, sel: np.ndarray, g: np.ndarray) -> _Segment:
    """:class:`_Segment` of frames ``lo .. hi-1`` from its sightings ``sel`` and their poses' response ``g``
    ``[n, 6, c]`` to the reduced dofs ``idx`` (the globals' response is the unit selection)."""
    nS = 6 * int(prob.sep.sum())
    c = idx.size
    if sel.size == 0:
        return _Segment(lo=lo, hi=hi, idx=idx, M=np.zeros((c, c)), slow=_no_terms(c, (3,)), wobble=_no_terms(c, ()))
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
    slow, wob = _no_terms(c, (3,)), _no_terms(c, ())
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
        slow = (tracks, np.moveaxis(a_, 0, -1), np.moveaxis(b_, 0, -1))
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
        wob = (hs, a_.T, b_.T)
    return _Segment(lo=lo, hi=hi, idx=idx, M=0.5 * (M + M.T), slow=slow, wobble=wob)


def _ar1(Z: np.ndarray, phi: float, in_place: bool = False) -> np.ndarray:
    """``F_i = phi F_{i-1} + Z_i`` along axis 0 of ``Z`` (the forward filter of :func:`_toeplitz_half`), one frame
    at a time over the rest of the axes at once (the same sums as ``lfilter``, in the same order); ``in_place``:
    into ``Z`` itself (the sandwich's largest arrays are a piece's ``[frame, track, 3, c]``)."""
    F = Z if in_place else Z.copy()
    tmp = np.empty_like(F[0]) if F.shape[0] else None
    for i in range(1, F.shape[0]):
        np.multiply(F[i - 1], phi, out=tmp)
        F[i] += tmp
    return F


def _segment_rigid(prob, st, w_all: np.ndarray, model: ErrorModel, phi_b: float, phi_w: float, lo: int, hi: int,
                   idx: np.ndarray, sel: np.ndarray, gx: np.ndarray) -> _Segment | None:
    """:func:`_segment` for rigid grasps (no drift knots), from the poses' response ``gx`` ``[n, 6, c]`` per frame
    (not per sighting) and every sighting's weight ``w_all`` ``[S]``: the same sums, formed in the world's axes on
    a dense ``[frame, track]`` layout (a track unseen in a frame has weight 0) with one product for the white
    part and the slow part's Toeplitz sum together.

    A sighting's whitened response in the world's axes is ``Y = R u = R g_t + (R g_r) x (R p) + R E`` (``E`` the
    unit columns of its diode), so ``M = Y^T K + K^T Y`` with ``K = cw Y / 2 + slow^2 w F``, ``F`` the track's
    forward filter of ``X = w Y`` (``u^T u = Y^T Y``: the white part does not depend on the axes). None where a
    track has two sightings in one frame (the caller then takes the general path)."""
    nS = 6 * int(prob.sep.sum())
    c, n = idx.size, hi - lo
    if sel.size == 0:
        return _Segment(lo=lo, hi=hi, idx=idx, M=np.zeros((c, c)), slow=_no_terms(c, (3,)), wobble=_no_terms(c, ()))
    s_fg = prob.s_fg[sel]
    fl = prob.fg_i[s_fg] - lo
    gs = prob.fg_g[s_fg]
    tracks, pos = np.unique(prob.grasp_hand[gs] * core.N_SLOTS + prob.s_slot[sel], return_inverse=True)
    nt = tracks.size
    if np.unique(fl * nt + pos).size < sel.size:
        return None    # two sightings of one track in a frame (two grasps of a hand at once): the general path
    R = st.T[lo:hi, :3, :3]
    Gw = np.concatenate([R @ gx[:, :3], R @ gx[:, 3:]], axis=1)            # [n, 6, c] the poses' response, world
    p = st.P[prob.s_var[sel]]
    qw = np.zeros((n, nt, 3))
    qw[fl, pos] = np.einsum("sij,sj->si", R[fl], p)                        # the lever arms, world axes
    W = np.zeros((n, nt))
    W[fl, pos] = w_all[sel]
    Lw = np.zeros((n, nt, 3, 6))                                            # [-[R p]x, I] per frame and track
    Lw[..., 0, 1], Lw[..., 0, 2] = qw[..., 2], -qw[..., 1]
    Lw[..., 1, 0], Lw[..., 1, 2] = -qw[..., 2], qw[..., 0]
    Lw[..., 2, 0], Lw[..., 2, 1] = qw[..., 1], -qw[..., 0]
    Lw[..., 3:] = np.eye(3)
    Y = (Lw.reshape(n, 3 * nt, 6) @ Gw).reshape(n, nt, 3, c)              # R g_t + (R g_r) x (R p)
    col = np.full(int(idx.max(initial=-1)) + 2, -1)
    col[idx[idx >= 0]] = np.flatnonzero(idx >= 0)
    for k in range(3):                                                      # the diode's own columns, R E
        dof = nS + 3 * prob.s_var[sel] + k
        ck = np.where(dof < col.size - 1, col[np.minimum(dof, col.size - 1)], -1)
        ok = ck >= 0
        Y[fl[ok], pos[ok], :, ck[ok]] += R[fl[ok], :, k]
    cw = (model.white**2 - (model.slow**2 if phi_b > 0 else 0.0)) * W**2 - W
    K = (0.5 * cw)[:, :, None, None] * Y
    slow, wob = _no_terms(c, (3,)), _no_terms(c, ())
    if phi_b > 0:
        X = W[:, :, None, None] * Y
        back = phi_b ** np.arange(n)
        slow = (tracks, np.tensordot(back[::-1], X, axes=(0, 0)), np.tensordot(back, X, axes=(0, 0)))
        F = _ar1(X, phi_b, in_place=True)                                   # X is F from here
        F *= W[:, :, None, None]
        F *= model.slow**2
        K += F
        del X, F
    Yf = Y.reshape(-1, c)
    M = Yf.T @ K.reshape(-1, c)
    M = M + M.T
    if phi_w > 0:
        M_w, wob = _wobble_rigid(prob, st, R, Y, W, fl, pos, gs, sel, phi_w, n, c)
        M += model.wobble**2 * M_w
    return _Segment(lo=lo, hi=hi, idx=idx, M=0.5 * (M + M.T), slow=slow, wobble=wob)


def _wobble_rigid(prob, st, R, Y, W, fl, pos, gs, sel, phi_w: float, n: int, c: int):
    """The wobble's part of :func:`_segment_rigid`: ``(Toeplitz sum [c, c], (grasps, a, b))`` of
    ``v = w Y . (R j)``, ``j = u_g x (p - c_g)``, summed per holding grasp (the object markers' sets do not
    wobble)."""
    hand = gs < prob.n_hand_grasps
    j = np.cross(prob.axis[gs], st.P[prob.s_var[sel]] - prob.centroid[gs])
    jw = np.zeros(W.shape + (3,))
    jw[fl[hand], pos[hand]] = np.einsum("sij,sj->si", R[fl[hand]], j[hand])
    v = np.einsum("ftkc,ftk->ftc", Y, W[:, :, None] * jw)                   # [n, t, c]
    hs, hpos = np.unique(gs[hand], return_inverse=True)
    Vg = np.zeros((hs.size, n, c))
    np.add.at(Vg, (hpos, fl[hand]), v[fl[hand], pos[hand]])
    F = np.moveaxis(_ar1(np.moveaxis(Vg, 1, 0), phi_w), 0, 1)
    Vm = Vg.reshape(-1, c)
    A = Vm.T @ F.reshape(-1, c)
    back = phi_w ** np.arange(n)
    return A + A.T - Vm.T @ Vm, (hs, Vg.transpose(0, 2, 1) @ back[::-1], Vg.transpose(0, 2, 1) @ back)


def _segments(prob, st, lin, fact, rejected, model: ErrorModel, phi_b: float, phi_w: float) -> list[_Segment]:
    """Every piece (its interior's response to its reduced dofs, ``-A^-1 C``, from the piece factors) and every
    separator frame as a :class:`_Segment`, in time order; rigid grasps by :func:`_segment_rigid` (each batch of
    pieces in one of the solve's worker threads), drift knots by :func:`_segment`."""
    plan = fact.plan
    fr_all = prob.fg_i[prob.s_fg]
    order = np.argsort(fr_all, kind="stable")
    fs = fr_all[order]
    rigid = not (prob.drift and prob.n_knot)
    w_all = core._irls(prob, core.sighting_errors(prob, st), rejected)[0] if rigid else np.zeros(0)

    def sightings(lo: int, hi: int) -> np.ndarray:
        return order[np.searchsorted(fs, lo):np.searchsorted(fs, hi)]

    def one(lo: int, hi: int, idx: np.ndarray, gx: np.ndarray) -> _Segment:
        sel = sightings(lo, hi)
        sg = _segment_rigid(prob, st, w_all, model, phi_b, phi_w, lo, hi, idx, sel, gx) if rigid else None
        if sg is not None:
            return sg
        return _segment(prob, st, rejected, model, phi_b, phi_w, lo, hi, idx, sel, gx[fr_all[sel] - lo])

    def batch(k: int) -> list[_Segment]:
        bt, fac = plan.batches[k], fact.factors[k]
        C, idx = _full_coupling(lin, bt)
        segs = []
        for p0 in range(0, bt.fr.shape[0], PIECES_AT_ONCE):        # the pieces are independent
            sub = slice(p0, p0 + PIECES_AT_ONCE)
            f_sub = PieceFactor(Li=fac.Li[sub], L1=fac.L1[sub], L2=fac.L2[sub])
            Xc = _backward(f_sub, _forward(f_sub, C[sub]))         # [p, m, 6, c]
            segs += [one(int(bt.a[q]), int(bt.a[q] + bt.n[q]), idx[q], -Xc[q - p0][:int(bt.n[q])])
                     for q in range(p0, min(p0 + PIECES_AT_ONCE, bt.fr.shape[0]))]
            del Xc
        return segs

    def separators(_: int) -> list[_Segment]:
        six = np.arange(6)
        seps = []
        for f in plan.sep_frames:
            pairs = slice(np.searchsorted(prob.fg_i, f), np.searchsorted(prob.fg_i, f, side="right"))
            cols = np.unique(lin.Bcols[pairs])
            idx = np.concatenate([fact.red_index[f] + six, plan.nS + cols[cols >= 0]])
            g = np.zeros((1, 6, idx.size))
            g[0, six, six] = 1.0
            seps.append(one(int(f), int(f) + 1, idx, g))
        return seps

    jobs = [batch] * len(plan.batches) + [separators]
    ks = range(len(jobs))
    parts = list(core._pool().map(lambda k: jobs[k](k), ks)) if core._THREADS > 1 else [jobs[k](k) for k in ks]
    out = [sg for part in parts for sg in part]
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


def sandwich_covariances(prob, st, lin, fact, rejected, model: ErrorModel, groups,
                         band: bool | None = None) -> list[np.ndarray]:
    """The joint covariance of each group of reduced dofs (``[k_g, k_g]``, as :func:`._graph_core.reduced_marginals`
    gives the model's own) under ``model`` (module docstring): e.g. the final pose's six dofs (Pose3 tangent,
    body frame) or a grasp's diode set (object frame).

    Every sighting's response is linear in the reduced dofs its segment couples to (a piece's interior, or one
    separator frame): ``u_s = Phi_s d``, ``d = S^-1 E`` the reduced system's solution. So the sums are formed once
    per segment as ``[c, c]`` forms in those dofs, whatever the columns (:func:`_segments`), and each group's
    block is ``sum d^T M d`` plus the slow part's and the wobble's cross-segment terms, by first-order recursions
    in time. Those sums are taken along the reduced system's band in time order for all groups at once
    (:func:`._graph_sandwich_band.band_sandwich`: linear in the length) where that is the cheaper (``band`` None,
    the default) or wherever it applies (True); the groups it does not take, or all with ``band`` False, from
    their columns ``d`` (:func:`_sum_segments`: a pass over every segment per group, each group padded to the
    widest of its pass)."""
    groups = [np.asarray(g, dtype=np.int64).ravel() for g in groups]
    out: list = [np.zeros((g.size, g.size)) for g in groups]
    N = prob.N
    dt = float(np.median(np.diff(prob.t))) if N > 1 else 1.0
    phi_b = float(np.exp(-dt / model.tau)) if model.slow > 0 else 0.0
    phi_w = float(np.exp(-dt / model.wobble_tau)) if model.wobble > 0 and not prob.drift else 0.0
    segs = _segments(prob, st, lin, fact, rejected, model, phi_b, phi_w)
    done = ([None] * len(groups) if band is False
            else band_sandwich(prob, segs, fact, model, phi_b, phi_w, groups, force=bool(band)))
    for i, C in enumerate(done):
        if C is not None:
            out[i] = C
    # by width, so that a pass pads each group to about its own width (each frame's six columns are not padded
    # to a diode set's 24)
    todo = sorted((i for i, C in enumerate(done) if C is None), key=lambda i: groups[i].size)
    for chunk in _column_chunks([groups[i] for i in todo], fact.n_red):
        chunk = [todo[i] for i in chunk if groups[todo[i]].size]
        if not chunk:
            continue
        w = max(groups[i].size for i in chunk)
        E = np.zeros((fact.n_red, len(chunk), w))
        dofs = np.full((len(chunk), w), -1)
        for q, i in enumerate(chunk):
            E[groups[i], q, np.arange(groups[i].size)] = 1.0
            dofs[q, :groups[i].size] = groups[i]
        # SuperLU gives the solution in column order; the sums gather its rows, so it is made row-major once, the
        # right-hand sides freed first (two copies of a pass at a time, and the solution alone through the sums)
        x = fact.lu.solve(E.reshape(fact.n_red, -1))
        del E
        d = np.ascontiguousarray(x.reshape(fact.n_red, len(chunk), w))
        del x
        covs = _sum_halves(prob, segs, d, dofs, model, phi_b, phi_w)
        for q, i in enumerate(chunk):
            out[i] = covs[q, :groups[i].size, :groups[i].size]
    return out


def _sum_halves(prob, segs: list[_Segment], d: np.ndarray, dofs: np.ndarray, model: ErrorModel,
                phi_b: float, phi_w: float) -> np.ndarray:
    """:func:`_sum_segments` of the groups in two halves, one per worker thread (each group's blocks are its own
    sums: the same numbers), on views of ``d`` (not copies)."""
    G = d.shape[1]
    if core._THREADS < 2 or G < 4:
        return _sum_segments(prob, segs, d, dofs, model, phi_b, phi_w)
    h = G // 2
    parts = core._pool().map(lambda sl: _sum_segments(prob, segs, d[:, sl], dofs[sl], model, phi_b, phi_w),
                             (slice(0, h), slice(h, G)))
    return np.concatenate(list(parts))


def _sum_segments(prob, segs: list[_Segment], d: np.ndarray, dofs: np.ndarray, model: ErrorModel,
                  phi_b: float, phi_w: float) -> np.ndarray:
    """The groups' blocks ``[G, w, w]`` of the sandwich for the columns ``d = S^-1 E`` ``[n_red, G, w]`` (group
    ``q``'s unit columns at its reduced dofs ``dofs[q]``, -1 padding; time-ordered ``segs``): the model's
    marginal ``d[dofs]``, each segment's ``d^T M d``, and between segments the slow part per track and the wobble
    per grasp (``sum_{i<j} phi^(j-i) X_i X_j^T = sum phi^gap a b^T``, a running sum of the earlier segments'
    ``a``, all tracks of a segment at once), the wobble's start at 0 last."""
    n_red, G, w = d.shape
    q = np.arange(G)
    cov = _rows_at(d, dofs, q[:, None])                           # [G, w, w]: each group's rows at its own dofs
    n_tracks = core.N_SLOTS * (int(np.max(prob.grasp_hand, initial=1)) + 1)
    run_b = np.zeros((n_tracks, 3, G * w))                        # per track: the running sum, at frame last_b
    last_b = np.full(n_tracks, -1, dtype=np.int64)
    run_w = np.zeros((prob.n_grasps, G * w))
    last_w = np.full(prob.n_grasps, -1, dtype=np.int64)
    start = np.zeros((prob.n_grasps, G * w))                      # sum phi^(t - t0) v_t per grasp
    for sg in segs:
        D = _rows_at(d, sg.idx).reshape(sg.idx.size, G * w)       # [c, G w]
        Dg = np.moveaxis(D.reshape(-1, G, w), 0, 2)               # [G, w, c]
        cov += Dg @ np.swapaxes(Dg @ sg.M, 1, 2)                  # D^T M D per group (M symmetric)
        tr, a_, b_ = sg.slow
        if tr.size:
            cov += model.slow**2 * _cross_terms(run_b, last_b, tr, _flat_product(a_, D), _flat_product(b_, D), phi_b,
                                                sg.lo, sg.hi, G, w)
        gr, a_, b_ = sg.wobble
        if gr.size:
            bk = b_ @ D                                           # [h, G w]
            start[gr] += (phi_w ** (sg.lo - prob.grasp_range[gr, 0]))[:, None] * bk
            cov += model.wobble**2 * _cross_terms(run_w, last_w, gr, a_ @ D, bk, phi_w, sg.lo, sg.hi, G, w)
    s0 = start.reshape(-1, G, w)                                  # the OU starts at 0 at the grasp's start
    cov -= model.wobble**2 * np.einsum("hgi,hgj->gij", s0, s0)
    return 0.5 * (cov + np.swapaxes(cov, 1, 2))


def _rows_at(d: np.ndarray, idx: np.ndarray, *more) -> np.ndarray:
    """``d[idx, *more]`` with the rows of padding indices (-1) zero: a gather of those rows alone (no padded copy
    of the whole of ``d``)."""
    out = d[(np.maximum(idx, 0),) + more]
    out[idx < 0] = 0.0
    return out


def _flat_product(a: np.ndarray, D: np.ndarray) -> np.ndarray:
    """``a @ D`` for ``a`` ``[..., c]`` and ``D`` ``[c, n]`` as one matrix product (a broadcast ``matmul`` over the
    leading axes is several times slower)."""
    return (a.reshape(-1, a.shape[-1]) @ D).reshape(a.shape[:-1] + (D.shape[1],))


def _cross_terms(run: np.ndarray, last: np.ndarray, keys: np.ndarray, ak: np.ndarray, bk: np.ndarray, phi: float,
                 lo: int, hi: int, G: int, w: int) -> np.ndarray:
    """``[G, w, w]``: ``A + A^T``, ``A = sum_k phi^(lo - last_k) run_k bk_k^T`` over the segment's tracks (or
    grasps) ``keys`` seen before; then their running sums moved to the segment's last frame ``hi - 1`` with its
    own ``ak`` added (``run``, ``last`` updated in place). ``ak``, ``bk`` ``[k, ..., G w]``."""
    seen = last[keys] >= 0
    out = np.zeros((G, w, w))
    kept = np.zeros_like(ak)
    if seen.any():
        ks = keys[seen]
        gap = (lo - last[ks]).astype(float)
        Rr = run[ks] * (phi ** gap).reshape((-1,) + (1,) * (run.ndim - 1))
        x = np.ascontiguousarray(Rr.reshape(-1, G, w).transpose(1, 2, 0))     # [G, w, rows (track, axis)]
        y = np.ascontiguousarray(bk[seen].reshape(-1, G, w).transpose(1, 0, 2))
        A = x @ y                                                 # (batched BLAS: an einsum is 8x slower)
        out = A + np.swapaxes(A, 1, 2)
        kept[seen] = run[ks] * (phi ** (hi - 1.0 - last[ks])).reshape((-1,) + (1,) * (run.ndim - 1))
    run[keys] = ak + kept
    last[keys] = hi - 1
    return out


def sandwich_final_covariance(prob, st, lin, fact, rejected, model: ErrorModel) -> np.ndarray:
    """The final pose's ``6 x 6`` covariance (Pose3 tangent, body frame) under ``model``
    (:func:`sandwich_covariances` of its six dofs)."""
    dofs = fact.red_index[prob.N - 1] + np.arange(6)
    return sandwich_covariances(prob, st, lin, fact, rejected, model, [dofs])[0]
