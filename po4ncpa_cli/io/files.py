"""Files on disk, one way each: a received file opened only if it is a regular one
(:func:`open_regular`), and every file po4ncpa writes written atomically and never through a link
(:func:`atomic_path`, :func:`write_bytes_atomic`, :func:`write_json_atomic`,
:func:`write_text_atomic`); the SHA-256 of a file (:func:`file_sha256`).

Files are written atomically: built in memory, written to ``<name>.tmp-<pid>`` in the same
directory, flushed, fsynced, then renamed, so a file is either complete or absent. A write
failure (e.g. a full disk) leaves any earlier file of the same name untouched and no temporary
file behind. A target that is a symbolic link, or a parent folder that is one (below a folder the
caller names as ``inside``), is refused in one line.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import stat
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Optional

from ..errors import UserError


class StorageError(UserError):
    """An episode file that is missing, truncated, corrupt or not ours (one-line message; the CLI
    prints it without traceback and exits with status 2)."""


#: What :func:`open_regular` names a file that is not a regular one, by its ``stat`` type.
_FILE_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _not_regular(path, mode: int) -> Optional[str]:
    """The one-line refusal of ``path`` whose ``st_mode`` is ``mode``, ``None`` for a regular file."""
    if stat.S_ISREG(mode):
        return None
    kind = next((name for test, name in _FILE_KINDS if test(mode)), "not a plain file")
    return f"{path}: not a regular file ({kind}); po4ncpa reads only regular files"


def open_regular(path: Path | str, mode: str = "rb", **kwargs):
    """Open ``path`` for reading, only if it is a regular file (a symbolic link to one is read).

    A FIFO, device, socket or directory is refused with one :class:`StorageError` line
    (``<path>: not a regular file (a FIFO); ...``) instead of blocking on it: the path is checked
    with ``os.stat`` before it is opened, and the descriptor (opened with ``O_NONBLOCK``, which
    a FIFO without a writer does not block on) with ``os.fstat`` after, so a file swapped in
    between is refused too. ``mode``: ``"rb"`` or ``"r"``; ``kwargs`` go to :func:`os.fdopen`
    (``encoding``, ``newline``). A missing or unreadable path raises the plain ``OSError``.
    """
    if mode not in ("r", "rb"):
        raise ValueError(f"open_regular opens files for reading (mode 'r' or 'rb'), not {mode!r}")
    problem = _not_regular(path, os.stat(path).st_mode)
    if problem:
        raise StorageError(problem)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        problem = _not_regular(path, os.fstat(fd).st_mode)
        if problem:
            raise StorageError(problem)
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
        return os.fdopen(fd, mode, **kwargs)
    except BaseException:
        os.close(fd)
        raise


def refuse_linked_target(path: Path | str, inside: Optional[Path | str] = None) -> None:
    """One-line :class:`UserError` when a write of ``path`` would go through a symbolic link: ``path``
    itself, or a folder of it below ``inside`` (default: its parent folder, e.g. a received
    ``<eval>/fits/`` linked elsewhere), is a link. ``inside`` itself may be one (a run directory
    the user named through a link). Reads only."""
    path = Path(path)
    folders = [path.parent] if inside is None else [p for p in path.parents
                                                    if p != Path(inside) and p.is_relative_to(inside)]
    for link in (path, *folders):
        if link.is_symlink():
            raise UserError(f"{link} is a symbolic link; po4ncpa writes {path.name} only into the folder itself, "
                            "never through a link (replace the link by a real folder or file)")


#: A temporary file of :func:`atomic_path` (``<name>.tmp-<pid>``), which a killed writer leaves.
TEMPORARY = re.compile(r".+\.tmp-\d+")


def matching_files(folder: Path, pattern: re.Pattern) -> list[Path]:
    """The regular files directly in ``folder`` whose names match ``pattern`` in full, none of
    them a link; none at all when ``folder`` is a link or not a folder (what a clean-up may
    remove: nothing through a link)."""
    folder = Path(folder)
    if folder.is_symlink() or not folder.is_dir():
        return []
    return [p for p in folder.iterdir() if pattern.fullmatch(p.name) and p.is_file() and not p.is_symlink()]


@contextmanager
def atomic_path(path: Path | str, inside: Optional[Path | str] = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success fsync and rename it onto ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was. An OS error
    (full disk, quota, read-only file system) comes out as one ``OSError`` naming ``path`` with
    the plain system message, whatever library wrote the file (h5py's are several lines long).
    A ``path`` that is a symbolic link, or whose parent folder (every folder below ``inside``,
    when given) is one, is refused in one line (:func:`refuse_linked_target`): a write never goes
    out of the folder being written; a stale temporary file (or link) of the same name is removed,
    not written through.
    """
    path = Path(path)
    refuse_linked_target(path, inside)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    if tmp.is_symlink() or tmp.is_file():
        tmp.unlink()
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno:
            raise OSError(exc.errno, os.strerror(exc.errno), str(path)) from None
        raise


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable (a crash of the machine, not only of the process, keeps it)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory descriptors
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - file systems that refuse it
        pass
    finally:
        os.close(fd)


def write_bytes_atomic(path: Path | str, data, inside: Optional[Path | str] = None) -> Path:
    """Write ``data`` (bytes or a buffer, built in memory) atomically with plain file I/O, so that
    a full disk is one ``OSError`` (ENOSPC), whatever library serialised the data; ``inside``: as
    :func:`atomic_path` (no link below it, default: the parent folder)."""
    path = Path(path)
    with atomic_path(path, inside) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return path


def write_json_atomic(path: Path | str, obj: Any, inside: Optional[Path | str] = None) -> Path:
    """Write ``obj`` as indented JSON, atomically (``inside``: as :func:`atomic_path`)."""
    path = Path(path)
    with atomic_path(path, inside) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    return path


def write_text_atomic(path: Path | str, text: str, inside: Optional[Path | str] = None) -> Path:
    """Write ``text`` atomically (``inside``: as :func:`atomic_path`)."""
    path = Path(path)
    with atomic_path(path, inside) as tmp:
        tmp.write_text(text)
    return path


def file_sha256(path: Optional[Path]) -> str:
    """SHA-256 of a file (a checkpoint), or ``"none"`` for a controller without one; a FIFO or
    device is refused in one line (:func:`open_regular`)."""

    if path is None:
        return "none"
    digest = hashlib.sha256()
    with open_regular(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
