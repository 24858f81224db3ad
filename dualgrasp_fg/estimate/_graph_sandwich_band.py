"""The sandwich's sums over the segments in time linear in the recording's length (:func:`band_sandwich`).

:func:`._graph_sandwich._sum_segments` forms each group's block from the columns ``d = S^-1 E`` of the reduced
system at every segment; with a group per grasp (its diode set) that is the number of grasps times the length,
and the solves for ``d`` cost as much again. Here the reduced system is put in time order (a separator frame at
its frame, a global unknown at the first segment it is seen in, a group's unknowns together) and cut into blocks
at least its half bandwidth long, no group cut: ``S`` is then block tridiagonal, and a column block ``k`` of
``S^-1`` follows the recursions of its band factor (:func:`._graph_band.band_diagonal`)

    above the block (i < k):   Sigma_{i,k} = B_i B_{i+1} ... B_{k-1} Sigma_kk,    B_i = A_i^T,
    below it (i > k):          Sigma_{i,k} = Sigma_ii A_{i-1} ... A_k.

Each segment is placed at the block ``l`` of its first separator frame; its rows lie in blocks ``l - 1 .. l + 1``,
and the segments of earlier blocks are earlier in time. For the columns of block ``k`` a segment of an earlier
block responds as ``U_s B_{l+1} ... B_{k-1} Sigma_kk``, one of a later block as ``V_s A_{l-2} ... A_k``, one of
block ``k`` as ``W_s`` (:func:`_forms`). So the segments' own terms sum into a form carried forward along the band
(``F``, every ``U^T M U``) and one carried backward (``G``); the slow error's and the wobble's terms between
segments become running sums per track and per grasp carried the same way (``a U``, ``b V``), met at each block;
the wobble's start at zero is a sum per grasp. Every block gets its whole sandwich ``X_kk``, and a group's
covariance is its rows of it: ``O(K n^3)`` for ``K`` blocks of ``n`` rows, linear in the length, the same sums
as :func:`._graph_sandwich._sum_segments` in another order.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._graph_band import BandFactor, band_diagonal, band_factor

__all__ = ["band_sandwich"]

#: the widest band this path takes (half bandwidth, rows): beyond it the caller's per-group sums
MAX_BLOCK = 1500

#: the band path costs about ``n_red b^2`` (``b`` its half bandwidth), the per-group passes about ``n_red`` times
#: the groups' columns; the two cost the same at ``b`` of about 3 to 4 times the root of the columns (the speed
#: trial's timings, docs/results.md). The band path is taken below ``CHEAPER_BELOW`` times it; wider bands come
#: with few, long grasps, and so with few columns.
CHEAPER_BELOW = 4.0


@dataclasses.dataclass
class _Band:
    """The reduced system in time order: its band factor, ``Sigma_kk`` and ``A_k`` per block, the block of each
    segment and its rows' positions (``-1``: padding)."""

    bf: BandFactor
    Sig: list
    A: list
    lam: np.ndarray
    rows: list


def band_sandwich(prob, segs, fact, model, phi_b: float, phi_w: float, groups: list, force: bool = False) -> list:
    """Each group's ``[k, k]`` block of the sandwich (as :func:`._graph_sandwich.sandwich_covariances` gives it),
    or None for every group where the reduced system has no narrow band in time order (without ``force``: none
    narrower than :data:`CHEAPER_BELOW` times the root of the groups' columns, where the per-group sums cost
    less), a group is not within one block, or a segment's rows are not within its block's neighbours (the
    caller then sums per group)."""
    width = MAX_BLOCK
    if not force:
        width = min(width, int(CHEAPER_BELOW * np.sqrt(sum(g.size for g in groups))))
    band = _time_band(fact, segs, groups, width)
    if band is None:
        return [None] * len(groups)
    blk = [band.bf.block_of(band.bf.pos[g]) if g.size else np.zeros(0, np.int64) for g in groups]
    if any(b.size and b.min() != b.max() for b in blk):
        return [None] * len(groups)
    want = {int(b[0]) for b in blk if b.size}
    X = _block_sandwiches(prob, segs, band, model, phi_b, phi_w, want)
    out: list = []
    for g, b in zip(groups, blk):
        if not g.size:
            out.append(np.zeros((0, 0)))
            continue
        k = int(b[0])
        q = band.bf.pos[g] - band.bf.starts[k]
        C = X[k][np.ix_(q, q)]
        out.append(0.5 * (C + C.T))
    return out


