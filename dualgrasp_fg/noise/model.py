"""The error model of :mod:`dualgrasp_fg.noise`: white noise plus a first-order Gauss–Markov part.

Pure statistics on residual series (no geometry, no I/O): the lag sums of residuals and of the projections
that made them (:func:`lag_sums`), the corrected autocovariance (:func:`autocovariance`), the fit of the
white-plus-AR(1) model (:func:`fit_white_ar1`), and the Allan deviation with the model's curve
(:func:`allan_deviation`, :func:`allan_model`). The package docstring says what each figure means and why.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import RecordingError

__all__ = [
    "NoiseParams",
    "ErrorFigures",
    "LagSums",
    "lag_sums",
    "autocovariance",
    "fit_white_ar1",
    "fit_white_ar1_segments",
    "segment_designs",
    "figures",
    "json_number",
    "json_floats",
    "model_autocovariance",
    "allan_deviation",
    "allan_model",
]


@dataclasses.dataclass(frozen=True)
class NoiseParams:
    """Parameters of the measurement (SI units).

    Attributes
    ----------
    outlier_mads : float
        A residual coordinate beyond this many robust sigmas (1.4826 MAD) from its median is an outlier.
    max_lag_s : float
        Seconds: the longest autocovariance lag fitted (the fit narrows to about four correlation times).
    min_frames : int
        A set with fewer frames that see all its markers is not measured.
    max_sigma_m : float
        Metres: a set whose error (white and slow together, per axis) exceeds this is not rigid. Trackers
        make sub-millimetre errors; skin sliding over bone and soft objects make millimetres.
    max_spread_ratio : float
        A set whose robust residual spread in its worst window exceeds this multiple of the median window's
        is not rigid (a deforming set's spread changes with what is done to it; a rigid set's only with the
        cameras' view of it).
    window_s : float
        Seconds: the window length of that test (at least four windows are used).
    max_outlier_rate : float
        A set with a larger fraction of outlier samples is not rigid: a tracker's reflections and marker
        swaps are rare events, a shape that changes fails the robust test for as long as it stays changed.
    still_trim : float
        Fraction of each still stretch (a press of a calibration session) left out at either end.
    min_still_frames : int
        Still stretches shorter than this (after trimming) are not used.
    """

    outlier_mads: float = 5.0
    max_lag_s: float = 5.0
    min_frames: int = 50
    max_sigma_m: float = 0.0015
    max_spread_ratio: float = 4.0
    window_s: float = 2.0
    max_outlier_rate: float = 0.02
    still_trim: float = 0.2
    min_still_frames: int = 10

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise RecordingError(f"NoiseParams: {f.name} must be a finite number > 0, got {v!r}")
        if self.still_trim >= 0.5:
            raise RecordingError(f"NoiseParams: still_trim must be below 0.5, got {self.still_trim}")


@dataclasses.dataclass(frozen=True)
class ErrorFigures:
    """White-plus-slow figures of one error process (a marker axis, a marker, or a whole set), per axis.

    Attributes
    ----------
    white_sigma_m : float
        Metres, the white part's standard deviation (frame-to-frame scatter).
    slow_sigma_m : float
        Metres, the slowly varying part's stationary standard deviation (0 when none is detected).
    tau_s : float
        Seconds, its correlation time (the autocovariance falls to 1/e); NaN when no slow part is detected.
    tau_limited : bool
        True when ``tau_s`` reached the longest lag fitted: the slow part is at least that long-lived, and
        its figures are lower bounds (the recording is too short to see it decorrelate).
    rms_m : float
        Metres, the raw residual RMS (before the correction for what the fit absorbed).
    kept : float
        Mean fraction of the error variance the fit leaves in the residual (``1 - H_jj``).
    samples : int
        Residual samples used.
    """

    white_sigma_m: float
    slow_sigma_m: float
    tau_s: float
    tau_limited: bool
    rms_m: float
    kept: float
    samples: int

    @classmethod
    def empty(cls) -> ErrorFigures:
        return cls(math.nan, math.nan, math.nan, False, math.nan, math.nan, 0)

    @property
    def sigma_m(self) -> float:
        """Metres: the total error per axis, ``sqrt(white^2 + slow^2)``."""
        return math.hypot(self.white_sigma_m, self.slow_sigma_m)

    def to_dict(self) -> dict[str, Any]:
        d = {**dataclasses.asdict(self), "sigma_m": self.sigma_m}
        return json_floats(d)


def json_number(x: float | None) -> float | None:
    """``x`` as a JSON number: a float, or None for NaN, infinity or None."""
    return float(x) if x is not None and np.isfinite(x) else None


def json_floats(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` with its float values passed through :func:`json_number`."""
    return {k: (json_number(v) if isinstance(v, float) else v) for k, v in d.items()}


@dataclasses.dataclass(frozen=True)
class LagSums:
    """Per-series lag sums of residuals (:func:`lag_sums`), ``L = 0..max_lag``.

    Attributes
    ----------
    num : (L + 1, n) ndarray
        m², ``sum_t r_j(t) r_j(t + L)``.
    den : (L + 1, n) ndarray
        ``sum_t [P(t) P(t + L)]_jj``: what the same sum is, in units of the error's autocovariance.
    pairs : (L + 1, n) ndarray
        Pairs of seen samples.
    """

    num: np.ndarray
    den: np.ndarray
    pairs: np.ndarray


def _xcorr(a: np.ndarray, b: np.ndarray, max_lag: int) -> np.ndarray:
    """``sum_t a(t) b(t + L)`` for ``L = 0..max_lag`` along axis 0 (zero-padded FFT)."""
    size = 1 << int(math.ceil(math.log2(max(2 * a.shape[0], 2))))
    fa = np.fft.rfft(a, size, axis=0)
    fb = np.fft.rfft(b, size, axis=0)
    return np.fft.irfft(np.conj(fa) * fb, size, axis=0)[: max_lag + 1]


def lag_sums(residuals: np.ndarray, proj: np.ndarray, max_lag: int,
             segments: Sequence[tuple[int, int]] | None = None) -> LagSums:
    """Lag sums of residual series and of the projections that made them from the errors.

    To first order a residual is ``r(t) = P(t) e(t)`` (``P = I - H`` of the rigid fit, package docstring).
    For errors independent between coordinates with autocovariance ``C(L)``,
    ``E[r_j(t) r_j(t+L)] = C(L) [P(t) P(t+L)]_jj``: the ratio of the two sums estimates ``C(L)`` and stays
    right while the set turns (its residual directions turn with it).

    Parameters
    ----------
    residuals : (T, n) array
        Metres, NaN where not seen (the sample drops out of every pair).
    proj : (T, n, n) array
        The symmetric projections; rows and columns of unseen coordinates are ignored.
    max_lag : int
        Frames.
    segments : sequence of (start, end), optional
        Half-open frame ranges whose samples pair only among themselves (a calibration session's presses);
        default the whole recording.
    """
    r = np.asarray(residuals, float)
    T, n = r.shape
    v = np.isfinite(r)
    P = np.where(v[:, :, None] & v[:, None, :], np.nan_to_num(np.asarray(proj, float)), 0.0)
    r0 = np.where(v, r, 0.0)
    out = [np.zeros((max_lag + 1, n)) for _ in range(3)]
    for a, b in segments if segments is not None else [(0, T)]:
        L = min(max_lag, b - a - 1)
        if L < 0:
            continue
        out[0][: L + 1] += _xcorr(r0[a:b], r0[a:b], L)
        out[2][: L + 1] += np.rint(_xcorr(v[a:b].astype(float), v[a:b].astype(float), L))
        for j in range(n):
            pj = P[a:b, j, :]
            out[1][: L + 1, j] += _xcorr(pj, pj, L).sum(axis=1)
    return LagSums(num=out[0], den=out[1], pairs=out[2])


def autocovariance(sums: LagSums, series: Sequence[int] | slice | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The error's autocovariance pooled over ``series`` (default all): ``C(L) = sum num / sum den``.

    Returns
    -------
    acov : (L + 1,) ndarray
        m² (NaN at lags without pairs).
    pairs : (L + 1,) ndarray
    """
    sel = slice(None) if series is None else series
    num = sums.num[:, sel].sum(axis=1)
    den = sums.den[:, sel].sum(axis=1)
    with np.errstate(all="ignore"):
        acov = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    return acov, sums.pairs[:, sel].sum(axis=1)


def _ar1_fit(acov: np.ndarray, dt: float, n_lags: int) -> tuple[float, float]:
    """Least squares of ``A exp(-L dt / tau)`` to ``acov[1..n_lags]``: ``(A, tau)``. ``A`` is linear in the
    model; ``log tau`` is searched on a grid and refined by a bounded scalar search in the best cell."""
    from scipy.optimize import minimize_scalar

    y = acov[1: n_lags + 1]
    ok = np.isfinite(y)
    lags = np.arange(1, n_lags + 1)[ok]
    y = y[ok]
    if y.size < 2:
        return 0.0, math.nan

    def sse(log_tau: float) -> tuple[float, float]:
        g = np.exp(-lags * dt / math.exp(log_tau))
        a = max(float(g @ y) / float(g @ g), 0.0)
        return float(np.sum((y - a * g) ** 2)), a

    grid = np.linspace(math.log(0.5 * dt), math.log(n_lags * dt), 60)  # below dt/2 an AR(1) part is white
    i = int(np.argmin([sse(v)[0] for v in grid]))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    best = float(minimize_scalar(lambda v: sse(v)[0], bounds=(lo, hi), method="bounded").x)
    return sse(best)[1], math.exp(best)


def fit_white_ar1(acov: np.ndarray, pairs: np.ndarray, dt: float, params: NoiseParams | None = None,
                  rms_m: float = math.nan, kept: float = math.nan) -> ErrorFigures:
    """White and slow figures from an error autocovariance (:func:`autocovariance`).

    The slow part's amplitude ``sigma_b^2`` and correlation time ``tau`` come from a least-squares fit of
    ``sigma_b^2 exp(-L dt / tau)`` to lags ``1..L_max``: first every lag up to ``max_lag_s``, then twice
    ``L_max`` = four fitted correlation times (at least 8 lags), where the slow part stands clear of the
    estimate's noise; ``tau`` is searched from half a frame (a shorter-lived part is white at this rate). The
    white part is what remains at lag 0, ``sigma_w^2 = C(0) - sigma_b^2``. A slow part whose lag-1 value is
    below three standard errors of one lag's estimate (``C(0) / sqrt(pairs x kept)``) is reported as none.

    Parameters
    ----------
    acov, pairs : (L + 1,) arrays
    dt : float
        Seconds per frame.
    params : NoiseParams, optional
    rms_m, kept : float
        The raw residual RMS and the mean kept fraction, carried into the figures.
    """
    p = params or NoiseParams()
    n = int(pairs[0]) if pairs.size else 0
    if n == 0 or not np.isfinite(acov[0]):
        return ErrorFigures(math.nan, math.nan, math.nan, False, rms_m, kept, n)
    c0 = float(acov[0])
    top = int(min(len(acov) - 1, max(2, round(p.max_lag_s / dt))))
    n_lags = top
    a, tau = 0.0, math.nan
    for _ in range(3):
        a, tau = _ar1_fit(acov, dt, n_lags)
        if not np.isfinite(tau):
            break
        n_lags = int(min(top, max(8, math.ceil(4.0 * tau / dt))))
    # the slow part must stand out at lag 1 by three standard errors of one lag's estimate; the residual
    # coordinates of a frame share its errors, so a frame's series count for their kept degrees of freedom
    n_eff = n * kept if np.isfinite(kept) and kept > 0 else n
    if not (np.isfinite(tau) and a * math.exp(-dt / tau) > 3.0 * c0 / math.sqrt(n_eff)):
        return ErrorFigures(math.sqrt(max(c0, 0.0)), 0.0, math.nan, False, rms_m, kept, n)
    a = min(a, c0)
    limited = tau >= 0.95 * n_lags * dt and n_lags >= top
    return ErrorFigures(white_sigma_m=math.sqrt(max(c0 - a, 0.0)), slow_sigma_m=math.sqrt(a), tau_s=tau,
                        tau_limited=bool(limited), rms_m=rms_m, kept=kept, samples=n)


def _centred_lag_sums(n, phi: float, n_lags: int) -> tuple[np.ndarray, np.ndarray]:
    """Expected lag sums ``sum_t E[(x_t - xbar)(x_{t+L} - xbar)]``, ``L = 0..n_lags``, over one segment of ``n``
    samples about its own mean, for unit white noise and for a unit AR(1) process of coefficient ``phi``
    (``0 <= phi < 1``); ``n`` an int or an array of lengths (then ``[len(n), n_lags + 1]`` each).

    With ``m_t = (1/n) sum_u C(t - u)`` and ``g`` the mean of ``m``, the sum is
    ``(n - L) C(L) - sum_{t < n-L} m_t - sum_{t >= L} m_t + (n - L) g`` (zero for ``L >= n``). The partial sums
    of ``m`` are geometric series, taken in closed form (``O(n_lags)`` per length rather than ``O(n)``):
    for AR(1), ``m_t = ((2 - phi^(t+1) - phi^(n-t)) / (1 - phi) - 1) / n``, so
    ``sum_{t<k} m_t = ((2k - phi q_k - phi^(n-k+1) q_k) / (1 - phi) - k) / n`` with
    ``q_k = (1 - phi^k) / (1 - phi)``; for white noise ``m_t = 1 / n``."""
    n_arr = np.asarray(n, dtype=np.int64)
    nn = n_arr.reshape(-1, 1).astype(np.float64)                   # [S, 1]
    L = np.arange(n_lags + 1)
    Lc = np.minimum(L[None, :], nn).astype(np.float64)              # [S, L+1]
    live = L[None, :] < nn
    white = np.where(live, (nn - Lc) * (np.where(L == 0, 1.0, 0.0)[None, :] - 1.0 / nn), 0.0)
    if phi <= 0.0:
        ar = white.copy()
    else:
        lg = math.log(phi)

        def cm(k):                                                  # sum_{t<k} m_t, k = 0..n
            q = -np.expm1(k * lg) / (1.0 - phi)
            return ((2.0 * k - phi * q - np.exp((nn - k + 1.0) * lg) * q) / (1.0 - phi) - k) / nn

        g = cm(nn) / nn
        ar = (nn - Lc) * np.exp(L[None, :] * lg) - cm(nn - Lc) - (cm(nn) - cm(Lc)) + (nn - Lc) * g
        ar = np.where(live, ar, 0.0)
    if n_arr.ndim == 0:
        return white[0], ar[0]
    return white, ar


@functools.lru_cache(maxsize=8)
def segment_designs(lengths: tuple[int, ...], dt: float, n_lags: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """The ``tau`` grid (seconds, half a frame to four median segments) and, per grid value, the ``[L + 1, 2]``
    design of :func:`fit_white_ar1_segments` (columns: unit white noise, unit AR(1)); shared by every series
    of one session."""
    n_all = np.asarray(lengths, int)
    lags = np.arange(n_lags + 1)
    den = np.array([sum((n - L) * (1 - 1 / n) for n in n_all if n > L) for L in lags])
    counts = {int(n): int(np.sum(n_all == n)) for n in np.unique(n_all)}
    grid = np.exp(np.linspace(math.log(0.5 * dt), math.log(4.0 * float(np.median(n_all)) * dt), 40))
    designs = []
    ns = np.array(list(counts), dtype=np.int64)
    cs = np.array([counts[int(n)] for n in ns], dtype=np.float64)[:, None]
    for tau in grid:
        w, b = _centred_lag_sums(ns, math.exp(-dt / tau), n_lags)      # every length at once
        G = np.stack([np.sum(cs * w, axis=0), np.sum(cs * b, axis=0)], axis=1)
        designs.append(G / den[:, None])
    return grid, designs


def fit_white_ar1_segments(acov: np.ndarray, pairs: np.ndarray, dt: float, lengths: Sequence[int],
                           rms_m: float = math.nan, kept: float = math.nan) -> ErrorFigures:
    """White and slow figures from the autocovariance of samples taken about their own mean in each segment.

    Still stretches (a calibration session's presses) give residuals about each stretch's mean: that
    removes the part of the slow error that is constant over a stretch and biases every lag. The model's
    expected value of the computed autocovariance (:func:`autocovariance` with the ``kept = 1 - 1/n``
    projections) is, for segments of ``n`` samples,
    ``sum_seg sum_t E[(x_t - xbar)(x_{t+L} - xbar)] / sum_seg (n - L)(1 - 1/n)``, linear in ``sigma_w^2`` and
    ``sigma_b^2`` for a given ``tau``; ``tau`` is searched on a log grid from half a frame to four times the
    median segment (a slower part is invisible in such segments: ``tau_limited``). Lags up to half the median
    segment are fitted.

    Parameters
    ----------
    acov, pairs : (L + 1,) arrays
    dt : float
        Seconds per frame.
    lengths : sequence of int
        The segments' lengths in frames.
    rms_m, kept : float
        Carried into the figures.
    """
    n_all = np.asarray(lengths, int)
    n_lags = int(min(len(acov) - 1, max(1, np.median(n_all) // 2)))
    y = acov[: n_lags + 1]
    if pairs.size == 0 or pairs[0] == 0 or n_all.size == 0 or not np.all(np.isfinite(y)):
        return ErrorFigures(math.nan, math.nan, math.nan, False, rms_m, kept, int(pairs[0]) if pairs.size else 0)
    grid, designs = segment_designs(tuple(sorted(int(n) for n in n_all)), dt, n_lags)

    def solve(i: int) -> tuple[float, np.ndarray]:
        x, *_ = np.linalg.lstsq(designs[i], y, rcond=None)
        x = np.maximum(x, 0.0)
        return float(np.sum((y - designs[i] @ x) ** 2)), x

    i = int(np.argmin([solve(j)[0] for j in range(len(grid))]))
    sw2, sb2 = solve(i)[1]
    tau = float(grid[i])
    if sb2 <= 0:
        return ErrorFigures(math.sqrt(sw2), 0.0, math.nan, False, rms_m, kept, int(pairs[0]))
    return ErrorFigures(math.sqrt(sw2), math.sqrt(sb2), tau, i == len(grid) - 1, rms_m, kept, int(pairs[0]))


def figures(sums: LagSums, residuals: np.ndarray, proj_diag: np.ndarray, dt: float,
            params: NoiseParams | None = None, series: Sequence[int] | slice | None = None,
            segment_lengths: Sequence[int] | None = None) -> ErrorFigures:
    """:func:`fit_white_ar1` on the series ``series`` of ``sums``, with their raw RMS and mean kept fraction
    (:func:`fit_white_ar1_segments` when ``segment_lengths`` says the samples are about segment means).

    ``residuals`` and ``proj_diag`` are ``[T, n]`` (the residuals and the diagonals of their projections).
    """
    sel = slice(None) if series is None else series
    r = np.asarray(residuals, float)[:, sel]
    k = np.asarray(proj_diag, float)[:, sel]
    v = np.isfinite(r) & np.isfinite(k)
    if not v.any():
        return ErrorFigures.empty()
    acov, pairs = autocovariance(sums, sel)
    rms, kbar = float(np.sqrt(np.mean(r[v] ** 2))), float(np.mean(k[v]))
    if segment_lengths is not None:
        return fit_white_ar1_segments(acov, pairs, dt, segment_lengths, rms, kbar)
    return fit_white_ar1(acov, pairs, dt, params, rms, kbar)


def allan_deviation(residuals: np.ndarray, kept: np.ndarray, dt: float,
                    m: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of residual series, pooled over them, in units of the marker error.

    ``sigma_A^2(m) = E[(y_{k+m} - y_k)^2] / 2`` with ``y_k`` the mean of frames ``k..k+m-1``; only windows with
    every sample seen count, and the variance is divided by the mean kept fraction. White noise falls as
    ``1/sqrt(m)``; the slow part lifts the curve into a bump near ``m dt ≈ tau`` and then falls too.

    Parameters
    ----------
    residuals, kept : (T, ...) arrays
        Metres and the kept fraction ``1 - H_jj`` of each sample.
    dt : float
        Seconds per frame.
    m : sequence of int, optional
        Window lengths in frames; default about 30 log-spaced from 1 to T/4.

    Returns
    -------
    tau_s : (M,) ndarray
        Seconds, ``m dt``.
    adev_m : (M,) ndarray
        Metres; NaN where no pair of full windows exists.
    """
    r = np.asarray(residuals, float).reshape(len(residuals), -1)
    c = np.asarray(kept, float).reshape(len(kept), -1)
    T = r.shape[0]
    windows = (np.unique(np.logspace(0, math.log10(max(T // 4, 2)), 30).astype(int)) if m is None
               else np.asarray(m, int))
    v = np.isfinite(r) & np.isfinite(c)
    kbar = float(np.mean(c[v])) if v.any() else math.nan
    cs = np.vstack([np.zeros((1, r.shape[1])), np.cumsum(np.where(v, r, 0.0), axis=0)])
    cn = np.vstack([np.zeros((1, r.shape[1])), np.cumsum(v, axis=0)])
    out = np.full(len(windows), np.nan)
    for j, mm in enumerate(windows):
        if 2 * mm > T:
            continue
        y = (cs[mm:] - cs[:-mm]) / mm
        full = (cn[mm:] - cn[:-mm]) == mm
        d = y[mm:] - y[:-mm]
        ok = full[mm:] & full[:-mm]
        if ok.any():
            out[j] = math.sqrt(0.5 * float(np.mean(d[ok] ** 2)) / kbar)
    return windows * dt, out


def model_autocovariance(fig: ErrorFigures, dt: float, lags: Sequence[int]) -> np.ndarray:
    """The model's autocovariance ``[L]`` (m²) at ``lags`` frames: ``sigma_w^2 delta_L0 + sigma_b^2
    exp(-|L| dt / tau)`` (compare :func:`autocovariance`)."""
    L = np.abs(np.asarray(lags, float))
    slow = fig.slow_sigma_m ** 2 * np.exp(-L * dt / fig.tau_s) if np.isfinite(fig.tau_s) else 0.0 * L
    return np.where(L == 0, fig.white_sigma_m ** 2, 0.0) + slow


def allan_model(fig: ErrorFigures, dt: float, m: Sequence[int]) -> np.ndarray:
    """The Allan deviation ``[M]`` (metres) of white noise plus the AR(1) part of ``fig`` for windows of ``m``
    frames: ``Var(y_m) - Cov(y_0, y_m)`` summed from the model's autocovariance (compare
    :func:`allan_deviation`)."""
    out = np.empty(len(m))
    phi = math.exp(-dt / fig.tau_s) if np.isfinite(fig.tau_s) and fig.tau_s > 0 else 0.0
    sw2, sb2 = fig.white_sigma_m ** 2, fig.slow_sigma_m ** 2
    for j, mm in enumerate(m):
        u = np.arange(-(mm - 1), mm)
        w = (mm - np.abs(u)).astype(float)
        var = (sw2 * mm + sb2 * float(w @ phi ** np.abs(u))) / mm**2
        cov = sb2 * float(w @ phi ** (mm + u)) / mm**2
        out[j] = math.sqrt(max(var - cov, 0.0))
    return out
