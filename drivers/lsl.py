"""Lab Streaming Layer (pylsl) in and out: publish a recording as two streams, receive and record them.

Two streams carry one demonstration:

- **mocap** — type ``"Mocap"``, ``2 * 9 * 3 = 54`` channels ``double64`` (bit-exact round trips, NaN for an
  unseen diode), in hand-major, role, axis order: ``L_THUMB_x, L_THUMB_y, L_THUMB_z, L_INDEX_x, ...,
  R_WRIST_z``. Each channel in the stream's ``desc/channels`` has a ``label``, its ``marker``, a ``type``
  (``PositionX/Y/Z``) and a ``unit`` (``meters``; a receiver also accepts ``millimeters`` and converts).
- **FSR** — type ``"FSR"``, 10 channels ``L_FSR_THUMB ... R_FSR_LITTLE`` (unit ``a.u.``).

A receiver maps the channels by their labels through a :class:`~dualgrasp_fg.layout.GloveLayout` (so a lab's
own marker names work with its ``LAYOUT.toml``); a mocap stream without labels but with 54 channels is read in
the default order above.

Sample time stamps are LSL's clock (:func:`pylsl.local_clock`). :func:`replay` stamps sample ``i`` of a
recording ``start + (t[i] - t[0]) / speed`` and pushes it once that time has come, in chunks of
``chunk_seconds``; the stamps are computed from one start time, so they do not drift. A receiver
(:class:`LslSource`) pulls chunks with LSL's clock synchronisation (``proc_clocksync | proc_monotonize``, and
optionally ``proc_dejitter``) and aligns the FSR samples to the mocap samples' times (linear interpolation;
an FSR sample within ``fsr_snap`` seconds of a mocap sample is taken as it is, so a replay round-trips bit for
bit). :func:`record` writes the aligned frames to HDF5 with :class:`~dualgrasp_fg.io.RecordingWriter`,
flushing every ``flush_seconds`` so that a killed recorder loses at most that much plus one pull.

Network scope. By default this module configures liblsl for **loopback only** before its first use
(stream discovery restricted to the machine, ``127.0.0.1``, IPv6 off). Call ``configure(network=True)``
first — or set ``DUALGRASP_LSL_NETWORK=1`` — to use liblsl's own configuration (``lsl_api.cfg``,
``LSLAPICFG``) and reach streams from other computers of the lab.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from dualgrasp_fg.errors import StreamError
from dualgrasp_fg.layout import DIODE_ROLES, FINGERS, GloveLayout, default_layout, fsr_name, role_name

from ._common import UNITS

__all__ = [
    "MOCAP_TYPE",
    "FSR_TYPE",
    "DEFAULT_NAME",
    "LOOPBACK_CONFIG",
    "configure",
    "mocap_labels",
    "fsr_labels",
    "Outlets",
    "replay",
    "ReplayReport",
    "Block",
    "LslSource",
    "record",
    "RecordReport",
]

MOCAP_TYPE = "Mocap"
FSR_TYPE = "FSR"
DEFAULT_NAME = "dualgrasp"
AXES = ("x", "y", "z")
N_MOCAP = 2 * len(DIODE_ROLES) * 3
N_FSR = 2 * len(FINGERS)

#: liblsl configuration for machine-local operation: discovery queries go to 127.0.0.1 only (the outlets'
#: own UDP service ports are found through the known peer 127.0.0.1), no IPv6, no site multicast.
LOOPBACK_CONFIG = """\
[ports]
IPv6 = disable
[multicast]
ResolveScope = machine
ListenAddress = 127.0.0.1
MachineAddresses = {127.0.0.1}
[lab]
KnownPeers = {127.0.0.1}
[log]
level = -3
"""

_lock = threading.Lock()
_mode: str | None = None


def configure(network: bool | None = None) -> str:
    """Choose liblsl's network scope for this process, before any stream is made; returns the mode.

    Parameters
    ----------
    network : bool or None
        ``False``: loopback only (:data:`LOOPBACK_CONFIG`). ``True``: liblsl's own configuration files.
        ``None``: ``True`` when the environment variable ``DUALGRASP_LSL_NETWORK`` is ``1``, else ``False``.

    liblsl reads its configuration once, on first use; asking for the other mode later in the same process
    raises :class:`StreamError`.
    """
    global _mode
    if network is None:
        network = os.environ.get("DUALGRASP_LSL_NETWORK", "") in ("1", "true", "yes")
    want = "network" if network else "loopback"
    with _lock:
        if _mode is not None:
            if _mode != want:
                raise StreamError(
                    f"Lab Streaming Layer is already configured for {_mode} operation in this process; "
                    f"cannot switch to {want} (start a new process)"
                )
            return _mode
        pylsl = _import_pylsl()
        if not network:
            try:
                pylsl.set_config_content(LOOPBACK_CONFIG)
            except NotImplementedError:  # liblsl < 1.17.7: a config file through the environment
                path = Path(os.environ.get("TMPDIR", "/tmp")) / f"dualgrasp-lsl-loopback-{os.getuid()}.cfg"
                path.write_text(LOOPBACK_CONFIG)
                os.environ["LSLAPICFG"] = str(path)
        _mode = want
        return _mode


def _import_pylsl():
    try:
        import pylsl
    except (ImportError, RuntimeError) as exc:  # RuntimeError: pylsl found no liblsl
        raise StreamError(f"Lab Streaming Layer is not available: pylsl cannot be loaded ({exc}); "
                          "pip install pylsl") from None
    return pylsl


def _lsl():
    """pylsl, configured (loopback unless :func:`configure` said otherwise)."""
    if _mode is None:
        configure()
    return _import_pylsl()


def local_clock() -> float:
    """LSL's clock, seconds."""
    return float(_lsl().local_clock())


