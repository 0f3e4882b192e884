"""Paths that a dataset's own files list (a transforms json's ``file_path``, ZJU-MoCap's
``ims``): names read from a file, so they are confined before they are joined to a folder.

A listed path must be relative and, read as written, stay below the folder it is relative
to. ``siblings=True`` also admits one step up into a folder beside it: GaussianAvatars'
multi-sequence ("UNION") datasets, written by VHAP's ``combine_nerf_datasets.py``, list
``../<sequence>/images/…`` for sequences that sit beside the combined folder. The check is
on the text: a symbolic link that the user placed in their own folder is followed.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath, PureWindowsPath

from avatarkit.errors import AvatarkitError


def listed_path(base: Path, rel: str, where: str, key: str, siblings: bool = False) -> Path:
    """``base / rel`` for a path read from a dataset file, refused when it leads elsewhere.

    Args:
        base: the folder the listed path is relative to.
        rel: the path as the file lists it (``/`` or ``\\`` separated).
        where: the file (and entry) that lists it, for messages.
        key: the key that holds it, for messages.
        siblings: admit ``../<folder beside base>/…``.
    """
    text = rel.replace("\\", "/")
    if "\x00" in text:
        raise AvatarkitError(f"{where}: '{key}' holds a NUL character; expected a relative file path")
    if PurePosixPath(text).is_absolute() or PureWindowsPath(rel).drive:
        raise AvatarkitError(f"{where}: '{key}' is the absolute path {rel!r}; a dataset lists paths relative to {base}")
    floor = -1 if siblings else 0
    depth, parts = 0, PurePosixPath(text).parts
    for i, part in enumerate(parts):
        depth += -1 if part == ".." else 0 if part == "." else 1
        # one step up is only a way into a sibling folder, not to the folder above base itself
        if depth < floor or (depth < 0 and i == len(parts) - 1):
            beside = " or in a folder beside it" if siblings else ""
            raise AvatarkitError(f"{where}: '{key}' is {rel!r}, which leads outside {base}; "
                                 f"listed paths stay below it{beside}")  # fmt: skip
    return base / text
