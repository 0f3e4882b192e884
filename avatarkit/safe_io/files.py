"""What is at a path, in words, and the check that an input is a regular file.

``Path.is_file()`` is False for a FIFO, a device and a folder alike, so a reader that only
asks it reports them all as "missing"; and a FIFO or a link to ``/dev/zero`` would block or
stream forever if read. Inputs are checked here first.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from avatarkit.errors import AvatarkitError

_KINDS = ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))  # fmt: skip


def kind_of(path: Path | str) -> str:
    """What is at ``path`` in words, following symbolic links ('missing' when nothing)."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return f"a broken symbolic link to {os.readlink(path)}" if os.path.islink(path) else "missing"
    except OSError as exc:
        return f"not accessible ({(exc.strerror or type(exc).__name__).lower()})"
    through = f" (a symbolic link to {os.path.realpath(path)})" if os.path.islink(path) else ""
    for test, name in _KINDS:
        if test(mode):
            return name + through
    return "not a regular file" + through


def require_file(path: Path | str, what: str) -> Path:
    """Refuses ``path`` unless it is a regular file (a link to one is fine), naming what it is instead.

    Args:
        path: the input.
        what: what it should be, for the message ("checkpoint", "avatar file").
    """
    kind = kind_of(path)
    if kind.startswith("a regular file"):
        return Path(path)
    if kind == "missing":
        raise AvatarkitError(f"{path}: {what} not found")
    raise AvatarkitError(f"{path}: is {kind}, not a regular file; expected a {what}")