# -- stream descriptions ------------------------------------------------------------------------------

def mocap_labels() -> list[str]:
    """The 54 mocap channel labels in stream order: ``L_THUMB_x ... R_WRIST_z``."""
    return [f"{role_name(h, r)}_{a}" for h in range(2) for r in range(len(DIODE_ROLES)) for a in AXES]


def fsr_labels() -> list[str]:
    """The 10 FSR channel labels in stream order: ``L_FSR_THUMB ... R_FSR_LITTLE``."""
    return [fsr_name(h, f) for h in range(2) for f in range(len(FINGERS))]


def _mocap_info(rate: float, name: str, source_id: str):
    pylsl = _lsl()
    info = pylsl.StreamInfo(f"{name}_mocap", MOCAP_TYPE, N_MOCAP, float(rate), "double64", f"{source_id}_mocap")
    desc = info.desc()
    chans = desc.append_child("channels")
    for h in range(2):
        for r in range(len(DIODE_ROLES)):
            for a in AXES:
                ch = chans.append_child("channel")
                ch.append_child_value("label", f"{role_name(h, r)}_{a}")
                ch.append_child_value("marker", role_name(h, r))
                ch.append_child_value("type", f"Position{a.upper()}")
                ch.append_child_value("unit", "meters")
    desc.append_child_value("manufacturer", "dualgrasp_fg")
    desc.append_child_value("nan_means", "diode not seen")
    return info


def _fsr_info(rate: float, name: str, source_id: str):
    pylsl = _lsl()
    info = pylsl.StreamInfo(f"{name}_fsr", FSR_TYPE, N_FSR, float(rate), "double64", f"{source_id}_fsr")
    chans = info.desc().append_child("channels")
    for lab in fsr_labels():
        ch = chans.append_child("channel")
        ch.append_child_value("label", lab)
        ch.append_child_value("type", "FSR")
        ch.append_child_value("unit", "a.u.")
    info.desc().append_child_value("manufacturer", "dualgrasp_fg")
    return info


def _channels(info) -> list[dict]:
    """The ``desc/channels/channel`` entries of a full stream info, as dicts."""
    out = []
    ch = info.desc().child("channels").child("channel")
    while not ch.empty():
        out.append({k: ch.child_value(k) for k in ("label", "marker", "type", "unit")})
        ch = ch.next_sibling("channel")
    return out


def _metres_per_unit(unit: str) -> float | None:
    """Metres per channel unit (:data:`drivers._common.UNITS`); an empty unit means metres (the LSL default)."""
    return 1.0 if unit == "" else UNITS.get(unit)


