"""Many recordings at once: every recording of a folder (or glob) reconstructed, resumable, serially or on Dask.

>>> results = reconstruct_many("sessions/", "models/", method="graph")        # doctest: +SKIP
>>> [r.recording for r in results if r.status == "failed"]                    # doctest: +SKIP

Each recording ``REC`` gets its own folder ``OUT/<REC's stem>/`` with the model ``MODEL.json``, made by the
one pipeline (:func:`dualgrasp_fg.pipeline.reconstruct`) and written as ``dualgrasp reconstruct`` writes it
(:func:`~dualgrasp_fg.model.save_model`: a temporary file, fsynced, renamed into place — a killed run never
leaves a half model that looks finished). ``OUT/summary.csv`` has one row per recording
(:data:`SUMMARY_COLUMNS`).

Resuming: a recording whose folder already holds a *finished* model — one that loads, of the same method,
made from the same data (``meta["recording_fingerprint"]``, the content fingerprint of
:func:`dualgrasp_fg.io.recording_fingerprint`) — is not reconstructed again (status ``"skipped"``; its row
is rebuilt from the file). A model there of another method or of other data is never overwritten without
``force``: that recording fails with a line saying so. A recording that cannot be read or reconstructed
fails with its one-line error and the others go on.

Where the work runs: ``client=None`` runs the recordings one after the other in this process (nothing beyond
the core is needed); a ``distributed.Client`` (Dask, the ``bench`` extra: ``pip install
'dualgrasp_fg[bench]'``) spreads them over its workers, which must see the same files (paths are resolved to
absolute ones first). A worker process that dies (e.g. out of memory on a long graph solve) fails only its
recording. The warnings count needs Python's warnings machinery, which is one per process: threads of one
process (a ``processes=False`` cluster) take turns reconstructing, so use worker processes for speed.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import glob
import io
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import DualgraspError

if TYPE_CHECKING:
    from .layout import GloveLayout

__all__ = ["BATCH_EXTRA", "MODEL_NAME", "SUMMARY_NAME", "SUMMARY_COLUMNS", "STATUSES", "BatchError",
           "BatchResult", "find_recordings", "output_folders", "prepare_out_folder", "reconstruct_one", "reconstruct_many",
           "summary_text", "count_statuses", "local_client", "connect"]

#: what to install for the Dask runners
BATCH_EXTRA = "pip install 'dualgrasp_fg[bench]'"
#: the model's file name inside a recording's folder
MODEL_NAME = "MODEL.json"
#: the summary's file name in the output folder
SUMMARY_NAME = "summary.csv"
#: a recording's outcome: reconstructed now, finished earlier (kept), or failed (with its error)
STATUSES = ("ok", "skipped", "failed")


class BatchError(DualgraspError):
    """A batch that cannot start: no recordings found, two recordings for one folder, no Dask, a bad output."""


@dataclasses.dataclass(frozen=True)
class BatchResult:
    """One recording's outcome and its model's figures (None where they do not apply).

    Attributes
    ----------
    recording : str
        The recording's path (absolute).
    status : str
        One of :data:`STATUSES`.
    method : str
        The estimator asked for.
    model : str or None
        The path of its MODEL.json (None when it failed).
    seconds : float
        This run's wall time for the recording [s] (reading, reconstructing, writing; for a skipped one the
        reading and the check).
    pipeline_seconds : float or None
        The model's own reconstruction time [s] (``meta["pipeline_seconds"]``), also for a skipped one.
    frames, duration_s, grasps
        The recording's frame count and length [s], and the model's grasp count.
    final_t_s, final_x_m, final_y_m, final_z_m, final_rotation_deg
        The final pose (object frame = world at the first held frame): its time, the object frame's
        position [m] and its rotation from the first held frame [deg].
    final_position_error_m, final_rotation_error_deg, final_pose_nees
        Against the recording's ground truth, where it has one (the keys of ``dualgrasp evaluate``).
    warnings : int or None
        The warnings the reconstruction raised (``GraphWarning``, ``SVDWarning``, ...), kept in the model's
        ``meta["batch_warnings"]`` so that a skipped model reports them too; None for a model made elsewhere.
    error : str or None
        The one-line reason it failed.
    """

    recording: str
    status: str
    method: str
    model: str | None = None
    seconds: float = 0.0
    pipeline_seconds: float | None = None
    frames: int | None = None
    duration_s: float | None = None
    grasps: int | None = None
    final_t_s: float | None = None
    final_x_m: float | None = None
    final_y_m: float | None = None
    final_z_m: float | None = None
    final_rotation_deg: float | None = None
    final_position_error_m: float | None = None
    final_rotation_error_deg: float | None = None
    final_pose_nees: float | None = None
    warnings: int | None = None
    error: str | None = None

    def row(self) -> dict[str, Any]:
        """The summary row: :data:`SUMMARY_COLUMNS` to values."""
        return dataclasses.asdict(self)


#: the columns of summary.csv, in order (the fields of :class:`BatchResult`)
SUMMARY_COLUMNS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(BatchResult))


# -- which recordings, which folders ---------------------------------------------------------------------
def find_recordings(sources: str | Path | Iterable[str | Path], *, exclude: str | Path | None = None) -> list[Path]:
    """The recordings named by ``sources``: absolute paths, in the order found, each once.

    Parameters
    ----------
    sources : path, glob pattern, or an iterable of them
        A folder gives its files with an extension :func:`dualgrasp_fg.readers.reader_extensions` knows (not
        its subfolders); an existing file gives itself; anything else is a glob pattern (``**`` reaches into
        subfolders) whose matching files are taken whatever their extension (one that no reader knows then
        fails with its error, like any unreadable recording).
    exclude : path, optional
        A folder whose files are never taken (the batch's own output folder).

    Raises
    ------
    BatchError
        A source that is no folder, no file and matches nothing; or no recording at all.
    """
    from .readers import reader_extensions

    items = [sources] if isinstance(sources, (str, Path)) else list(sources)
    known = set(reader_extensions())
    skip = Path(exclude).resolve() if exclude is not None else None
    found: dict[Path, None] = {}
    inside = 0
    for item in items:
        p = Path(item)
        if p.is_dir():
            paths = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in known)
        elif p.is_file():
            paths = [p]
        else:
            paths = sorted(Path(m) for m in glob.glob(str(item), recursive=True) if Path(m).is_file())
            if not paths:
                raise BatchError(f"{item}: no such folder or file, and no file matches it as a pattern; "
                                 "give a folder of recordings, a recording or a glob such as 'data/*.c3d'")
        for f in paths:
            r = f.resolve()
            if skip is None or not r.is_relative_to(skip):
                found[r] = None
            else:
                inside += 1
    if not found and inside:
        raise BatchError(f"every file found in {', '.join(str(i) for i in items)} lies inside the output folder "
                         f"{skip}; choose an --out outside the recordings' folder")
    if not found:
        raise BatchError(f"no recordings in {', '.join(str(i) for i in items)} (extensions read: "
                         f"{', '.join(sorted(known))}); give a folder of recordings or a glob")
    return list(found)


def output_folders(recordings: Sequence[Path], out: str | Path) -> dict[Path, Path]:
    """``recording -> out/<stem>``; two recordings with one stem are refused (their models would collide).

    Raises
    ------
    BatchError
        Naming both recordings and what to do.
    """
    folders: dict[Path, Path] = {}
    by_name: dict[str, Path] = {}
    for rec in recordings:
        name = Path(rec).stem
        if name in by_name:
            raise BatchError(f"{by_name[name]} and {rec} would both write {Path(out) / name / MODEL_NAME}; "
                             "rename one, or run them into separate output folders")
        by_name[name] = Path(rec)
        folders[Path(rec)] = Path(out) / name
    return folders


# -- one recording ----------------------------------------------------------------------------------------
#: the warnings machinery is process-wide: threads of one process take turns in :func:`_reconstruct_caught`
_WARNINGS_LOCK = threading.Lock()


def _one_line(exc: BaseException) -> str:
    """An exception as one line: a library error by its message, anything else with its type."""
    text = str(exc) if isinstance(exc, DualgraspError) else f"internal error: {type(exc).__name__}: {exc}"
    return " ".join(text.split())[:500]


def _finished(model_file: Path, method: str, fingerprint: str):
    """The model at ``model_file`` if it is finished for this recording and method; None if there is none.

    Raises
    ------
    BatchError
        A file there that is no valid model, or a model of another method or other data (kept: ``force``
        replaces it).
    """
    from .model import load_model

    if not model_file.exists():
        return None
    try:
        model = load_model(model_file)
    except DualgraspError as exc:
        raise BatchError(f"{model_file}: is not a valid model ({exc}); delete it or pass --force to "
                         "reconstruct this recording again") from None
    if model.method != method:
        raise BatchError(f"{model_file}: holds a {model.method} model, not {method}; use another --out for "
                         f"{method}, or pass --force to replace it")
    if model.meta.get("recording_fingerprint") != fingerprint:
        raise BatchError(f"{model_file}: was made from other data than this recording (content fingerprint "
                         "differs); pass --force to reconstruct it again, or use another --out")
    return model


def _reconstruct_caught(rec, method: str, estimator_params):
    """The pipeline's result and the one-line text of every warning it raised."""
    from .pipeline import reconstruct

    with _WARNINGS_LOCK, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = reconstruct(rec, method, estimator_params=estimator_params)
    return result, [" ".join(f"{w.category.__name__}: {w.message}".split()) for w in caught]


def _remove_leftovers(folder: Path) -> None:
    """Temporary files of a killed earlier write of the model (never the model itself)."""
    for tmp in folder.glob(f".{MODEL_NAME}.*.part.json"):
        tmp.unlink(missing_ok=True)


def _figures(model, rec) -> dict[str, Any]:
    """The summary's figures of ``model`` (and, where ``rec`` has ground truth, its final-pose errors)."""
    from .geometry import rotation_angle

    T = np.asarray(model.final_world_T_object) if len(model.t) else None
    out: dict[str, Any] = {
        "pipeline_seconds": _num(model.meta.get("pipeline_seconds")), "frames": int(rec.n_frames),
        "duration_s": float(rec.duration), "grasps": len(model.grasps),
        "final_t_s": _num(model.t[-1]) if T is not None else None,
        "warnings": (len(model.meta["batch_warnings"]) if isinstance(model.meta.get("batch_warnings"), list)
                     else None),
    }
    if T is not None:
        out.update(final_x_m=_num(T[0, 3]), final_y_m=_num(T[1, 3]), final_z_m=_num(T[2, 3]),
                   final_rotation_deg=_num(np.degrees(float(rotation_angle(T[:3, :3])))))
    if rec.truth is not None:
        from .evaluate import evaluate

        m = evaluate(model, rec)
        out.update({k: _num(m.get(k)) for k in ("final_position_error_m", "final_rotation_error_deg",
                                                "final_pose_nees")})
    return out


def _num(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if np.isfinite(v) else None


def reconstruct_one(recording: str | Path, folder: str | Path, method: str = "graph", *,
                    layout: str | Path | GloveLayout | None = None, force: bool = False,
                    estimator_params=None) -> BatchResult:
    """Reconstruct one recording into ``folder/MODEL.json`` unless a finished model is there; never raises.

    The task :func:`reconstruct_many` runs (in this process or on a Dask worker). The model is the
    pipeline's (:func:`dualgrasp_fg.pipeline.reconstruct`), with the recording's content fingerprint and
    the warnings raised (``meta["recording_fingerprint"]``, ``meta["batch_warnings"]``).

    Parameters
    ----------
    recording : path
        Any format :func:`dualgrasp_fg.read_recording` reads.
    folder : path
        The recording's own output folder (created if missing; its parent must exist).
    method : str
        ``"svd"`` or ``"graph"``.
    layout : path or GloveLayout, optional
        A LAYOUT.toml (or a loaded layout) for every recording.
    force : bool
        Reconstruct (and replace the model) even where a model is there.
    estimator_params : optional
        The estimator's parameters (``GraphParams`` / ``SVDParams``), as for :func:`reconstruct`.

    Returns
    -------
    BatchResult
        ``status`` ``"ok"``, ``"skipped"`` or ``"failed"`` (with ``error``, one line).
    """
    from .io import recording_fingerprint
    from .model import save_model
    from .readers import read_recording

    t0 = time.perf_counter()
    rec_path, model_file = str(recording), Path(folder) / MODEL_NAME
    try:
        rec = read_recording(rec_path, layout)
        fingerprint = recording_fingerprint(rec)
        model = None if force else _finished(model_file, method, fingerprint)
        status = "skipped" if model is not None else "ok"
        if model is None:
            result, caught = _reconstruct_caught(rec, method, estimator_params)
            model = dataclasses.replace(result.model, meta={**dict(result.model.meta), "batch_warnings": caught,
                                                            "recording_fingerprint": fingerprint})
            Path(folder).mkdir(exist_ok=True)
            _remove_leftovers(Path(folder))
            save_model(model, model_file)
        figures = _figures(model, rec)
    except Exception as exc:  # one recording's failure is its row, not the batch's end
        return BatchResult(rec_path, "failed", method, seconds=time.perf_counter() - t0, error=_one_line(exc))
    return BatchResult(rec_path, status, method, model=str(model_file), seconds=time.perf_counter() - t0, **figures)


# -- many recordings --------------------------------------------------------------------------------------
def prepare_out_folder(out: str | Path) -> Path:
    """``out`` as a writable folder (created if missing; its parent must exist); a :class:`BatchError` if it
    cannot be one."""
    import os

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise BatchError(f"--out {out}: is a file, not a folder; choose another --out")
    if not out.exists():
        parent = out.parent if str(out.parent) else Path(".")
        if not parent.is_dir():
            raise BatchError(f"--out {out}: its folder {parent} does not exist; create it first or choose another --out")
        try:
            out.mkdir()
        except OSError as exc:
            raise BatchError(f"--out {out}: cannot create the folder ({exc.strerror}); choose another --out") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise BatchError(f"--out {out}: the folder is not writable; choose another --out")
    return out


def _run(tasks: list[tuple[Path, Path]], run_one: Callable[[Path, Path], BatchResult], client,
         done: Callable[[int, BatchResult], None], method: str) -> None:
    """Every task, serially (``client=None``) or on the Dask client; ``done(index, result)`` as each ends."""
    if client is None:
        for i, (rec, folder) in enumerate(tasks):
            done(i, run_one(rec, folder))
        return
    import uuid

    from distributed import as_completed

    run = uuid.uuid4().hex[:8]  # fresh keys: never a cached result of an earlier run
    futures = {client.submit(run_one, rec, folder, key=f"batch-{run}-{i}-{rec.stem}", pure=False): i
               for i, (rec, folder) in enumerate(tasks)}
    for fut in as_completed(futures):
        i = futures[fut]
        try:
            result = fut.result()
        except Exception as exc:  # the worker died (e.g. out of memory) or the task could not be sent
            result = BatchResult(str(tasks[i][0]), "failed", method,
                                 error=f"the Dask task failed: {_one_line(exc)} (a worker that died of memory? "
                                 "try fewer --workers)")
        done(i, result)


def reconstruct_many(recordings: str | Path | Iterable[str | Path], out: str | Path, method: str = "graph",
                     client=None, *, layout: str | Path | GloveLayout | None = None, force: bool = False,
                     estimator_params=None, progress: bool = False,
                     on_result: Callable[[BatchResult], None] | None = None) -> list[BatchResult]:
    """Reconstruct every recording into ``out/<stem>/MODEL.json`` and write ``out/summary.csv``.

    Parameters
    ----------
    recordings : path, glob, or an iterable of them
        As :func:`find_recordings` (files inside ``out`` are never taken).
    out : path
        The output folder (created if missing; its parent must exist).
    method : str
        ``"svd"`` or ``"graph"``.
    client : distributed.Client, optional
        Where to run; None: serially in this process.
    layout, force, estimator_params
        As :func:`reconstruct_one`, for every recording.
    progress : bool
        A progress bar on stderr (tqdm).
    on_result : callable(BatchResult), optional
        Called as each recording finishes (in the order they finish).

    Returns
    -------
    list of BatchResult
        In the order of :func:`find_recordings`; summary.csv has the same rows.

    Raises
    ------
    BatchError
        Before any work: an unknown method, no recordings, two recordings for one folder, an output folder
        that cannot be used. A recording's own failure is its result, never an exception.
    LayoutError
        Before any work: a ``layout`` file that cannot be read.
    """
    from functools import partial

    from .pipeline import METHODS

    if method not in METHODS:
        raise BatchError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    out = Path(out).resolve()
    found = find_recordings(recordings, exclude=out)
    folders = output_folders(found, out)
    prepare_out_folder(out)
    tasks = list(folders.items())
    if isinstance(layout, (str, Path)):  # read once, before any work: a bad file is one error, not one per recording
        from .layout import load_layout

        layout = load_layout(Path(layout))
    run_one = partial(_task, method=method, layout=layout,
                      force=force, estimator_params=estimator_params)
    results: list[BatchResult | None] = [None] * len(tasks)
    with _bar(len(tasks), method, progress) as bar:
        def done(i: int, r: BatchResult) -> None:
            results[i] = r
            if on_result is not None:
                on_result(r)
            bar(r)

        _run(tasks, run_one, client, done, method)
    final = [r for r in results if r is not None]
    from ._output import write_text

    write_text(out / SUMMARY_NAME, summary_text(final), "the batch summary")
    return final


def _task(recording: Path, folder: Path, *, method: str, layout, force: bool, estimator_params) -> BatchResult:
    return reconstruct_one(recording, folder, method, layout=layout, force=force, estimator_params=estimator_params)


@contextlib.contextmanager
def _bar(total: int, method: str, show: bool) -> Iterator[Callable[[BatchResult], None]]:
    """A tqdm bar on stderr counting finished recordings (failures in its postfix); a no-op when not shown."""
    if not show:
        yield lambda r: None
        return
    from tqdm import tqdm

    bar = tqdm(total=total, desc=f"batch {method}", unit="rec", file=sys.stderr, leave=False)
    failed = 0

    def update(r: BatchResult) -> None:
        nonlocal failed
        failed += r.status == "failed"
        bar.set_postfix(failed=failed, refresh=False)
        bar.update(1)

    try:
        yield update
    finally:
        bar.close()


def summary_text(results: Iterable[BatchResult]) -> str:
    """summary.csv's text: a header of :data:`SUMMARY_COLUMNS`, one row per result (empty cell for None)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in results:
        w.writerow({k: ("" if v is None else (f"{v:.6g}" if isinstance(v, float) else v)) for k, v in r.row().items()})
    return buf.getvalue()


# -- Dask -------------------------------------------------------------------------------------------------
def _distributed():
    """The ``distributed`` module, or a :class:`BatchError` saying what to install."""
    try:
        import distributed
    except ImportError:
        raise BatchError(f"dualgrasp batch runs on Dask, which is not installed: {BATCH_EXTRA} "
                         "(or reconstruct in this process with --serial)") from None
    return distributed


@contextlib.contextmanager
def local_client(workers: int | None = None) -> Iterator[Any]:
    """A Dask ``Client`` on a fresh local cluster (:func:`dualgrasp_fg.bench.local_client`: ``workers``
    single-threaded processes on 127.0.0.1, default the cores), or a :class:`BatchError` without Dask."""
    _distributed()
    from .bench import local_client as bench_local_client

    with bench_local_client(workers) as client:
        yield client


@contextlib.contextmanager
def connect(address: str, timeout: float = 10.0) -> Iterator[Any]:
    """A Dask ``Client`` on the existing scheduler at ``address`` (``tcp://host:port``;
    :func:`dualgrasp_fg.bench.connect`), or a :class:`BatchError` without Dask."""
    _distributed()
    from .bench import connect as bench_connect

    with bench_connect(address, timeout=timeout) as client:
        yield client


def count_statuses(results: Iterable[BatchResult]) -> Mapping[str, int]:
    """How many results have each status of :data:`STATUSES`."""
    counts = dict.fromkeys(STATUSES, 0)
    for r in results:
        counts[r.status] = counts.get(r.status, 0) + 1
    return counts
