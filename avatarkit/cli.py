"""The ``avatarkit`` command: ``avatarkit <command> [key=value ...]``.

Each command that takes a config is a Hydra app of its own (overrides, config groups,
``--cfg job``, ``--help``, ``-m``); this entry point only picks it. Errors that come from
the user's input are printed as one line with a non-zero exit; ``--debug`` (or
``HYDRA_FULL_ERROR=1``) shows the full traceback instead.
"""

from __future__ import annotations

import functools
import importlib
import math
import os
import sys
from typing import Any, Callable

COMMANDS = {
    "train": ("avatarkit.commands.train", "train an avatar (method=..., data=..., any override)"),
    "eval": ("avatarkit.commands.eval", "render the val/test splits of a run and print PSNR/SSIM"),
    "export": ("avatarkit.commands.export", "write a pose as 3DGS PLY / .splat, the posed mesh, or the avatar file"),
    "render": ("avatarkit.commands.render", "render a motion, a turntable or a split beside ground truth (MP4/PNG/EXR)"),
    "view": ("avatarkit.commands.view", "serve a web viewer that plays and poses the avatar (viser)"),
    "synth": ("avatarkit.commands.synth", "write a synthetic subject (kind=head|body) to disk"),
    "preprocess": ("avatarkit.commands.preprocess", "raw videos/images to a dataset: frames, masks, calibration"),
    "list": ("avatarkit.commands.list", "print every registry and its entries"),
}


class CommandFailed(SystemExit):
    """Carries a task's exception past Hydra, which would print a line of its own for it."""

    def __init__(self, exc: Exception):
        super().__init__(2)
        self.exc = exc


def reports_errors(task: Callable[..., Any]) -> Callable[..., Any]:
    """Wraps a Hydra task function so that its errors reach :func:`main` unprinted."""

    @functools.wraps(task)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from avatarkit import outputs

        try:
            with outputs.scope():  # the output folders a command claimed are its own until it ends
                return task(*args, **kwargs)
        except Exception as exc:
            if os.environ.get("AVATARKIT_DEBUG") == "1":
                raise
            raise CommandFailed(exc) from exc

    return wrapper


def check_settings(cfg: Any, integers: tuple[str, ...] = (), numbers: tuple[str, ...] = (),
                   optional: tuple[str, ...] = ()) -> None:  # fmt: skip
    """Refuses a command's numeric setting that is not a number, naming the setting.

    Args:
        cfg: the command's config.
        integers: keys that must hold integers.
        numbers: keys that must hold finite numbers.
        optional: keys that may also be null.
    """
    from avatarkit.errors import AvatarkitError

    for key in (*integers, *numbers):
        value = cfg.get(key)
        if value is None and key in optional:
            continue
        kinds = (int,) if key in integers else (int, float)
        if isinstance(value, bool) or not isinstance(value, kinds) or (isinstance(value, float) and not math.isfinite(value)):
            what = "an integer" if key in integers else "a finite number"
            raise AvatarkitError(f"{key} must be {what}{' or null' if key in optional else ''}, got {value!r}")


def refuse_added_keys(cfg: Any, command: str) -> None:
    """Refuses ``+key=value`` overrides: Hydra adds any key so written, and nothing in
    ``command`` would read it (a typo would pass in silence).

    Args:
        cfg: the command's config.
        command: its name, for the message.
    """
    from hydra.core.hydra_config import HydraConfig

    from avatarkit.errors import AvatarkitError

    added = [o for o in HydraConfig.get().overrides.task if o.startswith("+") and not o.startswith("++")]
    if added:
        keys = {o.lstrip("+").split("=")[0].split(".")[0] for o in added}
        raise AvatarkitError(f"{added[0]}: avatarkit {command} has no such setting (a '+' adds a key no part of it "
                             f"reads); its settings: {sorted(str(k) for k in cfg if k not in keys)}")  # fmt: skip


def usage() -> str:
    rows = "\n".join(f"  {name:<8} {help_}" for name, (_, help_) in COMMANDS.items())
    return f"usage: avatarkit <command> [key=value ...] [--debug]\n\ncommands:\n{rows}\n"


def one_line(exc: BaseException) -> str:
    """An exception's message on one line, without Hydra's search-path listing; a filesystem
    error that names its file says the cause in words."""
    if isinstance(exc, OSError) and exc.errno is not None and exc.filename:
        from avatarkit.outputs import os_error_message

        return os_error_message(exc, exc.filename)
    text = str(exc).split("\nConfig search path")[0]
    text = " ".join(part.strip() for part in text.replace("\t", " ").splitlines() if part.strip())
    override = getattr(exc, "override", None)  # Hydra's parse errors name only the character
    if isinstance(override, str) and override not in text:
        text = f"override '{override}': {text}"
    return text or type(exc).__name__


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get("HYDRA_FULL_ERROR") == "1"
    argv = [a for a in argv if a != "--debug"]
    if not argv or argv[0] in ("-h", "--help", "help"):
        sys.stdout.write(usage())
        return
    name = argv[0]
    if name not in COMMANDS:
        sys.stderr.write(f"avatarkit: error: unknown command '{name}'; commands: {', '.join(COMMANDS)}\n")
        sys.exit(2)
    # Hydra re-raises instead of printing its own report, so every error ends up here.
    os.environ["HYDRA_FULL_ERROR"] = "1"
    os.environ["AVATARKIT_DEBUG"] = "1" if debug else "0"
    sys.argv = [f"avatarkit-{name}", *argv[1:]]
    try:
        importlib.import_module(COMMANDS[name][0]).main()
    except CommandFailed as failed:
        sys.stderr.write(f"avatarkit {name}: error: {one_line(failed.exc)}\n")
        sys.exit(2)
    except KeyboardInterrupt:
        sys.stderr.write(f"avatarkit {name}: interrupted\n")
        sys.exit(130)
    except Exception as exc:
        if debug:
            raise
        sys.stderr.write(f"avatarkit {name}: error: {one_line(exc)}\n")
        sys.exit(2)
