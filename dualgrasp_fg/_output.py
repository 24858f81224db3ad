"""The one way this library writes an output file: checked first, written whole or not at all.

Every ``save_*`` function and every command goes through :func:`check_output` (before any work starts) and
:func:`atomic_write` (at the end):

- :func:`check_output` refuses a target whose folder is missing or not writable, whose extension is not one
  the writer makes, that exists already (unless ``force``), or that is one of the command's inputs (never,
  ``force`` or not; compared by resolved path and :func:`os.path.samefile`).
- :func:`atomic_write` writes to a temporary file in the target's folder, flushes and fsyncs it, then
  :func:`os.replace` s it over the target. A process killed at any moment, a full disk or an error leaves
  either the previous file or the new one, never a truncated mix; a write error becomes one
  :class:`OutputError` naming the file and what to do.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from .errors import DualgraspError

__all__ = ["OutputError", "check_output", "atomic_write", "write_text", "same_file"]


class OutputError(DualgraspError):
    """An output that cannot be written where asked (folder, extension, existing file, input, disk)."""


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether ``a`` and ``b`` name the same file (resolved paths, or the same inode where both exist)."""
    pa, pb = Path(a), Path(b)
    if pa.resolve() == pb.resolve():
        return True
    try:
        return os.path.samefile(pa, pb)
    except OSError:
        return False


def check_output(path: str | Path, *, exts: Iterable[str] | None = None, force: bool = False,
                 inputs: Iterable[str | Path | None] = (), option: str = "--out") -> Path:
    """Check that ``path`` may be written, before any work starts.

    Parameters
    ----------
    path : str or Path
        The target file.
    exts : iterable of str, optional
        The extensions the writer makes, lower case with their dot (``(".json",)``); ``None``: any.
    force : bool
        Replace an existing target (``--force``); an input is refused even so.
    inputs : iterable of paths
        The command's inputs (``None`` entries are skipped); the target must be none of them.
    option : str
        The option that named the target, for the message.

    Returns
    -------
    Path
        ``path`` as a :class:`~pathlib.Path`.

    Raises
    ------
    OutputError
        With one line naming the option, the file and what to do.
    """
    p = Path(path)
    where = f"{option} {p}"
    if exts is not None:
        allowed = tuple(e.lower() for e in exts)
        if p.suffix.lower() not in allowed:
            raise OutputError(f"{where}: the file name must end in {' or '.join(allowed)}, got {p.suffix or 'none'!r}")
    for src in inputs:
        if src is not None and same_file(p, src):
            raise OutputError(f"{where}: is an input of this command ({src}); it is never overwritten, "
                              "choose another output name")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"{where}: the folder {folder} does not exist; create it first or choose another path")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{where}: the folder {folder} is not writable; choose another path")
    if p.is_dir():
        raise OutputError(f"{where}: is a folder; give a file name")
    if p.exists() and not force:
        raise OutputError(f"{where}: already exists; choose another name or pass --force to replace it")
    return p


def _advice(exc: OSError) -> str:
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "free some space on that disk or choose another folder"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "choose a folder you may write to"
    return "check the folder and the disk, then run again"


@contextlib.contextmanager
def atomic_write(path: str | Path, what: str = "the output") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on a clean exit it is fsynced and replaces ``path``.

    The caller writes the whole file to the yielded path (by name: h5py, matplotlib, or :func:`write_text`).
    On any exception the temporary file is removed and ``path`` is left as it was; an :class:`OSError` is
    re-raised as :class:`OutputError` naming ``path``.

    Parameters
    ----------
    path : str or Path
        The target file.
    what : str
        What is written ("the model", "the recording"), for the message.
    """
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    try:
        fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part" + target.suffix, dir=folder)
    except OSError as exc:
        raise OutputError(f"{target}: cannot write {what} ({exc.strerror}); {_advice(exc)}") from None
    os.close(fd)
    tmp = Path(name)
    try:
        os.chmod(tmp, _mode_for(target))  # mkstemp makes 0600; an output gets the mode a plain open() would give
        yield tmp
        _fsync(tmp)
        os.replace(tmp, target)
        _fsync_folder(folder)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        reason = exc.strerror or str(exc)
        raise OutputError(f"{target}: cannot write {what} ({reason}); {_advice(exc)}; "
                          "any previous file there is unchanged") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _mode_for(target: Path) -> int:
    """The permission bits of the file being replaced, else those of a new file under the process umask."""
    try:
        return target.stat().st_mode & 0o777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    """Make the rename durable (a folder fsync; not every file system allows it)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_text(path: str | Path, text: str | Callable[[], str], what: str = "the output") -> Path:
    """Write ``text`` (UTF-8) to ``path`` by :func:`atomic_write`; returns ``path``."""
    target = Path(path)
    with atomic_write(target, what) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text() if callable(text) else text)
            fh.flush()
    return target
