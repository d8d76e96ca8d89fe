"""Write-then-rename helpers: no reader ever sees a half-written file."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from copper_probe.errors import UserInputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# Failures of the place a file is written to, not of the toolkit: shown as one line, exit 2.
PLACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG,
                          errno.ENAMETOOLONG, errno.ENOTDIR, errno.EISDIR, errno.ELOOP, errno.EMLINK})  # fmt: skip
_FULL_MARKERS = ("No space left", "os error 28", "Disk quota exceeded")
_LOW_SPACE = 1 << 20


def _free_bytes(folder: Path) -> int | None:
    try:
        st = os.statvfs(folder)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def place_failure(exc: BaseException, folder: Path | None = None) -> str | None:
    """Why writing failed, when the cause is the output place (full, read-only, not permitted); else None.

    Writers outside Python's own file objects (safetensors, torch's zip writer) report a full
    disk in their own words; those are recognised by their text, or by the folder having
    (almost) no free space left at the moment of failure.
    """
    if isinstance(exc, OSError) and exc.errno in PLACE_ERRNOS:
        return exc.strerror or str(exc)
    if not isinstance(exc, Exception) or isinstance(exc, UserInputError):
        return None
    text = str(exc)
    if any(m in text for m in _FULL_MARKERS):
        return "No space left on device"
    if folder is not None and isinstance(exc, (OSError, RuntimeError)):
        free = _free_bytes(folder)
        if free is not None and free < _LOW_SPACE:
            return f"No space left on device ({free} bytes free)"
    return None


def place_error(target: Path, reason: str) -> UserInputError:
    return UserInputError(
        f"cannot write {target}: {reason}; nothing was left there: free space, or choose a writable place"
    )


def first_missing(folder: Path) -> Path | None:
    """The outermost of ``folder`` and its ancestors that does not exist yet (None: it exists)."""
    missing: Path | None = None
    for p in (folder, *folder.parents):
        if p.exists() or p.is_symlink():
            break
        missing = p
    return missing


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary file lives in the same directory so the final ``os.replace`` is
    atomic on POSIX. On any exception the temporary file is removed and ``path`` is
    left as it was; a failure of the place itself (full, read-only) becomes a
    :class:`UserInputError` naming the file.
    """
    target = Path(path)
    created = first_missing(target.parent)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        os.close(fd)
    except OSError as exc:
        reason = place_failure(exc)
        if reason is None:
            raise
        raise place_error(target, reason) from exc
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp creates the file 0600; give it the permissions a plain open() would.
        if tmp.exists():
            os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException as exc:
        reason = place_failure(exc, target.parent)
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        if created is not None:  # folders made for this file only
            shutil.rmtree(created, ignore_errors=True)
        if reason is not None:
            raise place_error(target, reason) from exc
        raise


@contextlib.contextmanager
def new_folder(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Create ``path`` (and missing parents) for the body; on failure remove what this created.

    An existing folder is used as it is and never removed.
    """
    target = Path(path)
    created = first_missing(target)
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        reason = place_failure(exc)
        if reason is None:
            raise
        raise place_error(target, reason) from exc
    try:
        yield target
    except BaseException:
        if created is not None:
            shutil.rmtree(created, ignore_errors=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def _nearest_existing(target: Path) -> Path:
    for p in target.parents:
        if p.exists():
            return p
    return Path(".")


def _probe(folder: Path, name: str, flag: str, target: Path) -> None:
    if not folder.is_dir():
        raise UserInputError(f"{flag} {target} cannot be written: {folder} is not a folder; choose a path inside a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{name}.", suffix=".probe", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UserInputError(
            f"{flag} {target} cannot be written ({exc.strerror or exc}); choose a writable location"
        ) from None


def check_writable(path: str | os.PathLike[str], flag: str = "--json") -> None:
    """A one-line error now, before any work, when ``path`` cannot be written as a file.

    Creates nothing: the probe file goes into the nearest folder that exists, and is removed.
    """
    target = Path(path)
    if target.is_dir():
        raise UserInputError(f"{flag} {target} is a directory; give a file path")
    _probe(target.parent if target.parent.exists() else _nearest_existing(target), target.name, flag, target)


def check_writable_folder(path: str | os.PathLike[str], flag: str = "--out") -> None:
    """A one-line error now, before any work, when folder ``path`` cannot be created or written.

    Creates nothing: the probe file goes into ``path`` when it exists, else into its nearest
    existing ancestor, and is removed.
    """
    target = Path(path)
    if target.exists() and not target.is_dir():
        raise UserInputError(f"{flag} {target} exists and is not a folder; give a folder path")
    _probe(target if target.is_dir() else _nearest_existing(target), target.name or "out", flag, target)
