"""Who owns an output: the one rule for every place a command writes.

A command's output folder is resolved (symlinks followed) and checked before any work
starts. It must be new, or empty, or a folder avatarkit wrote for the same purpose, which
the folder's manifest (:data:`MANIFEST`) records together with every file written into it.
A symbolic link as the output folder is refused, never written through. Inside an owned
folder a file is replaced only when the manifest lists it; any other file stays as it is,
and a write that would replace one is refused. A command that writes single files into a
folder of the user's (``export out=FILE``) claims only those names: each must be new or
listed. Clean-ups (:meth:`Claim.discard`) remove only the files this invocation wrote.

:func:`claim` does the checks and registers the folder; :func:`avatarkit.atomic.replacing`
asks :func:`before_write` about every file it writes into a claimed folder, which refuses a
file that is not the claim's and lists the file in the manifest before it appears, so a
killed command leaves its files owned.
"""

from __future__ import annotations

import json
import os
import stat
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from avatarkit.errors import AvatarkitError
from avatarkit.safe_io.files import kind_of

#: The manifest in every folder avatarkit writes to: JSON lines, ``{"folder": purpose}`` for
#: a folder claimed whole, ``{"file": relative path, "by": purpose}`` for each file written.
MANIFEST = ".avatarkit-outputs"
#: A manifest is a list of names; one larger than this was not written by avatarkit.
MAX_MANIFEST_BYTES = 64 << 20

_CLAIMS: list["Claim"] = []
_LOCK = threading.Lock()


@dataclass
class Manifest:
    """What a manifest records: the purposes the folder was claimed for, and each file's writer."""

    folders: set[str] = field(default_factory=set)
    files: dict[str, str] = field(default_factory=dict)

    @classmethod
    def read(cls, folder: Path) -> "Manifest":
        """The manifest of ``folder`` (empty when it has none); a torn last line is skipped."""
        path = folder / MANIFEST
        if not os.path.lexists(path):
            return cls()
        info = os.lstat(path)
        if not stat.S_ISREG(info.st_mode) or info.st_size > MAX_MANIFEST_BYTES:
            raise AvatarkitError(f"{path}: is {kind_of(path)} of {info.st_size} bytes, not a manifest avatarkit "
                                 "wrote; move it away")  # fmt: skip
        manifest = cls()
        for line in path.read_text(errors="replace").splitlines():
            try:
                entry = json.loads(line)
            except ValueError:
                continue  # the line a killed writer left unfinished
            if isinstance(entry, dict) and isinstance(entry.get("folder"), str):
                manifest.folders.add(entry["folder"])
            elif isinstance(entry, dict) and isinstance(entry.get("file"), str) and isinstance(entry.get("by"), str):
                manifest.files[entry["file"]] = entry["by"]
        return manifest