def _time_band(fact, segs, groups, max_block: int = MAX_BLOCK) -> _Band | None:
    """:class:`_Band` of the reduced system ``fact.S``, or None (:func:`band_sandwich`)."""
    n_red, nS = fact.n_red, fact.plan.nS
    if fact.S is None or not segs:
        return None
    # what is kept in one block: a run of consecutive separator frames, at its first frame (a piece's segment sits
    # at the block of its first separator, the earlier pair: cut inside a pair, the separators' segments would
    # come out of order), a group
    sf = fact.plan.sep_frames
    k = np.arange(sf.size)
    first = np.maximum.accumulate(np.where(np.r_[True, np.diff(sf) > 1], k, 0))
    key = np.full(n_red, np.inf)
    key[:nS] = np.repeat(sf[first], 6)
    for sg in segs:
        j = sg.idx[sg.idx >= nS]
        key[j] = np.minimum(key[j], sg.lo)
    unit = np.arange(n_red)
    unit[:nS] = np.repeat(6 * first, 6)
    for g in groups:
        if g.size:
            key[g] = key[g].min()
            unit[g] = unit[g].min()
    if np.isinf(key).any():
        return None
    perm = np.lexsort((np.arange(n_red), unit, key))
    us = unit[perm]
    starts_of_units = np.flatnonzero(np.r_[True, us[1:] != us[:-1]])

    def cuts(b: int) -> np.ndarray:
        out = [0]
        while True:
            j = int(np.searchsorted(starts_of_units, out[-1] + b))
            if j >= starts_of_units.size:
                return np.array(out)
            out.append(int(starts_of_units[j]))

    bf = band_factor(fact.S, max_block=max_block, perm=perm, cuts=cuts)
    if bf is None:
        return None
    lam = np.empty(len(segs), dtype=np.int64)
    rows = []
    for i, sg in enumerate(segs):
        r = np.where(sg.idx >= 0, bf.pos[np.maximum(sg.idx, 0)], -1)
        s = r[(sg.idx >= 0) & (sg.idx < nS)]
        if not s.size or np.unique(r[r >= 0]).size < np.count_nonzero(r >= 0):
            return None          # no separator, or a dof twice (its own terms are summed by scatter)
        lam[i] = bf.block_of(s.min())
        b = bf.block_of(r[r >= 0])
        if b.min() < lam[i] - 1 or b.max() > lam[i] + 1:
            return None
        rows.append(r)
    if np.any(np.diff(lam) < 0):
        return None
    Sig, A = band_diagonal(bf)
    return _Band(bf=bf, Sig=Sig, A=A, lam=lam, rows=rows)


def _forms(band: _Band, lam: int) -> dict:
    """Block ``lam``'s window (blocks ``lam - 1 .. lam + 1``): its first position, and the responses of its rows
    ``[w + 1, n]`` (a zero row last, for padding) to the columns of block ``lam + 1`` before ``Sigma`` (``U``),
    of block ``lam - 1`` (``V``) and of block ``lam`` (``W``), where those blocks exist."""
    Sig, A, st = band.Sig, band.A, band.bf.starts
    K = len(Sig)
    has_prev, has_next = lam >= 1, lam + 1 < K
    lo = st[lam - 1] if has_prev else st[lam]
    n = [Sig[k].shape[0] for k in range(K)]
    out = {"lo": int(lo)}

    def stack(parts, width):
        return np.vstack(parts + [np.zeros((1, width))])

    if has_next:
        Bl = A[lam].T                                                   # [n_l, n_l+1]
        out["U"] = stack(([A[lam - 1].T @ Bl] if has_prev else []) + [Bl, np.eye(n[lam + 1])], n[lam + 1])
    if has_prev:
        Ap = A[lam - 1]                                                 # [n_l, n_l-1]
        out["V"] = stack([Sig[lam - 1], Sig[lam] @ Ap] + ([Sig[lam + 1] @ (A[lam] @ Ap)] if has_next else []),
                         n[lam - 1])
    out["W"] = stack(([A[lam - 1].T @ Sig[lam]] if has_prev else []) + [Sig[lam]]
                     + ([Sig[lam + 1] @ A[lam]] if has_next else []), n[lam])
    return out


