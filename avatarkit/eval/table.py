"""Benchmark tables across runs: methods × subjects per protocol, split and metric.

Each run's results file gives per-split means. Runs of the same method and subject (seeds)
are averaged into one cell; a method's mean over subjects is shown only when it has every
subject of the table, as nerfbaselines does. Best values are bold, second best italic.
Tables are written as Markdown, CSV, JSON and LaTeX, with two plots: PSNR against training
time, and per-frame PSNR along the test sequence.
"""

from __future__ import annotations

import csv
import glob
import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from avatarkit import atomic
from avatarkit.errors import AvatarkitError
from avatarkit.safe_io import json_text

#: Metric name → (label, +1 higher is better / -1 lower is better, digits).
METRICS = {"psnr": ("PSNR", 1, 2), "ssim": ("SSIM", 1, 4), "lpips": ("LPIPS", -1, 4)}
#: Timing columns of the summary table: key in results["timing"] → (label, direction, digits).
TIMING = {"train_time_s": ("train time (s)", -1, 1), "render_fps": ("render FPS", 1, 1),
          "eval_peak_memory_mb": ("eval peak memory (MB)", -1, 0)}  # fmt: skip
SPLIT_NAMES = {"val": "novel view (val)", "test": "novel pose (test)", "test_tto": "novel pose, test-time pose refinement",
               "train": "train"}  # fmt: skip


def find_runs(patterns: str | list[str]) -> list[Path]:
    """Run folders (holding config.yaml) at or below the folders that ``patterns`` match.

    Args:
        patterns: glob patterns, ``**`` recursive (``outputs/**``, ``outputs/multirun/*/*``).
    """
    patterns = [patterns] if isinstance(patterns, str) else list(patterns)
    roots: set[Path] = set()
    for pattern in patterns:
        matches = [Path(p) for p in glob.glob(pattern, recursive=True)]
        if not matches:
            raise AvatarkitError(f"runs='{pattern}': no file or folder matches")
        roots |= {p.resolve() for p in matches if p.is_dir()}
    # Searching below a folder covers its subfolders: 'outputs/**' matches every one of them.
    top = [r for r in roots if not any(a in roots for a in r.parents)]
    found = {c.parent for r in top for c in r.glob("**/config.yaml") if ".hydra" not in c.relative_to(r).parts}
    cwd = Path.cwd().resolve()
    return sorted(p.relative_to(cwd) if p.is_relative_to(cwd) else p for p in found)


def load_results(run_dirs: list[Path]) -> list[dict[str, Any]]:
    """Every ``results*.json`` of the given runs, each with its path under ``_path``."""
    out = []
    for run_dir in run_dirs:
        for path in sorted(run_dir.glob("results*.json")):
            try:
                data = json_text.load(path, "results file")
            except AvatarkitError as exc:
                raise AvatarkitError(f"{exc}; avatarkit writes results files whole, so this one was written or edited "
                                     "elsewhere: move it out of the run folder") from None  # fmt: skip
            if not isinstance(data, dict) or data.get("format") != "avatarkit-results-1":
                found = f"format {data.get('format')!r}" if isinstance(data, dict) else f"a JSON {type(data).__name__}"
                raise AvatarkitError(f"{path}: not an avatarkit results file ({found})")
            data["_path"] = str(path)
            out.append(data)
    return out


@dataclass
class Block:
    """The tables of one protocol and split."""

    protocol: str
    split: str
    lpips_scale: float
    methods: list[str] = field(default_factory=list)
    subjects: list[str] = field(default_factory=list)
    metrics: list[str] = field(default_factory=list)
    #: metric → method → subject → mean over the runs (seeds) of that cell.
    cells: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    #: method → subject → number of runs averaged.
    runs: dict[str, dict[str, int]] = field(default_factory=dict)
    #: timing key → method → mean over the method's runs.
    timing: dict[str, dict[str, float]] = field(default_factory=dict)

    def mean(self, metric: str, method: str) -> float | None:
        """The method's mean over subjects, or None unless it has every subject."""
        row = self.cells[metric].get(method, {})
        if any(row.get(s) is None for s in self.subjects):
            return None
        return float(np.mean([row[s] for s in self.subjects]))


