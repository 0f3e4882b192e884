"""Writing files and folders whole or not at all: a temporary name beside the target, then a rename.

A reader never sees a half-written file, a failed writer leaves no temporary behind, and
the target is only replaced once the new content is complete. A target inside a folder a
command claimed (:mod:`avatarkit.outputs`) is checked against that claim first, and a
filesystem error leaves as one line naming the target and the cause ("disk full while
writing X").
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from avatarkit import outputs
from avatarkit.errors import AvatarkitError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def replacing(path: Path, fsync: bool = False) -> Iterator[Path]:
    """A temporary file beside ``path`` that replaces it when the block ends without an error.

    The temporary keeps ``path``'s suffix, so writers that pick a format by the name
    (OpenCV, trimesh) write the right one.

    Args:
        path: the file to write.
        fsync: flush the file and its folder to disk (checkpoints, avatar files).

    Yields:
        The temporary path to write to; removed if the block raises.
    """
    path = Path(path)
    outputs.before_write(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{path.suffix}")
    except OSError as exc:
        raise AvatarkitError(outputs.os_error_message(exc, path)) from exc
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would hide the file from other users
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        cause = filesystem_cause(exc)
        if cause is not None and not isinstance(exc, AvatarkitError) and cause.filename in (None, name, str(path)):
            raise AvatarkitError(outputs.os_error_message(cause, path)) from exc
        raise
    if fsync:
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def filesystem_cause(exc: BaseException) -> OSError | None:
    """The OSError behind a failed write: ``exc`` itself, or the one a library's error arose
    from (torch's "enforce fail at inline_container.cc" carries the EFBIG or ENOSPC of the
    file object it wrote to)."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, OSError) and exc.errno is not None:
            return exc
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return None


def write_bytes(path: Path, data: bytes, fsync: bool = False) -> None:
    """Writes ``data`` to ``path`` through a temporary file and a rename."""
    with replacing(path, fsync) as tmp:
        tmp.write_bytes(data)


def write_text(path: Path, text: str) -> None:
    """Writes ``text`` to ``path`` through a temporary file and a rename."""
    with replacing(path) as tmp:
        tmp.write_text(text)


@contextmanager
def new_folder(path: Path) -> Iterator[Path]:
    """A temporary folder beside ``path`` that is renamed to ``path`` when the block succeeds.

    ``path`` must not exist or be an empty folder: a folder with content was not made by
    this invocation and is never replaced.

    Yields:
        The temporary folder to fill; removed with its content if the block raises.
    """
    path = Path(path)
    if os.path.islink(path):
        raise AvatarkitError(f"{path}: is a symbolic link (to {os.path.realpath(path)}); give a real folder or a new "
                             "one (nothing was written)")  # fmt: skip
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise AvatarkitError(f"{path}: exists and is not an empty folder; give a new folder (nothing was written)")
    made = [p for p in path.parents if not p.exists()]  # innermost first
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if path.is_dir():
            path.rmdir()  # empty, checked above; rmdir fails rather than delete anything that appeared since
        os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for folder in made:
            try:
                folder.rmdir()
            except OSError:
                break
        raise