class _Runs:
    """Running sums of one cross term, per key (a track or a grasp): ``[dims, n]`` in the current block's
    columns, with the frame each is decayed to."""

    def __init__(self, phi: float) -> None:
        self.phi = phi
        self.v: dict[int, np.ndarray] = {}
        self.t: dict[int, int] = {}

    def copy(self, T: np.ndarray | None = None) -> "_Runs":
        """A copy, every sum times ``T`` on the right (new columns) if given."""
        out = _Runs(self.phi)
        out.t = dict(self.t)
        out.v = {k: (v @ T if T is not None else v.copy()) for k, v in self.v.items()}
        return out

    def later(self, keys, a, b, lo: int, hi: int) -> np.ndarray | float:
        """A segment (frames ``lo .. hi-1``) after every one summed: ``sum phi^(lo - t) v^T b`` ``[n, n]`` over
        its keys seen before; then its ``a`` (weighted towards its last frame) joins the sums."""
        return self._add(keys, a, b, lambda t: lo - t, lambda t: hi - 1 - t, hi - 1, first=False)

    def earlier(self, keys, a, b, lo: int, hi: int) -> np.ndarray | float:
        """A segment before every one summed (the backward pass): ``sum phi^(t - hi + 1) a^T v``; then its ``b``
        (weighted from its first frame) joins the sums."""
        return self._add(keys, b, a, lambda t: t - hi + 1, lambda t: t - lo, lo, first=True)

    def _add(self, keys, new, other, gap, shift, t_new: int, first: bool) -> np.ndarray | float:
        """:meth:`later` (``new = a``, ``other = b``) and :meth:`earlier` (``new = b``, ``other = a``): the pairs
        with the sums so far, as one product over the keys seen, then ``new`` added to the decayed sums."""
        ks = [int(k) for k in keys]
        seen = [i for i, k in enumerate(ks) if k in self.v]
        P: np.ndarray | float = 0.0
        if seen:
            t = np.array([self.t[ks[i]] for i in seen], dtype=float)
            V = np.stack([self.v[ks[i]] for i in seen]) * (self.phi ** gap(t))[:, None, None]
            n = V.shape[-1]
            Vm, Om = V.reshape(-1, n), other[seen].reshape(-1, n)
            P = Om.T @ Vm if first else Vm.T @ Om
        for i, k in enumerate(ks):
            if k in self.v:
                self.v[k] = self.phi ** shift(self.t[k]) * self.v[k] + new[i]
            else:
                self.v[k] = new[i].copy()
            self.t[k] = t_new
        return P

    def meet(self, later: "_Runs") -> np.ndarray | float:
        """``sum phi^(t' - t) v^T v'`` over the keys of both (``later``: the sums of the segments after)."""
        P: np.ndarray | float = 0.0
        for k, v in self.v.items():
            if k in later.v:
                P = P + self.phi ** (later.t[k] - self.t[k]) * (v.T @ later.v[k])
        return P


def _local(band: _Band, segs, idx: np.ndarray, lo: int):
    """The window's rows the segments ``idx`` touch (positions less ``lo``), their summed own terms over those rows
    ``[r, r]``, and each segment's rows as indices into them (padding: ``r``, the forms' zero row is mapped
    there by the caller)."""
    loc = [band.rows[i] for i in idx]
    used = np.unique(np.concatenate([r[r >= 0] for r in loc])) if idx.size else np.zeros(0, np.int64)
    r = used.size
    Bl = np.zeros((r, r))
    where = []
    for i, rw in zip(idx, loc):
        j = np.where(rw >= 0, np.searchsorted(used, np.maximum(rw, 0)), r)
        v = rw >= 0
        Bl[np.ix_(j[v], j[v])] += segs[i].M[np.ix_(v, v)]
        where.append(j)
    return used - lo, Bl, where