def aggregate(results: list[dict[str, Any]], metrics: list[str] | None = None) -> list[Block]:
    """Groups results by protocol and split into blocks of methods × subjects cells.

    Args:
        results: loaded results files.
        metrics: metric names to tabulate (default: psnr, ssim, lpips and any region
            variants such as psnr_bbox that the results carry).
    """
    groups: dict[tuple[str, str], list[tuple[dict, dict]]] = defaultdict(list)
    for r in results:
        for split, summary in r["splits"].items():
            groups[(r["protocol"]["name"], split)].append((r, summary))
    blocks = []
    order = {s: i for i, s in enumerate(SPLIT_NAMES)}
    for (protocol, split), entries in sorted(groups.items(), key=lambda kv: (kv[0][0], order.get(kv[0][1], 99), kv[0][1])):
        scale = float(entries[0][0]["protocol"].get("lpips", {}).get("scale", 1.0))
        block = Block(protocol, split, scale)
        block.methods = sorted({r["method"] for r, _ in entries})
        block.subjects = sorted({r["subject"] for r, _ in entries})
        present = list(dict.fromkeys(k for _, summary in entries for k in summary
                                     if k.split("_")[0] in METRICS and not k.endswith("_std")))
        block.metrics = [m for m in (metrics or present) if m in present]
        values: dict[str, dict[str, dict[str, list[float]]]] = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
        timing: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        for r, summary in entries:
            for m in block.metrics:
                v = summary.get(m)
                values[m][r["method"]][r["subject"]].append(v)
            for key in TIMING:
                v = summary.get(key) if key == "render_fps" else r.get("timing", {}).get(key)
                if v is not None:
                    timing[key][r["method"]].append(v)
            block.runs.setdefault(r["method"], {}).setdefault(r["subject"], 0)
            block.runs[r["method"]][r["subject"]] += 1
        block.cells = {m: {meth: {s: (None if any(v is None for v in vs) else float(np.mean(vs)))
                                  for s, vs in row.items()} for meth, row in values[m].items()}
                       for m in block.metrics}  # fmt: skip
        block.timing = {k: {meth: float(np.mean(vs)) for meth, vs in row.items()} for k, row in timing.items()}
        blocks.append(block)
    return blocks


def _info(metric: str, block: Block) -> tuple[str, int, int, float]:
    """Label, direction, digits and display scale of a metric column."""
    base, _, region = metric.partition("_")
    label, direction, digits = METRICS[base]
    scale = 1.0
    if base == "lpips" and block.lpips_scale != 1.0:
        label, digits, scale = f"LPIPS* (×{block.lpips_scale:g})", 2, block.lpips_scale
    return (f"{label} {region}" if region else label), direction, digits, scale


def _marks(values: list[float | None], direction: int, digits: int) -> list[str]:
    """"best", "second" or "" per value, by the values as displayed."""
    shown = sorted({round(v, digits) for v in values if v is not None and np.isfinite(v)}, reverse=direction > 0)
    rank = {v: ("best" if i == 0 else "second") for i, v in enumerate(shown[:2])}
    return [rank.get(round(v, digits), "") if v is not None and np.isfinite(v) else "" for v in values]


def _fmt(v: float | None, digits: int, scale: float = 1.0) -> str:
    if v is None:
        return "–"
    return "∞" if np.isinf(v) else f"{v * scale:.{digits}f}"


def _style(text: str, mark: str, kind: str) -> str:
    if not mark:
        return text
    if kind == "md":
        return f"**{text}**" if mark == "best" else f"*{text}*"
    return f"\\textbf{{{text}}}" if mark == "best" else f"\\textit{{{text}}}"


def metric_rows(block: Block, metric: str) -> tuple[list[str], list[list[tuple[str, str]]]]:
    """Header and rows (text, mark) of a methods × subjects table, the mean last."""
    _, direction, digits, scale = _info(metric, block)
    columns = [[block.cells[metric].get(m, {}).get(s) for m in block.methods] for s in block.subjects]
    columns.append([block.mean(metric, m) for m in block.methods])
    marks = [_marks([None if v is None else v * scale for v in col], direction, digits) for col in columns]
    rows = [[(m, "")] + [(_fmt(col[i], digits, scale), mk[i]) for col, mk in zip(columns, marks)]
            for i, m in enumerate(block.methods)]  # fmt: skip
    return ["method", *block.subjects, "mean"], rows


def summary_rows(block: Block) -> tuple[list[str], list[list[tuple[str, str]]]]:
    """Header and rows of the summary: each metric's mean over subjects, then timing."""
    header, columns, marks = ["method"], [], []
    for metric in block.metrics:
        label, direction, digits, scale = _info(metric, block)
        col = [block.mean(metric, m) for m in block.methods]
        header.append(label)
        columns.append([_fmt(v, digits, scale) for v in col])
        marks.append(_marks([None if v is None else v * scale for v in col], direction, digits))
    for key, (label, direction, digits) in TIMING.items():
        col = [block.timing.get(key, {}).get(m) for m in block.methods]
        if all(v is None for v in col):
            continue
        header.append(label)
        columns.append([_fmt(v, digits) for v in col])
        marks.append(_marks(col, direction, digits))
    rows = [[(m, "")] + [(col[i], mk[i]) for col, mk in zip(columns, marks)] for i, m in enumerate(block.methods)]
    return header, rows