def _append(folder: Path, entries: list[dict[str, str]]) -> None:
    """Appends lines to ``folder``'s manifest (one ``write`` of whole lines, so a kill tears at most the last)."""
    if not entries:
        return
    folder.mkdir(parents=True, exist_ok=True)
    text = "".join(json.dumps(e) + "\n" for e in entries)
    fd = os.open(folder / MANIFEST, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    try:
        os.write(fd, text.encode())
    except OSError as exc:
        raise AvatarkitError(os_error_message(exc, folder / MANIFEST)) from exc
    finally:
        os.close(fd)


def write_manifest(folder: Path, folder_purpose: str | None, files: dict[str, str]) -> None:
    """Writes ``folder``'s manifest whole (a temporary name, then a rename): the folder's purpose and files."""
    lines = ([{"folder": folder_purpose}] if folder_purpose else []) + [{"file": k, "by": v} for k, v in sorted(files.items())]
    tmp = folder / f"{MANIFEST}.{os.getpid()}.tmp"
    try:
        tmp.write_text("".join(json.dumps(e) + "\n" for e in lines))
        os.replace(tmp, folder / MANIFEST)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise AvatarkitError(os_error_message(exc, folder / MANIFEST)) from exc


def os_error_message(exc: OSError, path: Path | str) -> str:
    """A filesystem error as one line that names ``path`` and says the cause in words."""
    import errno

    causes = {
        errno.ENOSPC: "disk full while writing {p}",
        errno.EDQUOT: "disk quota exceeded while writing {p}",
        errno.EFBIG: "file size limit reached while writing {p} (the process may write no larger file: ulimit -f)",
        errno.EROFS: "{p}: on a read-only file system; nothing can be written there",
        errno.EACCES: "{p}: permission denied",
        errno.EPERM: "{p}: operation not permitted",
        errno.ENOTDIR: "{p}: a part of the path is not a folder",
        errno.EISDIR: "{p}: is a folder, not a file",
        errno.ENAMETOOLONG: "{p}: the name is too long for the file system",
        errno.ELOOP: "{p}: too many levels of symbolic links",
        errno.EIO: "{p}: input/output error (a failing disk or a lost network mount)",
    }
    template = causes.get(exc.errno, "{p}: " + (exc.strerror or type(exc).__name__).lower())
    return template.format(p=path)


@dataclass
class Claim:
    """A folder this invocation writes into for one purpose.

    Attributes:
        folder: the folder, resolved.
        spelled: the folder as given (absolute).
        purpose: what writes it (``render``, ``eval predictions``, ...): a folder or file
            written for another purpose is not this claim's.
        whole: the folder is the output (new, empty or owned); else only named files are claimed.
        owned: files (relative) the manifest listed for this purpose before this invocation.
        written: files this invocation wrote or is about to write (relative).
        created: files this invocation made where nothing was (relative).
        made: folders this invocation created, innermost first.
    """

    folder: Path
    spelled: Path
    purpose: str
    whole: bool
    owned: set[str]
    written: set[str] = field(default_factory=set)
    created: set[str] = field(default_factory=set)
    made: list[Path] = field(default_factory=list)

    def relative(self, path: Path) -> str | None:
        """``path`` relative to the folder once its own folder is resolved; None if it lies elsewhere."""
        parent = Path(os.path.realpath(Path(path).parent))
        try:
            rel = parent.relative_to(self.folder)
        except ValueError:
            return None
        return (rel / Path(path).name).as_posix() if str(rel) != "." else Path(path).name

    def check(self, path: Path) -> str:
        """Refuses ``path`` unless this claim may write it; returns its relative name."""
        path = Path(path)
        rel = self.relative(path)
        if rel is None:
            raise AvatarkitError(f"{path}: leads outside {self.folder} (through a symbolic link); avatarkit "
                                 f"{self.purpose} writes only into the folder it owns")  # fmt: skip
        if not os.path.lexists(path) or rel in self.owned or rel in self.written:
            if os.path.islink(path):
                raise AvatarkitError(f"{path}: is a symbolic link; avatarkit {self.purpose} never writes through one "
                                     "(remove the link)")  # fmt: skip
            if os.path.lexists(path) and not stat.S_ISREG(os.lstat(path).st_mode):
                raise AvatarkitError(f"{path}: is {kind_of(path)}, not a file avatarkit {self.purpose} wrote")
            return rel
        raise AvatarkitError(f"{path}: exists and was not written by avatarkit {self.purpose} (its folder's "
                             f"{MANIFEST} does not list it) and is left as it is; move it away or give another output")  # fmt: skip

    def record(self, paths: Iterable[Path]) -> None:
        """Checks ``paths`` and lists the new ones in the manifest before they are written."""
        entries = []
        for path in paths:
            rel = self.check(path)
            if rel in self.written:
                continue
            if not os.path.lexists(path):
                self.created.add(rel)
            self.written.add(rel)
            if rel not in self.owned:
                entries.append({"file": rel, "by": self.purpose})
        if entries:
            with _LOCK:
                _append(self.folder, entries)

    def discard(self) -> None:
        """Removes the files this invocation created (never one that was there before), then the
        folders it made once empty."""
        for rel in sorted(self.created, reverse=True):
            path = self.folder / rel
            if os.path.lexists(path) and not os.path.isdir(path):
                path.unlink()
            for parent in path.parents:
                if parent == self.folder:
                    break
                try:
                    parent.rmdir()
                except OSError:
                    break
        if self.folder.is_dir():
            left = Manifest.read(self.folder)
            files = {k: v for k, v in left.files.items() if k not in self.created}
            if self.folder in self.made and not files and all(p.name == MANIFEST for p in self.folder.iterdir()):
                (self.folder / MANIFEST).unlink(missing_ok=True)
            else:
                write_manifest(self.folder, self.purpose if self.purpose in left.folders else None, files)
        for folder in self.made:
            try:
                folder.rmdir()
            except OSError:
                break


def missing_folders(path: Path) -> list[Path]:
    """``path`` and its ancestors that do not exist, innermost first."""
    missing = []
    for p in (path, *path.parents):
        if os.path.lexists(p):
            break
        missing.append(p)
    return missing


def check_folder(folder: Path, purpose: str, setting: str) -> Manifest:
    """Refuses ``folder`` as the output of ``purpose`` unless it is new, empty or owned by it.

    Args:
        folder: the output folder as given.
        purpose: what writes it.
        setting: the setting that named it, for messages (``out``, ``table``).

    Returns:
        Its manifest (empty for a new or empty folder).
    """
    folder = Path(folder)
    if os.path.islink(folder):
        raise AvatarkitError(f"{setting}={folder}: is a symbolic link (to {os.path.realpath(folder)}); avatarkit "
                             f"{purpose} writes only into a real folder: give the folder itself or a new one")  # fmt: skip
    if not os.path.lexists(folder):
        return Manifest()
    if not folder.is_dir():
        raise AvatarkitError(f"{setting}={folder}: is {kind_of(folder)}, not a folder; nothing was written")
    manifest = Manifest.read(folder)
    if purpose in manifest.folders:
        return manifest
    if any(True for _ in folder.iterdir()):
        record = (f"its {MANIFEST} records avatarkit {' and '.join(sorted(manifest.folders))}" if manifest.folders
                  else f"it has no {MANIFEST} of avatarkit's")  # fmt: skip
        raise AvatarkitError(f"{setting}={folder}: exists and is not empty, and is not a folder avatarkit {purpose} "
                             f"wrote ({record}); give a new or empty folder (nothing was written)")  # fmt: skip
    return manifest


def claim(folder: Path, purpose: str, setting: str, files: Iterable[Path] = (), whole: bool = True) -> Claim:
    """Checks an output folder (or, with ``whole=False``, only the named files in it) and registers it.

    Every later write through :mod:`avatarkit.atomic` into the folder is checked and listed
    in its manifest; ``files`` are checked and listed now, before any work.

    Args:
        folder: the output folder.
        purpose: what writes it (``render``, ``export``, ``eval predictions``, ``eval table``).
        setting: the setting that named it, for messages.
        files: files to be written, checked now (each new or owned).
        whole: the folder is the output (new, empty or owned for ``purpose``).

    Returns:
        The claim; :func:`release` it (or use :func:`owning`) when the command ends.
    """
    folder = Path(os.path.abspath(folder))
    if whole:
        manifest = check_folder(folder, purpose, setting)
    else:
        if os.path.islink(folder):
            raise AvatarkitError(f"{setting}: {folder} is a symbolic link (to {os.path.realpath(folder)}); avatarkit "
                                 f"{purpose} writes only into a real folder: give the folder itself")  # fmt: skip
        if os.path.lexists(folder) and not folder.is_dir():
            raise AvatarkitError(f"{setting}: {folder} is {kind_of(folder)}, not a folder; nothing was written")
        manifest = Manifest.read(folder) if folder.is_dir() else Manifest()
    made = missing_folders(folder)
    resolved = Path(os.path.realpath(folder))
    owned = {name for name, by in manifest.files.items() if by == purpose}
    c = Claim(resolved, folder, purpose, whole, owned, made=made)
    files = [Path(f) for f in files]
    for f in files:
        c.check(f)
    if whole and resolved.is_dir():
        for root, dirs, names in os.walk(resolved):
            for name in dirs + names:
                if os.path.islink(os.path.join(root, name)) and os.path.isdir(os.path.join(root, name)):
                    raise AvatarkitError(f"{os.path.join(root, name)}: a symbolic link to a folder inside the output "
                                         f"folder; avatarkit {purpose} never writes through one (remove the link)")  # fmt: skip
    if whole and purpose not in manifest.folders:
        resolved.mkdir(parents=True, exist_ok=True)
        _append(resolved, [{"folder": purpose}])
    c.record(files)
    with _LOCK:
        _CLAIMS.append(c)
    return c


def release(c: Claim) -> None:
    """Ends a claim: later writes into its folder are no longer checked against it."""
    with _LOCK:
        if c in _CLAIMS:
            _CLAIMS.remove(c)


@contextmanager
def owning(folder: Path, purpose: str, setting: str, files: Iterable[Path] = (), whole: bool = True) -> Iterator[Claim]:
    """:func:`claim` for a block: on an error, the files the block created are removed."""
    c = claim(folder, purpose, setting, files, whole)
    try:
        yield c
    except BaseException:
        c.discard()
        raise
    finally:
        release(c)


@contextmanager
def scope() -> Iterator[None]:
    """Releases, when the block ends, every claim made inside it (one command's claims)."""
    with _LOCK:
        before = list(_CLAIMS)
    try:
        yield
    finally:
        with _LOCK:
            _CLAIMS[:] = [c for c in _CLAIMS if c in before]


def before_write(path: Path) -> None:
    """Called by :func:`avatarkit.atomic.replacing` before ``path`` is replaced: the innermost
    claim holding it checks the file and lists it; a path in no claimed folder passes."""
    with _LOCK:
        holders = [c for c in _CLAIMS if c.relative(path) is not None or _under_link(c, path)]
    if not holders:
        return
    holder = max(holders, key=lambda c: len(c.folder.parts))
    if not holder.whole and Path(os.path.realpath(Path(path).parent)) != holder.folder:
        return  # a single-file claim covers its own names only
    holder.record([Path(path)])


def _under_link(c: Claim, path: Path) -> bool:
    """Whether ``path`` is spelled below the claimed folder but leads elsewhere (a symlinked subfolder)."""
    spelled = Path(os.path.abspath(path))
    return c.whole and any(parent in (c.folder, c.spelled) for parent in spelled.parents)