def _mocap_mapping(info, layout: GloveLayout) -> tuple[np.ndarray, np.ndarray]:
    """``(index [2, 9, 3] int, scale [2, 9, 3])``: the stream channel of each diode coordinate (-1: absent)."""
    where = f"LSL stream {info.name()!r} ({info.source_id()!r} on {info.hostname()})"
    n = info.channel_count()
    chans = _channels(info)
    index = np.full((2, len(DIODE_ROLES), 3), -1, dtype=np.int64)
    scale = np.ones((2, len(DIODE_ROLES), 3))
    if not chans or not any(c["label"] for c in chans):
        if n != N_MOCAP:
            raise StreamError(
                f"{where}: has {n} channels and no channel labels; a mocap stream without labels must have "
                f"{N_MOCAP} channels in the order L_THUMB_x ... R_WRIST_z"
            )
        return np.arange(N_MOCAP).reshape(2, len(DIODE_ROLES), 3), scale
    labels = [c["label"] for c in chans]
    markers: list[str] = []
    per_marker: dict[str, dict[str, int]] = {}
    for i, lab in enumerate(labels):
        base, axis = lab, ""
        for sep in ("_", ".", ":", " "):
            if len(lab) > 2 and lab[-2] == sep and lab[-1].lower() in AXES:
                base, axis = lab[:-2], lab[-1].lower()
                break
        if not axis:
            t = chans[i]["type"].lower()
            if t.startswith("position") and t[-1:] in AXES:
                base, axis = chans[i]["marker"] or lab, t[-1]
        if not axis:
            continue
        if base not in per_marker:
            per_marker[base] = {}
            markers.append(base)
        per_marker[base][axis] = i
    found = layout.find_markers(markers)
    if not found:
        raise StreamError(
            f"{where}: none of the layout's markers are among the stream's channels "
            f"(first labels: {labels[:6]}); pass a layout file that names the lab's markers"
        )
    for (h, r), k in found.items():
        axes = per_marker[markers[k]]
        if set(axes) != set(AXES):
            raise StreamError(f"{where}: marker {markers[k]!r} lacks coordinates {sorted(set(AXES) - set(axes))}")
        for a, ax in enumerate(AXES):
            c = axes[ax]
            unit = chans[c]["unit"].strip().lower()
            metres = _metres_per_unit(unit)
            if metres is None:
                raise StreamError(
                    f"{where}: channel {labels[c]!r} has unit {chans[c]['unit']!r}; expected meters or millimeters"
                )
            index[h, r, a] = c
            scale[h, r, a] = metres
    return index, scale


def _fsr_mapping(info, layout: GloveLayout) -> np.ndarray:
    """``[2, 5]`` int: the stream channel of each finger's FSR (-1: absent)."""
    where = f"LSL stream {info.name()!r} ({info.source_id()!r} on {info.hostname()})"
    chans = _channels(info)
    labels = [c["label"] for c in chans]
    index = np.full((2, len(FINGERS)), -1, dtype=np.int64)
    if not any(labels):
        if info.channel_count() != N_FSR:
            raise StreamError(f"{where}: {info.channel_count()} FSR channels without labels; expected {N_FSR} "
                              "in the order L_FSR_THUMB ... R_FSR_LITTLE")
        return np.arange(N_FSR).reshape(2, len(FINGERS))
    found = layout.find_fsr(labels)
    missing = [fsr_name(h, f) for h in range(2) for f in range(len(FINGERS)) if (h, f) not in found]
    if missing:
        raise StreamError(f"{where}: FSR channels {missing} are missing (labels: {labels}); "
                          "pass a layout file that names the lab's FSR channels")
    for (h, f), k in found.items():
        index[h, f] = k
    return index


# -- out: replay -----------------------------------------------------------------------------------------