def _markdown_table(header: list[str], rows: list[list[tuple[str, str]]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_style(t, mk, "md") for t, mk in row) + " |" for row in rows]
    return "\n".join(lines)


def _latex_escape(text: str) -> str:
    for a, b in (("\\", "\\textbackslash{}"), ("_", "\\_"), ("%", "\\%"), ("&", "\\&"), ("#", "\\#"), ("×", "$\\times$"),
                 ("∞", "$\\infty$"), ("–", "--")):  # fmt: skip
        text = text.replace(a, b)
    return text


def _latex_table(caption: str, header: list[str], rows: list[list[tuple[str, str]]]) -> str:
    lines = ["\\begin{table}[t]", "\\centering", f"\\caption{{{_latex_escape(caption)}}}",
             "\\begin{tabular}{l" + "r" * (len(header) - 1) + "}", "\\toprule",
             " & ".join(_latex_escape(h) for h in header) + " \\\\", "\\midrule"]  # fmt: skip
    lines += [" & ".join(_style(_latex_escape(t), mk, "tex") for t, mk in row) + " \\\\" for row in rows]
    lines += ["\\bottomrule", "\\end{tabular}", "\\end{table}"]
    return "\n".join(lines)


def markdown(blocks: list[Block]) -> str:
    """Every block as Markdown: the summary, then one methods × subjects table per metric."""
    parts = []
    for b in blocks:
        parts.append(f"## protocol `{b.protocol}`, {SPLIT_NAMES.get(b.split, b.split)}")
        parts.append(_markdown_table(*summary_rows(b)))
        for metric in b.metrics:
            parts.append(f"**{_info(metric, b)[0]}** per subject")
            parts.append(_markdown_table(*metric_rows(b, metric)))
    return "\n\n".join(parts) + "\n"


def latex(blocks: list[Block]) -> str:
    parts = []
    for b in blocks:
        name = f"{b.protocol} protocol, {SPLIT_NAMES.get(b.split, b.split)}"
        parts.append(_latex_table(name, *summary_rows(b)))
        for metric in b.metrics:
            parts.append(_latex_table(f"{_info(metric, b)[0]}, {name}", *metric_rows(b, metric)))
    return "% needs \\usepackage{booktabs}\n" + "\n\n".join(parts) + "\n"


def as_json(blocks: list[Block], results: list[dict[str, Any]]) -> dict[str, Any]:
    """Cells, means (None where a subject is missing), run counts and the runs read."""
    out: dict[str, Any] = {"blocks": [], "runs": []}
    for b in blocks:
        out["blocks"].append({
            "protocol": b.protocol, "split": b.split, "subjects": b.subjects, "methods": b.methods,
            "lpips_scale": b.lpips_scale, "runs_per_cell": b.runs, "timing": b.timing,
            "metrics": {m: {meth: {**b.cells[m].get(meth, {}), "mean": b.mean(m, meth)} for meth in b.methods}
                        for m in b.metrics},
        })  # fmt: skip
    for r in results:
        out["runs"].append({k: r.get(k) for k in ("method", "subject", "seed", "run", "checkpoint_step")}
                           | {"protocol": r["protocol"]["name"], "results": r["_path"]})  # fmt: skip
    return out


def write_csv(blocks: list[Block], path: Path) -> None:
    """One row per protocol, split, metric and method; a column per subject, then the mean."""
    subjects = sorted({s for b in blocks for s in b.subjects})
    with atomic.replacing(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["protocol", "split", "metric", "method", *subjects, "mean"])
        for b in blocks:
            for m in b.metrics:
                for meth in b.methods:
                    row = b.cells[m].get(meth, {})
                    w.writerow([b.protocol, b.split, m, meth, *["" if row.get(s) is None else row[s] for s in subjects],
                                "" if b.mean(m, meth) is None else b.mean(m, meth)])  # fmt: skip


