"""The gate's verdict from both filters, and the batched run of gate and fill over many tracks."""

from __future__ import annotations

import numpy as np

from .._arrays import runs
from .gaps import gap_runs
from .kalman import _forward, _Model, _rts


def _combine(z, fwd_flag, fwd_inf, fwd_pred, bwd_flag, bwd_inf, bwd_pred, r2: float):
    """The gate's verdict on each sighting from both filters' predictions of it.

    The forward filter predicts sighting k from the sightings before it, ``N(x_f, P_f)`` per axis, the backward
    filter from those after it, ``N(x_b, P_b)``; given the track they are independent, so the leave-one-out
    (two-filter smoother) prediction of k is their fusion ``P_c = (1/P_f + 1/P_b)^-1``,
    ``x_c = P_c (x_f / P_f + x_b / P_b)`` (only the informed side where one knows nothing). A sighting is
    judged by ``d^2 = |z - x_c|^2 / (P_c + r^2)`` (see :func:`_decide`): each side counts by what it knows, so
    a filter that has just restarted after a gap (a wide prediction) no longer vetoes what the other side
    clearly sees as an outlier, and a sighting surrounded by good ones is judged on both sides at once.

    Parameters
    ----------
    z : (n, T, 3) sightings (NaN: unseen)
    fwd_flag, fwd_inf, bwd_flag, bwd_inf : (n, T) bool
        Each filter's own gate flags and whether it had information there.
    fwd_pred, bwd_pred : ((n, T, 3), (n, T), (n, T) bool)
        Each filter's predicted position, its variance per axis and whether it was unconfirmed (from
        :func:`_forward`). An unconfirmed side (fewer than ``_CONFIRM`` sightings since it started: it may have
        started on an outlier) is left out where the other side is confirmed.

    Returns
    -------
    d2 : (n, T) float
        The fused squared Mahalanobis distance (NaN where neither filter was informed or nothing was seen).
    s : (n, T) float
        Its denominator ``P_c + r^2`` (metres^2 per axis).
    flagged : (n, T) bool
        Flagged by at least one informed filter's own gate.
    """
    ff = fwd_flag & fwd_inf
    bf = bwd_flag & bwd_inf
    # a filter that has only just (re)started may have started on an outlier: its prediction is not fused
    # with a confirmed one from the other side (track confirmation); two unconfirmed sides are fused
    fuse_f = fwd_inf & ~(fwd_pred[2] & bwd_inf & ~bwd_pred[2])
    fuse_b = bwd_inf & ~(bwd_pred[2] & fwd_inf & ~fwd_pred[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        wf = np.where(fuse_f, 1.0 / fwd_pred[1], 0.0)
        wb = np.where(fuse_b, 1.0 / bwd_pred[1], 0.0)
        w = wf + wb
        xc = (np.where(fuse_f[..., None], fwd_pred[0], 0.0) * wf[..., None]
              + np.where(fuse_b[..., None], bwd_pred[0], 0.0) * wb[..., None]) / w[..., None]
        S = 1.0 / w + r2
        d2 = np.sum((z - xc) ** 2, axis=-1) / S
    ok = (fwd_inf | bwd_inf) & (w > 0) & ~np.isnan(d2)
    return np.where(ok, d2, np.nan), np.where(ok, S, np.nan), ff | bf


def _decide(d2, S, flagged, t, r2: float, thr: float, scale_window_s: float):
    """Rejected and contested sightings from the fused distances of :func:`_combine`, with a robust scale.

    The model's predicted spread is set for the recording's fastest moves (:func:`estimate_motion`), so where
    the hand moves gently — most of the time, and at low frame rates by far the largest part of the spread —
    it is too wide and lets centimetre outliers through. Each sighting's ``d^2`` is therefore rescaled by the
    local robust innovation scale ``kappa = median(d^2) / median(chi2_3)`` over the track's own sightings within
    ``scale_window_s`` of it (medians of 0.25 s bins, then the median of the bins in the window; blind to the
    odd outlier), never widened (``kappa <= 1``) and never narrower than the sighting's own white noise
    (``kappa S >= r^2``): ``d^2_eff = |z - x_c|^2 / max(kappa S, r^2)``. Where the model fits
    (480 Hz, kappa ~ 1) this changes nothing. Works on (n, T) arrays; ``t`` (T,) timestamps.
    """
    from scipy.stats import chi2

    n, T = d2.shape
    kappa = np.ones((n, T))
    if scale_window_s > 0 and T > 1:
        med = float(chi2.median(3))
        b = np.floor((t - t[0]) / 0.25).astype(np.int64)
        nb = int(b[-1]) + 1
        half = max(1, int(round(scale_window_s / 0.25)))
        for i in range(n):
            ok = np.isfinite(d2[i])
            if ok.sum() < 20:
                continue
            order = np.lexsort((d2[i][ok], b[ok]))  # by bin, then by value
            bins = b[ok][order]
            vals = d2[i][ok][order]
            starts = np.searchsorted(bins, np.arange(nb))
            ends = np.searchsorted(bins, np.arange(nb), side="right")
            cnt = ends - starts
            bm = np.full(nb, np.nan)
            has = cnt > 0
            bm[has] = vals[starts[has] + (cnt[has] - 1) // 2]  # lower median of each bin
            pad = np.r_[np.full(half, np.nan), bm, np.full(half, np.nan)]
            win = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)
            with np.errstate(all="ignore"):
                import warnings

                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    loc = np.nanmedian(win, axis=1)
            loc = np.where(np.isfinite(loc), loc / med, 1.0)
            kappa[i] = np.minimum(loc[b], 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        eff = d2 * S / np.maximum(kappa * S, r2)
    rejected = np.isfinite(eff) & (eff > thr)
    return rejected, flagged & ~rejected


def _sandwich(rejected: np.ndarray, contested: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Reject runs of contested sightings that have rejected sightings right before and right after them.

    A long outlier burst (a reflection that lasts tens of frames) makes each filter coast on its prediction
    until its gate has grown wide enough to take a few of the burst's sightings, which the other filter then
    flags: such a contested run inside a burst is part of it. Works on [n, T] arrays; returns the new
    ``rejected``.
    """
    out = rejected.copy()
    for i in np.flatnonzero((contested & seen).any(axis=1)):
        k = np.flatnonzero(seen[i])  # the seen frames in order
        r = rejected[i, k]
        c = contested[i, k]
        for a, b in zip(*runs(c)):
            if a > 0 and b < k.size and r[a - 1] and r[b]:
                out[i, k[a:b]] = True
    return out


def _settle(rejected: np.ndarray, contested: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """After the gate's verdicts ``[n, T]`` on the tracks ``Z`` ``[n, T, 3]``: the contested runs inside outlier
    bursts rejected too (:func:`_sandwich`), the rest still contested, and the tracks with the rejected
    sightings removed (NaN), from which the gaps are filled."""
    rejected = _sandwich(rejected, contested, ~np.isnan(Z[..., 0]))
    contested &= ~rejected
    return rejected, contested, np.where(rejected[..., None], np.nan, Z)


def _windows(T: int, chunk: int, overlap: int):
    """(window start, window end, emit start, emit end) covering [0, T)."""
    out = []
    for es in range(0, T, chunk):
        ee = min(T, es + chunk)
        out.append((max(0, es - overlap), min(T, ee + overlap), es, ee))
    return out


def _run_batched(Z: np.ndarray, t: np.ndarray, m: _Model, gated: _Model, chunk: int, overlap: int, fill_mask):
    """Gate and smooth tracks Z [n, T, 3]; returns rejected [n, T], smoothed pos [n, T, 3], var [n, T].

    The gate runs on chunks of the tracks side by side (:mod:`dualgrasp_fg.condition`, *Speed*); the smoother
    runs on one window per gap to fill, reaching ``overlap`` frames to either side of it.
    """
    n, T, _ = Z.shape
    dt_full = np.r_[0.0, np.diff(t)]
    nominal = float(np.median(np.diff(t)))

    def batch(src, spans):
        """Rows (track, window start, window end) of src [n, T, 3] -> padded z [B, L, 3], dt [B, L]."""
        L = max(we - ws for _, ws, we in spans)
        zb = np.full((len(spans), L, 3), np.nan)
        db = np.full((len(spans), L), nominal)
        for r, (i, ws, we) in enumerate(spans):
            zb[r, : we - ws] = src[i, ws:we]
            db[r, : we - ws] = dt_full[ws:we]
        db[:, 0] = 0.0
        return zb, db

    win = _windows(T, chunk, overlap)
    spans = [(i, ws, we) for ws, we, _, _ in win for i in range(n)]
    zb, db = batch(Z, spans)
    dr = np.roll(db[:, ::-1], 1, axis=1)
    dr[:, 0] = 0.0

    def gate_pass(src):
        """Both gated filters over the tracks ``src`` (sightings removed as NaN), judging every sighting of Z."""
        sb_, _ = batch(src, spans)
        unseen = np.isnan(sb_[..., 0])
        ff, fi, fp = _forward(sb_, db, gated, store=False, predictions=True)
        bf, bi, bp = _forward(sb_[:, ::-1], dr, gated, store=False, predictions=True)
        bf, bi, bp = bf[:, ::-1], bi[:, ::-1], tuple(a[:, ::-1] for a in bp)
        # a sighting removed from src is still judged by the filters' predictions of it
        fi = fi | (unseen & np.isfinite(fp[1]))
        bi = bi | (unseen & np.isfinite(bp[1]))
        db2, sb, flb = _combine(zb, ff, fi, fp, bf, bi, bp, gated.r2)
        d2 = np.empty((n, T))
        S = np.empty((n, T))
        flagged = np.empty((n, T), bool)
        for r, (i, ws, _we) in enumerate(spans):
            es, ee = win[r // n][2:]
            d2[i, es:ee] = db2[r, es - ws : ee - ws]
            S[i, es:ee] = sb[r, es - ws : ee - ws]
            flagged[i, es:ee] = flb[r, es - ws : ee - ws]
        return _decide(d2, S, flagged, t, gated.r2, gated.thr, gated.scale_window)

    rejected, contested = gate_pass(Z)
    rejected, contested, clean = _settle(rejected, contested, Z)
    pos = np.full((n, T, 3), np.nan)
    var = np.full((n, T), np.nan)
    gaps = []  # (track, gap start, gap end)
    if fill_mask is not None:
        want = fill_mask(~np.isnan(clean[..., 0]), contested)
        for i in np.flatnonzero(want.any(axis=1)):
            s, e, _ = gap_runs(~want[i])
            gaps += [(i, a, b) for a, b in zip(s, e)]
    if gaps:
        fspans = [(i, max(0, a - overlap), min(T, b + overlap)) for i, a, b in gaps]
        zf, dfb = batch(clean, fspans)
        _, _, st = _forward(zf, dfb, m, store=True)
        sp, sv = _rts(dfb, *st)
        for r, ((i, a, b), (_, ws, _)) in enumerate(zip(gaps, fspans)):
            pos[i, a:b] = sp[r, a - ws : b - ws]
            var[i, a:b] = sv[r, a - ws : b - ws]
    return rejected, contested, pos, var
