"""The table of ``gpu_check.sh``'s training runs: one Markdown row per method, from its run folder.

    python benchmarks/gpu_pipeline_report.py RUNS OUT.md [--methods gaussianavatars gart gauhuman hugs]

RUNS holds a folder per method (``avatarkit train ... hydra.run.dir=RUNS/<method>``) and,
beside it, ``<method>.status``: the one-line outcome that gpu_check.sh wrote ("ok",
"not run: out of budget", ...). From each folder it reads

- ``metrics.jsonl``, the trainer's log (one JSON object a line, ``Trainer.fit``): ``step``
  and ``elapsed_s`` of the last line that parses, and the largest ``peak_device_memory_mb``;
- ``results.json``, written by ``avatarkit eval`` (``avatarkit.eval.evaluate.evaluate``):
  ``splits.val.psnr`` (novel view), ``splits.test.psnr`` (novel pose), and
  ``timing.train_time_s`` and ``timing.train_peak_device_memory_mb`` (eval's copies of the
  log's last line) where the log gives no time or no device memory.

A file that is missing or torn, or a value that is absent or not a number, shows as "—".
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

METHODS = ["gaussianavatars", "gart", "gauhuman", "hugs"]  # gpu_check.sh's order: cheapest first
MISSING = "—"
#: (key of a row, column title, format of its value)
COLUMNS = [
    ("steps", "steps", "d"),
    ("steps_per_s", "steps/s", ".1f"),
    ("wall_s", "training wall (s)", ".1f"),
    ("peak_mb", "peak GPU memory (MB)", ".0f"),
    ("psnr_val", "novel-view PSNR (val)", ".2f"),
    ("psnr_test", "novel-pose PSNR (test)", ".2f"),
]


def number(value: Any) -> float | None:
    """``value`` if it is a finite number (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return value


def dig(tree: Any, *keys: str) -> Any:
    """``tree[k0][k1]...``, or None where a level is missing or not a dict."""
    for key in keys:
        if not isinstance(tree, dict):
            return None
        tree = tree.get(key)
    return tree


def read_log(path: Path) -> list[dict[str, Any]]:
    """The lines of a metrics.jsonl that parse as JSON objects, in order (none if the file is missing)."""
    if not path.is_file():
        return []
    entries = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:  # a line torn by a killed training
            continue
        if isinstance(entry, dict):
            entries.append(entry)
    return entries


def read_results(path: Path) -> dict[str, Any]:
    """results.json as a dict ({} if missing, torn or not an object)."""
    try:
        results = json.loads(path.read_text(errors="replace"))
    except (OSError, json.JSONDecodeError):
        return {}
    return results if isinstance(results, dict) else {}


def method_row(run_dir: Path) -> dict[str, float | None]:
    """A run folder's figures by the keys of ``COLUMNS``, None where unknown."""
    log = read_log(run_dir / "metrics.jsonl")
    results = read_results(run_dir / "results.json")
    last = log[-1] if log else {}
    steps = number(last.get("step"))
    wall = number(last.get("elapsed_s"))
    if wall is None:
        wall = number(dig(results, "timing", "train_time_s"))
    peaks = [p for p in (number(e.get("peak_device_memory_mb")) for e in log) if p is not None]
    peak = max(peaks, default=number(dig(results, "timing", "train_peak_device_memory_mb")))
    return {
        "steps": None if steps is None else int(steps),
        "steps_per_s": steps / wall if steps is not None and wall else None,
        "wall_s": wall,
        "peak_mb": peak,
        "psnr_val": number(dig(results, "splits", "val", "psnr")),
        "psnr_test": number(dig(results, "splits", "test", "psnr")),
    }


def status(runs: Path, method: str) -> str:
    """gpu_check.sh's outcome for ``method``, or what the folder shows when it wrote none."""
    path = runs / f"{method}.status"
    if path.is_file():
        return path.read_text(errors="replace").strip() or MISSING
    if not (runs / method).is_dir():
        return "not run"
    return "evaluated" if read_results(runs / method / "results.json") else "not evaluated"


def cell(value: float | None, fmt: str) -> str:
    return MISSING if value is None else format(value, fmt)


def table(runs: Path, methods: list[str]) -> str:
    """The Markdown table: method, outcome and the ``COLUMNS``."""
    lines = [
        "| method | outcome | " + " | ".join(title for _, title, _ in COLUMNS) + " |",
        "|---|---|" + "---|" * len(COLUMNS),
    ]
    for method in methods:
        row = method_row(runs / method)
        cells = [cell(row[key], fmt) for key, _, fmt in COLUMNS]
        lines.append(f"| {method} | {status(runs, method)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, help="the folder holding one run folder per method")
    parser.add_argument("out", type=Path, help="the Markdown file to write")
    parser.add_argument("--methods", nargs="+", default=METHODS)
    args = parser.parse_args(argv)
    text = table(args.runs, args.methods)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
