"""What the capture system does to the truth: noise profiles, cameras and occlusion, FSR signals.

:class:`NoiseProfile` holds every imperfection, each configurable; :data:`NOISE_PROFILES` has the named
profiles ``default``, ``low``, ``high``, ``measured`` (the default with the diodes' error of real motion-capture
recordings, below), ``gaussian`` (white Gaussian diode noise as the only sensor error, for NEES; the hand's wobble
as default) and ``noise-free``. The README section *Simulator and noise profiles*
lists each parameter with its default and where that default comes from.

The pipeline of a sighting (all vectorised over frames, hands and diodes):

1. **Cameras and occlusion** (:func:`camera_positions`, :func:`visibility`): a diode is reconstructed when at
   least ``min_cameras`` of the ``cameras`` cameras see it; a camera sees it when the LED faces it (within
   ``led_half_angle_deg`` of the LED's axis) and the line of sight does not pass through the object.
2. **Dropout bursts**: random losses of tracking, a Poisson process per diode (``dropout_rate`` per second)
   with log-normal lengths (median ``dropout_median_s``).
3. **Noise**: white (``diode_sigma`` per axis) plus a slowly varying error (first-order Gauss–Markov,
   ``diode_bias_sigma``, correlation time ``diode_bias_tau``), per diode and axis.
4. **Outliers**: bursts (``outlier_rate`` per second per diode, median ``outlier_median_s`` long) in which a
   seen diode is reported ``outlier_size`` metres away (a reflection or a mis-identified LED).

FSR readings (:func:`fsr_signals`) are normalised: 0 = unloaded, 1 = full scale. A finger in contact reads
at least ``1.6 * FSR_THRESHOLD`` (an FSR switches on sharply at its actuation force) and rises to its grip
level; a finger out of contact reads 0 when noise-free. The noise: a per-channel unloaded baseline, white
noise, a timing jitter of each touch-down / lift-off, false touches and brief drop-outs during contact.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.signal import lfilter

from ._se3 import unit
from .scenario import SimulationError

__all__ = ["NoiseProfile", "NOISE_PROFILES", "FSR_THRESHOLD", "camera_positions", "visibility", "observe", "fsr_signals",
           "get_profile"]

#: A finger is in contact when its noise-free reading is above this (normalised FSR units).
FSR_THRESHOLD = 0.1


@dataclasses.dataclass(frozen=True)
class NoiseProfile:
    """Every imperfection of the simulated capture (SI units). See the README for defaults and sources."""

    name: str = "default"
    # diodes
    diode_sigma: float = 0.0004  #: m, white noise per axis
    diode_bias_sigma: float = 0.0004  #: m, slowly varying error per axis (Gauss-Markov)
    diode_bias_tau: float = 1.0  #: s, its correlation time
    cameras: int = 5  #: cameras around the work space (0: no occlusion model)
    min_cameras: int = 2  #: cameras that must see a diode to reconstruct it
    led_half_angle_deg: float = 80.0  #: an LED is seen within this angle of its axis
    object_occludes: bool = True  #: lines of sight through the object are blocked
    dropout_rate: float = 0.15  #: per second per diode, random tracking losses
    dropout_median_s: float = 0.06  #: s, median length of a loss (log-normal)
    dropout_log_sigma: float = 0.8  #: log-normal spread of the loss lengths
    outlier_rate: float = 0.05  #: per second per diode, reflections / mis-identifications
    outlier_median_s: float = 0.01  #: s, median length of an outlier burst
    outlier_size: tuple[float, float] = (0.02, 0.06)  #: m, how far off an outlier is (uniform)
    # the hand inside a grasp
    #: m, the hand's wobble relative to the object inside a grasp, at the back of the hand: the stationary standard
    #: deviation of an Ornstein-Uhlenbeck rotation about the squeeze axis ("ou"); m/sqrt(s) with "brownian"
    hand_drift: float = 0.0008
    hand_drift_tau: float = 0.5  #: s, the time constant of the OU wobble (unused with "brownian")
    hand_drift_model: str = "ou"  #: "ou" (bounded, mean-reverting about the grasp's start) or "brownian"
    # FSR
    fsr_sigma: float = 0.01  #: white noise (normalised units)
    fsr_baseline: float = 0.03  #: unloaded offset of a channel, uniform in [0, this]
    fsr_timing_jitter: float = 0.002  #: s, sigma of the shift of each touch-down / lift-off in the signal
    fsr_false_touch_rate: float = 1.0 / 60.0  #: per second per channel, brief spurious touches
    fsr_false_touch_s: tuple[float, float] = (0.02, 0.15)  #: s, their length
    fsr_dropout_rate: float = 0.5 / 60.0  #: per second per channel (acting only while in contact): brief losses of a touch
    fsr_dropout_s: tuple[float, float] = (0.01, 0.04)  #: s, their length
    # glove calibration session
    calib_press_sigma: float = 0.0003  #: m, press-to-press change of the pad's thickness (pulp compression)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                v = tuple(v)
                object.__setattr__(self, f.name, v)
            if f.name in ("name", "hand_drift_model") or isinstance(v, bool):
                continue
            vals = v if isinstance(v, tuple) else (v,)
            if not all(isinstance(x, (int, float)) and np.isfinite(x) and x >= 0 for x in vals):
                raise SimulationError(f"noise profile {self.name!r}: {f.name} must be finite and >= 0, got {v!r}")
        if self.cameras and self.min_cameras < 1:
            raise SimulationError(f"noise profile {self.name!r}: min_cameras must be at least 1")
        if not 0 < self.led_half_angle_deg <= 180:
            raise SimulationError(f"noise profile {self.name!r}: led_half_angle_deg must be in (0, 180]")
        if self.hand_drift_model not in ("ou", "brownian"):
            raise SimulationError(f"noise profile {self.name!r}: hand_drift_model must be 'ou' or 'brownian', "
                                  f"got {self.hand_drift_model!r}")
        if self.hand_drift_tau <= 0:
            raise SimulationError(f"noise profile {self.name!r}: hand_drift_tau must be > 0 s")
        if self.diode_bias_tau <= 0:
            raise SimulationError(f"noise profile {self.name!r}: diode_bias_tau must be > 0 s")
        for name in ("outlier_size", "fsr_false_touch_s", "fsr_dropout_s"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise SimulationError(f"noise profile {self.name!r}: {name} is a range (low, high), got {(lo, hi)}")

    def scaled(self, name: str, k: float) -> "NoiseProfile":
        """A profile with every noise level and event rate multiplied by ``k``."""
        return dataclasses.replace(
            self, name=name, diode_sigma=self.diode_sigma * k, diode_bias_sigma=self.diode_bias_sigma * k,
            dropout_rate=self.dropout_rate * k, outlier_rate=self.outlier_rate * k, hand_drift=self.hand_drift * k,
            fsr_sigma=self.fsr_sigma * k, fsr_timing_jitter=self.fsr_timing_jitter * k,
            fsr_false_touch_rate=self.fsr_false_touch_rate * k, fsr_dropout_rate=self.fsr_dropout_rate * k,
            calib_press_sigma=self.calib_press_sigma * k,
        )


_DEFAULT = NoiseProfile()
NOISE_PROFILES: dict[str, NoiseProfile] = {
    "default": _DEFAULT,
    "low": _DEFAULT.scaled("low", 0.5),
    "high": dataclasses.replace(_DEFAULT.scaled("high", 2.0), led_half_angle_deg=70.0),
    # the covariance-honesty (NEES) campaign: white Gaussian diode noise of the default sigma and nothing
    # else that is noise (no slowly varying bias, no outliers, FSR exact so the timeline is the
    # truth's, no pad compression in the calibration presses); occlusion, dropouts and the hand's wobble inside
    # a grasp as in the default profile — which diodes are seen and how the hand moves are not noise
    "gaussian": dataclasses.replace(
        _DEFAULT, name="gaussian", diode_bias_sigma=0.0, outlier_rate=0.0, fsr_sigma=0.0,
        fsr_baseline=0.0, fsr_timing_jitter=0.0, fsr_false_touch_rate=0.0, fsr_dropout_rate=0.0,
        calib_press_sigma=0.0,
    ),
    # the diodes' error as real recordings show it (docs/real-errors.md, `dualgrasp noise`): mostly the slowly
    # varying part. white 0.05 mm: the rigid sets of ../shared/real-data measure 0.008 mm (Qualisys back-of-hand
    # triad, 100 Hz), 0.011 mm (C3D head cluster, 70 Hz) and 0.047 mm (C3D right-arm cluster), taken at the
    # upper end; slow 0.15 mm: 0.072 mm (Qualisys triad), 0.012-0.085 mm (the C3D clusters) and 0.15-0.30 mm RMS
    # on a rigid 8-marker Vicon object at 100 Hz (issue "Errors as real mocap makes them"), between the two;
    # tau 0.35 s: 0.34 s (Qualisys triad), 0.53 s (C3D head), 0.08-0.32 s (Vicon). Everything else (occlusion,
    # dropouts, outliers, the hand's wobble, FSR) as the default profile: no real recording here measures them.
    "measured": dataclasses.replace(_DEFAULT, name="measured", diode_sigma=0.00005, diode_bias_sigma=0.00015,
                                    diode_bias_tau=0.35),
    "noise-free": NoiseProfile(
        name="noise-free", diode_sigma=0.0, diode_bias_sigma=0.0, cameras=0, object_occludes=False, dropout_rate=0.0,
        outlier_rate=0.0, hand_drift=0.0, fsr_sigma=0.0, fsr_baseline=0.0, fsr_timing_jitter=0.0,
        fsr_false_touch_rate=0.0, fsr_dropout_rate=0.0, calib_press_sigma=0.0,
    ),
}


def get_profile(noise) -> NoiseProfile:
    if isinstance(noise, NoiseProfile):
        return noise
    if isinstance(noise, str) and noise in NOISE_PROFILES:
        return NOISE_PROFILES[noise]
    raise SimulationError(f"unknown noise profile {noise!r}; choose one of {', '.join(NOISE_PROFILES)} or pass a NoiseProfile")


# -----------------------------------------------------------------------------------------------------
# cameras and occlusion
# -----------------------------------------------------------------------------------------------------
def camera_positions(n: int, centre: np.ndarray) -> np.ndarray:
    """``n`` camera positions ``[n, 3]`` around the work point ``centre`` (the paper's Fig. 2: five stereo
    cameras around the work area, "arranged so they cover most of the working space"): evenly spread in
    azimuth, none straight behind the operator (who stands at ``-y``), 2.0 m away horizontally and
    1.3–1.8 m above the work point (mounted high, looking down on the table)."""
    if n <= 0:
        return np.zeros((0, 3))
    az = np.deg2rad(-90.0 + 180.0 / n + 360.0 / n * np.arange(n))
    h = np.where(np.arange(n) % 2 == 0, 1.3, 0.3)
    return centre + np.stack([2.0 * np.cos(az), 2.0 * np.sin(az), h], axis=-1)


def visibility(world: np.ndarray, normals: np.ndarray, cams: np.ndarray, profile: NoiseProfile,
               world_T_object: np.ndarray | None = None, obj=None, chunk: int = 4096) -> np.ndarray:
    """``[T, ...]`` bool: diode seen by at least ``min_cameras`` cameras.

    ``world`` ``[T, ..., 3]`` diode positions, ``normals`` ``[T, ..., 3]`` unit LED axes (world), ``cams``
    ``[C, 3]``; with ``obj`` and ``world_T_object [T, 4, 4]`` lines of sight through the object are blocked.
    """
    T = world.shape[0]
    if len(cams) == 0:
        return np.ones(world.shape[:-1], bool)
    cosmax = np.cos(np.deg2rad(profile.led_half_angle_deg))
    occl = obj is not None and profile.object_occludes
    out = np.empty(world.shape[:-1], bool)
    for a in range(0, T, chunk):
        b = min(T, a + chunk)
        p = world[a:b]
        nrm = normals[a:b]
        count = np.zeros(p.shape[:-1], np.int8)
        if occl:
            Wc = world_T_object[a:b]
            # the object's bounding sphere in the world, to test only lines of sight that pass near it
            cen = np.einsum("tij,j->ti", Wc[:, :3, :3], obj.centroid) + Wc[:, :3, 3]
        for c in cams:
            d = c - p
            L = np.sqrt(np.sum(d * d, axis=-1))
            faces = np.sum(nrm * d, axis=-1) > cosmax * L
            if occl:
                # only lines of sight that pass within the bounding sphere can be blocked
                idx = np.nonzero(faces)
                pf, df, Lf = p[idx], d[idx], L[idx]
                w = cen[idx[0]] - pf
                s = np.clip(np.sum(w * df, axis=-1) / np.maximum(Lf * Lf, 1e-12), 0.0, 1.0)
                gap = w - s[:, None] * df
                near = np.sum(gap * gap, axis=-1) < obj.bounding_radius**2
                if near.any():
                    sel = tuple(i[near] for i in idx)
                    Wt = Wc[sel[0]]
                    Rt = np.swapaxes(Wt[:, :3, :3], -1, -2)
                    po = np.einsum("nij,nj->ni", Rt, p[sel] - Wt[:, :3, 3])
                    co = np.einsum("nij,nj->ni", Rt, c - Wt[:, :3, 3])
                    faces[sel] = ~obj.blocks(po, co)
            count += faces
        out[a:b] = count >= profile.min_cameras
    return out


def _bursts(rng, n_channels: int, duration: float, rate: float, lengths):
    """Poisson bursts per channel: list of (channel, start, length) in seconds. ``lengths(k)`` draws k."""
    if rate <= 0 or duration <= 0:
        return np.zeros(0, int), np.zeros(0), np.zeros(0)
    k = rng.poisson(rate * duration, n_channels)
    ch = np.repeat(np.arange(n_channels), k)
    start = rng.random(ch.size) * duration
    return ch, start, lengths(ch.size)


def _burst_mask(t: np.ndarray, n_channels: int, ch, start, length) -> np.ndarray:
    """``[T, n_channels]`` bool: inside a burst."""
    T = t.size
    diff = np.zeros((T + 1, n_channels), np.int32)
    i0 = np.searchsorted(t, t[0] + start)
    i1 = np.searchsorted(t, t[0] + start + length)
    np.add.at(diff, (i0, ch), 1)
    np.add.at(diff, (i1, ch), -1)
    return np.cumsum(diff[:-1], axis=0) > 0


def observe(t: np.ndarray, world: np.ndarray, seen: np.ndarray, profile: NoiseProfile, rng: np.random.Generator):
    """Sightings ``[T, 2, 9, 3]`` from noise-free positions ``world`` and geometric visibility ``seen``:
    dropout bursts, white + Gauss-Markov noise, outlier bursts; NaN where not seen.

    Returns ``(diodes, info)`` with ``info`` the masks ``dropout``, ``outlier`` ``[T, 2, 9]``."""
    T = t.size
    shape = world.shape[:-1]
    nch = int(np.prod(shape[1:]))
    duration = float(t[-1] - t[0]) + (float(t[1] - t[0]) if T > 1 else 0.0)
    med, sig = profile.dropout_median_s, profile.dropout_log_sigma
    ch, st, ln = _bursts(rng, nch, duration, profile.dropout_rate, lambda k: med * np.exp(sig * rng.standard_normal(k)))
    drop = _burst_mask(t, nch, ch, st, ln).reshape(shape)
    visible = seen & ~drop
    out = np.array(world, dtype=float, copy=True)
    if profile.diode_sigma > 0:
        out += profile.diode_sigma * rng.standard_normal(out.shape)
    if profile.diode_bias_sigma > 0:
        dt = float(np.median(np.diff(t))) if T > 1 else 1.0
        phi = np.exp(-dt / profile.diode_bias_tau)
        c = profile.diode_bias_sigma * np.sqrt(1 - phi * phi)
        e = rng.standard_normal(out.shape)
        x0 = profile.diode_bias_sigma * rng.standard_normal((1,) + out.shape[1:])
        out += lfilter([c], [1.0, -phi], e, axis=0, zi=phi * x0)[0]
    och, ost, oln = _bursts(rng, nch, duration, profile.outlier_rate,
                            lambda k: profile.outlier_median_s * np.exp(0.7 * rng.standard_normal(k)))
    outlier = np.zeros(shape, bool)
    if och.size:
        size = rng.uniform(profile.outlier_size[0], profile.outlier_size[1], och.size)
        vec = unit(rng.standard_normal((och.size, 3))) * size[:, None]
        flat = out.reshape(T, nch, 3)
        oflat = outlier.reshape(T, nch)
        i0 = np.searchsorted(t, t[0] + ost)
        i1 = np.maximum(np.searchsorted(t, t[0] + ost + oln), i0 + 1)
        for c, a, b, v in zip(och, i0, i1, vec):
            b = min(b, T)
            flat[a:b, c] += v
            oflat[a:b, c] = True
    outlier &= visible
    out[~visible] = np.nan
    return out, {"dropout": drop, "outlier": outlier, "occluded": ~seen}


# -----------------------------------------------------------------------------------------------------
# FSR
# -----------------------------------------------------------------------------------------------------
def fsr_signals(t: np.ndarray, touches, profile: NoiseProfile, rng_shape: np.random.Generator,
                rng_noise: np.random.Generator, n_hands: int = 2):
    """Noise-free and noisy FSR readings ``[T, 2, 5]``.

    ``touches``: iterable of ``(hand, finger, down, up)`` true contact intervals (seconds, ``[down, up)``).
    The shape of each touch (grip level, rise and fall times, grip-force modulation) is drawn from
    ``rng_shape`` so that it is the same whatever the noise profile; the noise from ``rng_noise``.
    """
    T = t.size
    clean = np.zeros((T, n_hands, 5))
    noisy = np.zeros((T, n_hands, 5))
    floor = 1.6 * FSR_THRESHOLD
    for h, f, down, up in touches:
        level = rng_shape.uniform(0.35, 0.75) * (1.15 if f == 0 else 1.0)
        rise = rng_shape.uniform(0.02, 0.06)
        fall = rng_shape.uniform(0.02, 0.05)
        fm = rng_shape.uniform(0.3, 1.2)
        ph = rng_shape.uniform(0, 2 * np.pi)
        j0 = profile.fsr_timing_jitter * rng_noise.standard_normal()
        j1 = profile.fsr_timing_jitter * rng_noise.standard_normal()
        for arr, d, u in ((clean, down, up), (noisy, down + j0, max(up + j1, down + j0 + 1e-3))):
            a, b = np.searchsorted(t, [d, u])
            if b <= a:
                continue
            tt = t[a:b]
            ramp = np.minimum(np.minimum((tt - d) / rise, (u - tt) / fall), 1.0)
            mod = 1.0 + 0.12 * np.sin(2 * np.pi * fm * (tt - d) + ph) ** 2
            arr[a:b, h, f] = np.maximum(floor, level * ramp * mod)
    if profile.fsr_baseline > 0:
        noisy += rng_noise.uniform(0, profile.fsr_baseline, (1, n_hands, 5))
    if profile.fsr_sigma > 0:
        noisy += profile.fsr_sigma * rng_noise.standard_normal(noisy.shape)
    duration = float(t[-1] - t[0]) + float(t[1] - t[0])
    nch = n_hands * 5
    flat = noisy.reshape(T, nch)
    ch, st, ln = _bursts(rng_noise, nch, duration, profile.fsr_false_touch_rate,
                         lambda k: rng_noise.uniform(*profile.fsr_false_touch_s, k))
    for c, s0, L in zip(ch, st, ln):
        a, b = np.searchsorted(t, [t[0] + s0, t[0] + s0 + L])
        if b > a:
            amp = rng_noise.uniform(0.15, 0.35)
            flat[a:b, c] += amp * np.sin(np.linspace(0, np.pi, b - a + 2)[1:-1])
    ch, st, ln = _bursts(rng_noise, nch, duration, profile.fsr_dropout_rate,
                         lambda k: rng_noise.uniform(*profile.fsr_dropout_s, k))
    clean_flat = clean.reshape(T, nch)
    for c, s0, L in zip(ch, st, ln):
        a, b = np.searchsorted(t, [t[0] + s0, t[0] + s0 + L])
        on = clean_flat[a:b, c] > 0
        if b > a and on.any():
            flat[a:b, c] = np.where(on, rng_noise.uniform(0.0, 0.6) * FSR_THRESHOLD, flat[a:b, c])
    np.clip(noisy, 0.0, 1.0, out=noisy)
    return clean, noisy