class Outlets:
    """The mocap and FSR outlets of one publisher (``with_fsr=False``: mocap only)."""

    def __init__(self, rate: float, name: str = DEFAULT_NAME, source_id: str | None = None, with_fsr: bool = True):
        pylsl = _lsl()
        self.source_id = source_id or f"dualgrasp-{uuid.uuid4().hex[:8]}"
        self.name = name
        try:
            self.mocap = pylsl.StreamOutlet(_mocap_info(rate, name, self.source_id), chunk_size=0, max_buffered=360)
            self.fsr = pylsl.StreamOutlet(_fsr_info(rate, name, self.source_id), chunk_size=0, max_buffered=360) \
                if with_fsr else None
        except (RuntimeError, OSError) as exc:
            raise StreamError(f"cannot open LSL outlets {name!r} ({exc})") from None

    def wait_for_consumers(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        for o in (self.mocap, self.fsr):
            if o is None:
                continue
            if not o.wait_for_consumers(max(0.0, deadline - time.monotonic())):
                return False
        return True

    def push(self, t_lsl: np.ndarray, diodes: np.ndarray, fsr: np.ndarray | None) -> None:
        """Push ``k`` frames: ``t_lsl [k]`` LSL time stamps, ``diodes [k, 2, 9, 3]`` m, ``fsr [k, 2, 5]``."""
        k = len(t_lsl)
        if k == 0:
            return
        stamps = [float(x) for x in t_lsl]
        self.mocap.push_chunk(np.ascontiguousarray(diodes, dtype=np.float64).reshape(k, N_MOCAP), stamps)
        if self.fsr is not None and fsr is not None:
            self.fsr.push_chunk(np.ascontiguousarray(fsr, dtype=np.float64).reshape(k, N_FSR), stamps)

    def close(self) -> None:
        self.mocap = None
        self.fsr = None


@dataclasses.dataclass(frozen=True)
class ReplayReport:
    """What :func:`replay` did: ``frames`` pushed, ``chunks``, ``stream_seconds`` of data, ``wall_seconds``;
    ``max_lag_s``: the largest delay between a sample's time stamp and its push; ``end_drift_s``: the push time
    of the last sample minus its time stamp (no drift: stays below one chunk)."""

    frames: int
    chunks: int
    stream_seconds: float
    wall_seconds: float
    max_lag_s: float
    end_drift_s: float
    source_id: str
    t0_lsl: float


def replay(rec, *, name: str = DEFAULT_NAME, source_id: str | None = None, speed: float = 1.0,
           chunk_seconds: float = 0.02, wait: float = 30.0, stop: threading.Event | None = None,
           on_chunk: Callable[[int, int], None] | None = None, outlets: Outlets | None = None) -> ReplayReport:
    """Publish ``rec`` (a :class:`~dualgrasp_fg.recording.Recording`) at its real rate over LSL.

    Parameters
    ----------
    speed : float
        Time scale (2.0 plays twice as fast); time stamps follow it.
    chunk_seconds : float
        Samples are pushed in chunks, every ``chunk_seconds`` of wall time.
    wait : float
        Seconds to wait for a consumer on every outlet before starting (0: start at once). No consumer in
        that time is a :class:`StreamError`.
    stop : threading.Event, optional
        Set it to end the replay early.
    on_chunk : callable(frames_pushed, total), optional
        Progress callback.
    """
    if not (speed > 0 and np.isfinite(speed)):
        raise StreamError(f"replay speed must be a positive number, got {speed}")
    if not chunk_seconds > 0:
        raise StreamError(f"replay chunk_seconds must be positive, got {chunk_seconds}")
    pylsl = _lsl()
    rate = rec.rate * speed
    own = outlets is None
    if own:
        outlets = Outlets(rate, name=name, source_id=source_id, with_fsr=rec.fsr is not None)
    try:
        if wait > 0 and not outlets.wait_for_consumers(wait):
            raise StreamError(
                f"replay {rec.meta.get('source', '')!r}: no receiver connected to stream {name!r} within {wait:g} s; "
                "start `dualgrasp record` or `dualgrasp live` first, or pass --wait 0"
            )
        T = rec.n_frames
        t_rel = (rec.t - rec.t[0]) / speed
        start = pylsl.local_clock() + 0.01
        ts = start + t_rel
        i = chunks = 0
        max_lag = 0.0
        wall0 = time.perf_counter()
        next_wake = start
        diodes, fsr = rec.diodes, rec.fsr
        while i < T:
            if stop is not None and stop.is_set():
                break
            now = pylsl.local_clock()
            j = int(np.searchsorted(ts, now, side="right"))
            if j > i:
                outlets.push(ts[i:j], diodes[i:j], None if fsr is None else fsr[i:j])
                max_lag = max(max_lag, now - ts[i])
                chunks += 1
                i = j
                if on_chunk is not None:
                    on_chunk(i, T)
            if i >= T:
                break
            next_wake = max(next_wake + chunk_seconds, ts[i])
            delay = next_wake - pylsl.local_clock()
            if delay > 0:
                time.sleep(delay)
        end = pylsl.local_clock()
        return ReplayReport(frames=i, chunks=chunks, stream_seconds=float(t_rel[i - 1]) if i else 0.0,
                            wall_seconds=time.perf_counter() - wall0, max_lag_s=max_lag,
                            end_drift_s=float(end - ts[i - 1]) if i else 0.0, source_id=outlets.source_id,
                            t0_lsl=float(start))
    finally:
        if own:
            # let receivers drain the last chunk before the outlets go away
            time.sleep(0.2)
            outlets.close()


# -- in: a source of aligned frames ---------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Block:
    """Aligned frames from the streams: ``t [k]`` LSL seconds (clock-synchronised to this machine),
    ``diodes [k, 2, 9, 3]`` metres (NaN unseen), ``fsr [k, 2, 5]`` or None."""

    t: np.ndarray
    diodes: np.ndarray
    fsr: np.ndarray | None

    def __len__(self) -> int:
        return int(self.t.shape[0])


def _predicate(stype: str, name: str | None, source_id: str | None, suffix: str) -> str:
    parts = [f"type='{stype}'"]
    if name:
        parts.append(f"(name='{name}' or name='{name}_{suffix}')")
    if source_id:
        parts.append(f"(source_id='{source_id}' or source_id='{source_id}_{suffix}')")
    return " and ".join(parts)


#: [s] how often a wait for streams looks at what liblsl's background resolver found: between looks Python
#: runs its signal handlers, so that Ctrl-C / SIGTERM stop a wait for streams at once, not at its timeout
RESOLVE_POLL = 0.05


def _resolve_one(stype: str, name, source_id, suffix: str, timeout: float):
    pylsl = _lsl()
    if not (math.isfinite(timeout) and timeout > 0):  # liblsl waits forever for a negative timeout
        raise StreamError(f"the stream timeout must be a positive number of seconds, got {timeout}")
    pred = _predicate(stype, name, source_id, suffix)
    resolver = pylsl.ContinuousResolver(pred=pred, forget_after=2.0)
    try:
        deadline = time.monotonic() + timeout
        found = resolver.results()
        while not found and time.monotonic() < deadline:
            time.sleep(RESOLVE_POLL)
            found = resolver.results()
        if found:  # one more look: a second stream of the same kind answers within the same wave
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
            found = resolver.results() or found
    finally:
        del resolver
    if not found:
        raise StreamError(
            f"no LSL stream of type {stype!r}"
            + (f" named {name!r}" if name else "") + (f" with source id {source_id!r}" if source_id else "")
            + f" found within {timeout:g} s (loopback: {_mode == 'loopback'}); start `dualgrasp replay` or the "
            "mocap software, or pass --name/--source-id"
        )
    if len(found) > 1:
        # a second resolve wave may list the same stream twice
        uniq = {f.uid(): f for f in found}
        found = list(uniq.values())
    if len(found) > 1:
        desc = ", ".join(f"{f.name()!r} ({f.source_id()!r} on {f.hostname()})" for f in found)
        raise StreamError(f"several LSL streams of type {stype!r} found: {desc}; choose one with --name or --source-id")
    return found[0]


class LslSource:
    """Receive the mocap and FSR streams and hand out time-aligned :class:`Block` s.

    Parameters
    ----------
    name, source_id : str, optional
        Restrict the streams resolved (a replay's ``name`` or ``source_id``, with or without the
        ``_mocap`` / ``_fsr`` suffix).
    layout : GloveLayout, optional
        Maps channel labels to diodes and FSR channels (default: the default layout).
    with_fsr : bool
        Also receive the FSR stream (required then).
    timeout : float
        Seconds to wait for each stream to appear.
    dejitter : bool
        Add LSL's ``proc_dejitter`` (for streams whose time stamps were taken on arrival).
    fsr_snap : float
        An FSR sample within this many seconds of a mocap sample is taken as it is (no interpolation).
    fsr_wait : float
        How long (seconds of stream time) a mocap frame waits for the FSR sample after it; past that the last
        FSR reading is held (counted in ``fsr_held``).
    """

    def __init__(self, name: str | None = None, source_id: str | None = None, layout: GloveLayout | None = None,
                 with_fsr: bool = True, timeout: float = 10.0, dejitter: bool = False, fsr_snap: float = 1e-4,
                 fsr_wait: float = 0.25):
        pylsl = _lsl()
        self.layout = layout or default_layout()
        flags = pylsl.proc_clocksync | pylsl.proc_monotonize | (pylsl.proc_dejitter if dejitter else 0)
        self.fsr_snap = float(fsr_snap)
        self.fsr_wait = float(fsr_wait)
        self.fsr_held = 0
        self.nudged = 0
        info = _resolve_one(MOCAP_TYPE, name, source_id, "mocap", timeout)
        self.mocap = pylsl.StreamInlet(info, max_buflen=360, processing_flags=flags)
        try:
            full = self.mocap.info(timeout)
        except Exception as exc:  # pylsl.TimeoutError, LostError
            raise StreamError(f"LSL stream {info.name()!r}: cannot read its description ({exc})") from None
        self.mocap_info = {"name": full.name(), "source_id": full.source_id(), "hostname": full.hostname(),
                           "uid": full.uid(), "rate": full.nominal_srate(), "channels": full.channel_count()}
        self._mindex, self._mscale = _mocap_mapping(full, self.layout)
        self._mflat = self._mindex.reshape(-1)
        self._mscale_flat = self._mscale.reshape(-1)
        self.fsr = None
        self.fsr_info = None
        if with_fsr:
            finfo = _resolve_one(FSR_TYPE, name, source_id, "fsr", timeout)
            self.fsr = pylsl.StreamInlet(finfo, max_buflen=360, processing_flags=flags)
            try:
                ffull = self.fsr.info(timeout)
            except Exception as exc:
                raise StreamError(f"LSL stream {finfo.name()!r}: cannot read its description ({exc})") from None
            self.fsr_info = {"name": ffull.name(), "source_id": ffull.source_id(), "hostname": ffull.hostname(),
                             "uid": ffull.uid(), "rate": ffull.nominal_srate(), "channels": ffull.channel_count()}
            self._findex = _fsr_mapping(ffull, self.layout).reshape(-1)
        try:
            self.mocap.open_stream(timeout)
            if self.fsr is not None:
                self.fsr.open_stream(timeout)
        except Exception as exc:
            raise StreamError(f"cannot open the LSL streams ({exc})") from None
        self.rate = float(self.mocap_info["rate"])
        self._mt = np.zeros(0)
        self._mv = np.zeros((0, 2, len(DIODE_ROLES), 3))
        self._ft = np.zeros(0)
        self._fv = np.zeros((0, N_FSR))
        self._last_t = -np.inf
        self.received = 0
        self._got_nothing = True
        self.last_arrival = time.monotonic()

    # -- pulling ----------------------------------------------------------------------------------------
    def _pull(self, inlet, timeout: float):
        try:
            x, ts = inlet.pull_chunk(timeout=timeout, max_samples=8192, as_numpy=True)
        except Exception as exc:  # pylsl.LostError
            raise StreamError(f"LSL stream lost ({type(exc).__name__}: {exc})") from None
        if x is None or len(ts) == 0:
            return None, None
        return np.asarray(x, dtype=np.float64).reshape(len(ts), -1), np.asarray(ts, dtype=np.float64)

    def poll(self, timeout: float = 0.05) -> Block | None:
        """Pull what has arrived (waiting up to ``timeout`` s for mocap) and return the frames that are
        aligned, or None."""
        x, ts = self._pull(self.mocap, timeout)
        self._got_nothing = ts is None
        if ts is not None:
            self.last_arrival = time.monotonic()
            self.received += len(ts)
            d = np.full((len(ts), N_MOCAP), np.nan)
            ok = self._mflat >= 0
            d[:, ok] = x[:, self._mflat[ok]] * self._mscale_flat[ok]
            self._mt = np.concatenate([self._mt, ts])
            self._mv = np.concatenate([self._mv, d.reshape(len(ts), 2, len(DIODE_ROLES), 3)])
        if self.fsr is not None:
            fx, fts = self._pull(self.fsr, 0.0)
            if fts is not None:
                self._ft = np.concatenate([self._ft, fts])
                self._fv = np.concatenate([self._fv, fx[:, self._findex]])
        return self._emit(final=False)

    def drain(self) -> Block | None:
        """Every frame still held back (at the end of a recording), FSR held where it did not arrive."""
        return self._emit(final=True)

    def _emit(self, final: bool) -> Block | None:
        if self._mt.size == 0:
            return None
        if self.fsr is None:
            k = self._mt.size
        elif self._ft.size == 0:
            k = self._mt.size if (final or self._mt[-1] - self._mt[0] > self.fsr_wait) else 0
        else:
            ready = self._mt <= self._ft[-1] + self.fsr_snap
            waited = self._mt <= self._mt[-1] - self.fsr_wait
            k = int(np.count_nonzero(ready | waited)) if not final else self._mt.size
            # frames are emitted in order: the first frame that is not ready ends the block
            bad = np.flatnonzero(~(ready | waited))
            if not final and bad.size:
                k = int(bad[0])
        if k == 0:
            return None
        t = self._mt[:k].copy()
        diodes = self._mv[:k]
        fsr = self._align_fsr(t) if self.fsr is not None else None
        self._mt = self._mt[k:]
        self._mv = self._mv[k:]
        # strictly increasing time stamps (monotonize allows equal ones)
        prev = self._last_t
        for i in range(k):
            if t[i] <= prev:
                t[i] = np.nextafter(prev, np.inf)
                self.nudged += 1
            prev = t[i]
        self._last_t = prev
        return Block(t=t, diodes=diodes, fsr=fsr)

    def _align_fsr(self, t: np.ndarray) -> np.ndarray:
        k = len(t)
        ft, fv = self._ft, self._fv
        out = np.empty((k, N_FSR))
        if ft.size == 0:
            out[:] = 0.0
            self.fsr_held += k
            return out.reshape(k, 2, len(FINGERS))
        j = np.searchsorted(ft, t)  # ft[j-1] < t <= ft[j]
        jl = np.clip(j - 1, 0, ft.size - 1)
        jr = np.clip(j, 0, ft.size - 1)
        tl, tr = ft[jl], ft[jr]
        w = np.where(tr > tl, (t - tl) / np.where(tr > tl, tr - tl, 1.0), 0.0)
        w = np.clip(w, 0.0, 1.0)
        out[:] = fv[jl] * (1 - w)[:, None] + fv[jr] * w[:, None]
        near_l = np.abs(t - tl) <= self.fsr_snap
        near_r = np.abs(t - tr) <= self.fsr_snap
        out[near_l] = fv[jl[near_l]]
        out[near_r] = fv[jr[near_r]]
        held = t > ft[-1] + self.fsr_snap
        if held.any():
            out[held] = fv[-1]
            self.fsr_held += int(held.sum())
        # keep one FSR sample before the next mocap frame for the next interpolation
        keep = max(0, int(np.searchsorted(ft, t[-1])) - 1)
        self._ft, self._fv = ft[keep:], fv[keep:]
        return out.reshape(k, 2, len(FINGERS))

    def blocks(self, duration: float | None = None, idle: float | None = 10.0,
               stop: threading.Event | None = None, poll: float = 0.05) -> Iterator[Block]:
        """Yield blocks until ``duration`` seconds of stream time (from the first frame), ``idle`` seconds
        without data, or ``stop`` is set; then the held-back frames."""
        t0 = None
        while True:
            if stop is not None and stop.is_set():
                break
            b = self.poll(poll)
            if b is not None:
                if t0 is None:
                    t0 = float(b.t[0])
                if duration is not None and b.t[-1] - t0 >= duration:
                    keep = b.t - t0 < duration
                    yield Block(b.t[keep], b.diodes[keep], None if b.fsr is None else b.fsr[keep])
                    return
                yield b
            # idle: only when this poll found nothing (a slow consumer must not mistake its own delay for it)
            if self._got_nothing and idle is not None and idle > 0 and time.monotonic() - self.last_arrival > idle:
                break
        b = self.drain()
        if b is not None:
            if duration is not None and t0 is not None:
                keep = b.t - t0 < duration
                b = Block(b.t[keep], b.diodes[keep], None if b.fsr is None else b.fsr[keep])
            if len(b):
                yield b

    def time_corrections(self) -> dict:
        out = {}
        for key, inlet in (("mocap", self.mocap), ("fsr", self.fsr)):
            if inlet is None:
                continue
            try:
                out[key] = float(inlet.time_correction(1.0))
            except Exception:
                out[key] = float("nan")
        return out

    def close(self) -> None:
        for inlet in (self.mocap, self.fsr):
            if inlet is not None:
                try:
                    inlet.close_stream()
                except Exception:
                    pass
        self.mocap = self.fsr = None

    def __enter__(self) -> "LslSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- recording -------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class RecordReport:
    """What :func:`record` wrote: ``frames``; ``stream_seconds`` from first to last frame; ``fsr_held``
    frames whose FSR reading was held rather than aligned; ``late_frames`` intervals longer than 1.5 nominal
    sample periods (lost or late samples at the source); ``t0_lsl`` the LSL time of frame 0."""

    path: str
    frames: int
    stream_seconds: float
    fsr_held: int
    late_frames: int
    t0_lsl: float
    time_corrections: dict


def record(path: str | Path, *, duration: float | None = None, name: str | None = None,
           source_id: str | None = None, layout: GloveLayout | None = None, with_fsr: bool = True,
           timeout: float = 10.0, idle: float | None = 10.0, flush_seconds: float = 0.25,
           dejitter: bool = False, stop: threading.Event | None = None,
           on_block: Callable[[int], None] | None = None, overwrite: bool = False) -> RecordReport:
    """Record the mocap and FSR streams to a native HDF5 recording at ``path``, in chunks.

    Time stamps are stored relative to the first mocap frame (``t[0] = 0``; its LSL time is in the file's
    ``meta["lsl_t0"]``). The file is flushed every ``flush_seconds`` of data, so that a recorder killed at any
    moment leaves a readable file missing at most the last ``flush_seconds`` plus one pull (~0.05 s) plus the
    FSR alignment wait (``fsr_wait``, 0.25 s). Stops after ``duration`` seconds, after ``idle`` seconds without
    data, or when ``stop`` is set (and on Ctrl-C, closing the file properly).
    """
    if Path(path).exists() and not overwrite:
        raise StreamError(f"{path}: already exists; choose another name or pass --force to overwrite it")
    from dualgrasp_fg.io import RecordingWriter

    path = Path(path)
    src = LslSource(name=name, source_id=source_id, layout=layout, with_fsr=with_fsr, timeout=timeout,
                    dejitter=dejitter)
    writer = None
    t0 = None
    n = late = 0
    last_t = None
    try:
        meta = {"source": f"lsl:{src.mocap_info['name']}", "generator": "dualgrasp record",
                "lsl_mocap": str(src.mocap_info), "lsl_fsr": str(src.fsr_info)}
        period = 1.0 / src.rate if src.rate > 0 else None
        for b in src.blocks(duration=duration, idle=idle, stop=stop):
            if writer is None:  # opened at the first frame, so that its LSL time goes into the header
                t0 = float(b.t[0])
                writer = RecordingWriter(path, layout=default_layout(), meta={**meta, "lsl_t0": repr(t0)},
                                         rate=src.rate if src.rate > 0 else float("nan"),
                                         with_fsr=src.fsr is not None, flush_seconds=flush_seconds, overwrite=True)
            t = b.t - t0
            if period is not None:
                d = np.diff(np.concatenate([[last_t], t])) if last_t is not None else np.diff(t)
                late += int(np.count_nonzero(d > 1.5 * period))
            last_t = float(t[-1])
            writer.append(t, b.diodes, b.fsr)
            n += len(b)
            if on_block is not None:
                on_block(n)
    finally:
        corr = src.time_corrections() if src.mocap is not None else {}
        src.close()
        if writer is not None:
            writer.close()
    if n == 0:
        raise StreamError(f"{path}: no frame arrived from {src.mocap_info['name']!r}; the file has no data")
    return RecordReport(path=str(path), frames=n, stream_seconds=float(last_t or 0.0), fsr_held=src.fsr_held,
                        late_frames=late, t0_lsl=float(t0), time_corrections=corr)