def plot_psnr_vs_time(results: list[dict[str, Any]], protocol: str, path: Path) -> Path | None:
    """PSNR of every run against its training time, one panel per split, a colour per method
    and a marker per subject."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter

    runs = [r for r in results if r["protocol"]["name"] == protocol and r.get("timing", {}).get("train_time_s")]
    splits = _ordered_splits({s for r in runs for s in r["splits"]})
    if not splits:
        return None
    methods = sorted({r["method"] for r in runs})
    subjects = sorted({r["subject"] for r in runs})
    colours = {m: plt.cm.tab10(i % 10) for i, m in enumerate(methods)}
    markers = {s: "os^Dv<>ph*"[i % 10] for i, s in enumerate(subjects)}
    seconds = FuncFormatter(lambda v, _: f"{v:g}")  # 20, 30, 40 rather than 2×10¹ on a log axis
    fig, axes = plt.subplots(1, len(splits), figsize=(4.2 * len(splits), 3.4), squeeze=False)
    for ax, split in zip(axes[0], splits):
        for r in runs:
            value = r["splits"].get(split, {}).get("psnr")
            if value is not None:
                ax.scatter(r["timing"]["train_time_s"], value, color=colours[r["method"]], marker=markers[r["subject"]], s=28)
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(seconds)
        ax.xaxis.set_minor_formatter(seconds)
        ax.set_xlabel("training time (s)")
        ax.set_ylabel("PSNR (dB)")
        ax.set_title(SPLIT_NAMES.get(split, split), fontsize=10)
        ax.grid(alpha=0.3)
    handles = [Line2D([], [], color=colours[m], marker="o", ls="", label=m) for m in methods]
    if len(subjects) > 1:
        handles += [Line2D([], [], color="0.4", marker=markers[s], ls="", label=s) for s in subjects]
    axes[0][0].legend(handles=handles, fontsize=8)
    fig.suptitle(f"PSNR vs training time, protocol {protocol}", fontsize=11)
    fig.tight_layout()
    with atomic.replacing(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def plot_psnr_per_frame(results: list[dict[str, Any]], protocol: str, path: Path) -> Path | None:
    """Per-timestep PSNR (mean over cameras and seeds): a row per split, a column per subject."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    runs = [r for r in results if r["protocol"]["name"] == protocol]
    splits = _ordered_splits({s for r in runs for s in r["splits"]})
    if not splits:
        return None
    subjects, methods = sorted({r["subject"] for r in runs}), sorted({r["method"] for r in runs})
    cols = min(4, len(subjects))
    fig, axes = plt.subplots(len(splits), cols, figsize=(4.2 * cols, 3.0 * len(splits)), squeeze=False)
    for row, split in zip(axes, splits):
        for ax, subject in zip(row, subjects):
            for i, m in enumerate(methods):
                per_t: dict[int, list[float]] = defaultdict(list)
                for r in runs:
                    if r["method"] == m and r["subject"] == subject and split in r["splits"]:
                        for p in r["splits"][split]["per_image"]:
                            if p.get("psnr") is not None and np.isfinite(p["psnr"]):
                                per_t[p["timestep"]].append(p["psnr"])
                if per_t:
                    ts = sorted(per_t)
                    ax.plot(ts, [np.mean(per_t[t]) for t in ts], marker="o", ms=3, label=m, color=plt.cm.tab10(i % 10))
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_xlabel("timestep")
            ax.set_ylabel("PSNR (dB)")
            ax.set_title(f"{subject}, {SPLIT_NAMES.get(split, split)}", fontsize=9)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"per-frame PSNR along the sequence, protocol {protocol} (first {cols} subjects)"
                 if len(subjects) > cols else f"per-frame PSNR along the sequence, protocol {protocol}", fontsize=11)  # fmt: skip
    fig.tight_layout()
    with atomic.replacing(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def _ordered_splits(splits: set[str]) -> list[str]:
    order = {s: i for i, s in enumerate(SPLIT_NAMES)}
    return sorted(splits, key=lambda s: (order.get(s, 99), s))


def write_tables(results: list[dict[str, Any]], out_dir: Path, metrics: list[str] | None = None) -> dict[str, Path]:
    """Writes table.{md,csv,json,tex} and the plots of every protocol found into ``out_dir``."""
    if not results:
        raise AvatarkitError("no results to tabulate: no run under the given folders has a results file")
    blocks = aggregate(results, metrics)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"md": out_dir / "table.md", "csv": out_dir / "table.csv", "json": out_dir / "table.json",
             "tex": out_dir / "table.tex"}  # fmt: skip
    atomic.write_text(files["md"], markdown(blocks))
    write_csv(blocks, files["csv"])
    atomic.write_text(files["json"], json.dumps(as_json(blocks, results), indent=2))
    atomic.write_text(files["tex"], latex(blocks))
    for protocol in sorted({b.protocol for b in blocks}):
        for key, fn, name in (("time", plot_psnr_vs_time, "psnr_vs_time"), ("frame", plot_psnr_per_frame, "psnr_per_frame")):
            made = fn(results, protocol, out_dir / f"{name}_{protocol}.png")
            if made is not None:
                files[f"{key}_{protocol}"] = made
    return files