def _coefficients(sg, j, Zr: np.ndarray):
    """``(slow (keys, a Z, b Z), wobble (keys, a Z, b Z))`` of a segment whose rows are ``j`` in the forms' rows
    ``Zr`` ``[r + 1, n]`` (row ``r`` zero): its cross-segment sums as responses to the form's columns."""
    Zs = Zr[j]                                                        # [c, n]
    tr, a_, b_ = sg.slow
    gr, aw, bw = sg.wobble
    slow = (tr, _times(a_, Zs), _times(b_, Zs))
    wob = (gr, _times(aw[:, None, :], Zs), _times(bw[:, None, :], Zs))
    return slow, wob


def _times(a: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """``a @ Z`` for ``a`` ``[k, d, c]`` as one matrix product."""
    return (a.reshape(-1, a.shape[-1]) @ Z).reshape(a.shape[:-1] + (Z.shape[1],))


def _restrict(form: np.ndarray, used: np.ndarray) -> np.ndarray:
    """The form's rows ``used`` and its zero row last."""
    return np.vstack([form[used], form[-1:]])


@dataclasses.dataclass
class _Side:
    """The sums of the segments on one side of a block, in that block's columns (before ``Sigma_kk`` on the
    earlier side): their own terms, the slow part's and the wobble's terms between them, the wobble's start of
    the grasps wholly on this side (``start``) and of those still open (``open``, per grasp), and the running sums
    that meet the segments beyond."""

    own: np.ndarray
    slow: np.ndarray
    wob: np.ndarray
    start: np.ndarray
    runs_b: _Runs
    runs_w: _Runs
    open: dict

    @classmethod
    def empty(cls, n: int, phi_b: float, phi_w: float) -> "_Side":
        z = np.zeros((n, n))
        return cls(z, z, z, z, _Runs(phi_b), _Runs(phi_w), {})

    def carried(self, T: np.ndarray) -> "_Side":
        """A copy in the columns ``T`` maps onto (every form ``T^T F T``, every sum ``v T``)."""
        own, slow, wob, start = (T.T @ F @ T for F in (self.own, self.slow, self.wob, self.start))
        return _Side(own, slow, wob, start, self.runs_b.copy(T), self.runs_w.copy(T),
                     {h: v @ T for h, v in self.open.items()})

    def copy(self) -> "_Side":
        return _Side(self.own, self.slow, self.wob, self.start, self.runs_b.copy(), self.runs_w.copy(),
                     {h: v.copy() for h, v in self.open.items()})

    def add(self, segs, idx, where, Z: np.ndarray, Bl: np.ndarray, t0: np.ndarray, later: bool) -> None:
        """The segments ``idx`` of one block (rows ``where`` into the forms' rows ``Z``, own terms ``Bl``), after
        everything summed so far (``later``, in time order) or before it (the backward pass)."""
        self.own = self.own + Z[:-1].T @ Bl @ Z[:-1]
        Pb: np.ndarray | float = 0.0
        Pw: np.ndarray | float = 0.0
        order = zip(idx, where) if later else zip(idx[::-1], where[::-1])
        phi_w = self.runs_w.phi
        for i, j in order:
            sg = segs[i]
            (tr, ab, bb), (gr, aw, bw) = _coefficients(sg, j, Z)
            add_b = self.runs_b.later if later else self.runs_b.earlier
            add_w = self.runs_w.later if later else self.runs_w.earlier
            Pb = Pb + add_b(tr, ab, bb, sg.lo, sg.hi)
            Pw = Pw + add_w(gr, aw, bw, sg.lo, sg.hi)
            for q, h in enumerate(gr.tolist()):
                self.open[h] = self.open.get(h, 0.0) + phi_w ** (sg.lo - t0[h]) * bw[q]
        self.slow = self.slow + _sym(Pb)
        self.wob = self.wob + _sym(Pw)

    def close(self, grasps) -> None:
        """Grasps with no segment beyond: their start sums into ``start``, their running sums dropped."""
        for h in grasps:
            self.start = self.start + self.open[h].T @ self.open[h]
            del self.open[h], self.runs_w.v[h], self.runs_w.t[h]

    def total(self, s2: float, w2: float) -> np.ndarray:
        return self.own + s2 * self.slow + w2 * (self.wob - self.start)


def _block_sandwiches(prob, segs, band: _Band, model, phi_b: float, phi_w: float, want: set) -> list:
    """``X_kk`` of every block in ``want`` (None for the others): the backward pass stores, per block, the sums
    of the segments after it; the forward pass carries those before it and adds the block's own."""
    K = len(band.Sig)
    per_block = [np.flatnonzero(band.lam == k) for k in range(K)]
    lam_of: dict[int, tuple[int, int]] = {}          # each grasp's first and last block
    for sg, lm in zip(segs, band.lam.tolist()):
        for h in sg.wobble[0].tolist():
            lo_, hi_ = lam_of.get(h, (lm, lm))
            lam_of[h] = (min(lo_, lm), max(hi_, lm))
    t0 = np.asarray(prob.grasp_range).reshape(-1, 2)[:, 0]
    s2, w2 = model.slow**2, model.wobble**2
    cache: dict = {}

    def local(k):
        if k not in cache:
            f = _forms(band, k)
            cache[k] = (f, *_local(band, segs, per_block[k], f["lo"]))
        return cache[k]

    after: list = [None] * K                            # the segments of blocks > k, in block k's columns
    side = _Side.empty(band.Sig[K - 1].shape[0], phi_b, phi_w)
    for k in range(K - 1, -1, -1):
        after[k] = side.copy()
        if k == 0:
            break
        side = side.carried(band.A[k - 1])
        f, used, Bl, where = local(k)
        side.add(segs, per_block[k], where, _restrict(f["V"], used), Bl, t0, later=False)
        side.close([h for h in side.open if lam_of[h][0] == k])
    out: list = [None] * K
    side = _Side.empty(band.Sig[0].shape[0], phi_b, phi_w)   # the segments of blocks < k, before Sigma_kk
    for k in range(K):
        f, used, Bl, where = local(k)
        if k in want:
            Sk = band.Sig[k]
            mid = side.carried(Sk)
            mid.add(segs, per_block[k], where, _restrict(f["W"], used), Bl, t0, later=True)
            out[k] = _one_block(Sk, mid, after[k], s2, w2)
        cache.pop(k - 1, None)
        if k + 1 < K:
            side = side.carried(band.A[k].T)
            side.add(segs, per_block[k], where, _restrict(f["U"], used), Bl, t0, later=True)
            side.close([h for h in side.open if lam_of[h][1] == k])
    return out


def _one_block(Sk: np.ndarray, mid: _Side, after: _Side, s2: float, w2: float) -> np.ndarray:
    """``X_kk`` from the sums up to and through block ``k`` (``mid``) and those after it: the model's marginal,
    both sides' own and cross terms, their running sums met, and the wobble's start of every grasp open across
    the block."""
    X = Sk + mid.total(s2, w2) + after.total(s2, w2)
    X += s2 * _sym(mid.runs_b.meet(after.runs_b)) + w2 * _sym(mid.runs_w.meet(after.runs_w))
    s0 = dict(mid.open)
    for h, v in after.open.items():
        s0[h] = s0.get(h, 0.0) + v
    for v in s0.values():
        X -= w2 * (v.T @ v)
    return X


def _sym(P) -> np.ndarray | float:
    """``P + P^T`` (0 where nothing was summed)."""
    return P + P.T if isinstance(P, np.ndarray) else 0.0
