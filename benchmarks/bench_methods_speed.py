"""Training speed of each method's default run: ms per step, stage profile, Gaussians, PSNR.

Each run is ``avatarkit train method=M`` on the method's default subject in a child
process, logging every step (``train.log_every=1``), with the stage timer on
(``AVATARKIT_STAGE_TIMER=1``). The full run (3000 steps) is then evaluated on the novel
views (``avatarkit eval splits=[val]``); ``--steps N`` runs the method's schedule scaled
to N steps (``train.iterations=N``: densification and decays at the same fractions of
the run) and reports the mean training PSNR of its last 10 steps, or with ``--eval`` the
novel-view PSNR as well.

``--baseline REV`` runs the same at another commit in the same invocation, alternating
with the working tree round by round so that both see the same machine load, and prints
the ratio of step times. The commit is checked out into a temporary ``git worktree`` and
run with this interpreter and ``PYTHONPATH=<worktree>`` (its ``avatarkit`` is checked
to be the one imported). numba's kernel cache is keyed by the source file's path and
modification time: the worktree lives at a fixed path apart from this tree, and every
file gets as its time that of the last commit that changed the rasterizer package, so a
later baseline with the same kernels loads them instead of compiling (minutes on two
busy cores), and one with other kernels compiles its own. A baseline without the stage
timer reports ms/step and PSNR only. A run that fails is reported and skipped.

    python benchmarks/bench_methods_speed.py [--methods gaussianavatars gart hugs gauhuman]
        [--steps 100] [--baseline HEAD~1] [--rounds 1] [--eval] [--out DIR] [--set OVERRIDE]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("gaussianavatars", "gart", "hugs", "gauhuman")
STAGES = ("pose", "raster_forward", "loss", "backward", "raster_backward", "finite_checks", "optimiser",
          "densifier", "rest")  # fmt: skip
SKIP = 5  # steps left out of the steady median (the first loads kernels and caches)
PSNR_TAIL = 10  # training PSNR: mean over this many last steps


@dataclass
class Tree:
    """A source tree the runs import avatarkit from."""

    label: str
    path: Path
    commit: str


@dataclass
class Result:
    """One training run, read back from its metrics.jsonl (and results.json)."""

    steps: list[float]  # ms of each step
    losses: list[float]  # training loss of each step
    stages: dict[str, float]  # mean ms per steady step, by stage; empty without the timer
    gaussians: int
    train_psnr: float
    wall_s: float
    eval_psnr: float | None = None
    extra: dict = field(default_factory=dict)

    @property
    def first_ms(self) -> float:
        return self.steps[0]

    @property
    def median_ms(self) -> float:
        steady = self.steps[SKIP:] if len(self.steps) > 2 * SKIP else self.steps[1:] or self.steps
        return statistics.median(steady)


def git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def child_env(tree: Tree) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "HYDRA_FULL_ERROR")}
    return env | {"PYTHONPATH": str(tree.path), "AVATARKIT_STAGE_TIMER": "1"}


def check_import(tree: Tree) -> None:
    """Refuses to measure a tree whose runs would import avatarkit from elsewhere."""
    found = subprocess.run([sys.executable, "-c", "import avatarkit; print(avatarkit.__file__)"], env=child_env(tree),
                           cwd=tempfile.gettempdir(), check=True, capture_output=True, text=True).stdout.strip()  # fmt: skip
    if Path(found).resolve().parent != (tree.path / "avatarkit").resolve():
        raise SystemExit(f"{tree.label}: 'import avatarkit' resolves to {found}, not under {tree.path}")


def add_worktree(rev: str, parent: Path) -> Tree:
    """Checks ``rev`` out under ``parent`` with reproducible file times (see the module doc)."""
    commit = git("rev-parse", "--verify", f"{rev}^{{commit}}")
    stamp = kernel_stamp(commit)
    path = parent / "avatarkit-bench-baseline"
    if path.exists():
        raise SystemExit(f"{path} exists already (another benchmark running?); remove it or wait")
    git("worktree", "add", "--detach", str(path), commit)
    for f in path.rglob("*"):
        if f.is_file() and ".git" not in f.parts:
            os.utime(f, (stamp, stamp))
    return Tree(f"baseline {commit[:8]}", path, commit)


def kernel_stamp(commit: str) -> int:
    """Commit time of the last change to the rasterizer package or the numba runtime at ``commit``."""
    return int(git("log", "-1", "--format=%ct", commit, "--", "avatarkit/rasterizers", "avatarkit/numba_runtime"))


class RunFailed(Exception):
    """A child ``avatarkit`` command exited non-zero."""


def remove_worktree(tree: Tree) -> None:
    git("worktree", "remove", "--force", str(tree.path))


def precompile(tree: Tree) -> None:
    """Compiles (or loads) the tree's kernels before any timed run, where the tree can
    (the command moved from the rasterizer package to the commands when the loss got kernels)."""
    for module in ("avatarkit.commands.precompile", "avatarkit.rasterizers.precompile"):
        if (tree.path / (module.replace(".", "/") + ".py")).exists():
            say(f"{tree.label}: compiling or loading the cpu kernels")
            subprocess.run([sys.executable, "-m", module], env=child_env(tree), cwd=tempfile.gettempdir(),
                           check=True, capture_output=True)  # fmt: skip
            return


def train_args(method: str, steps: int | None, extra: list[str], outputs: Path) -> list[str]:
    run = [f"method={method}", f"outputs={outputs}", "train.log_every=1", "train.preview_every=0",
           "train.checkpoint_every=1000000", *extra]  # fmt: skip
    return run if steps is None else [*run, f"train.iterations={steps}"]


def avatarkit(tree: Tree, args: list[str], cwd: Path, log: Path) -> str:
    """Runs one ``avatarkit`` command of ``tree``; returns its stdout, or raises with its log's tail."""
    with log.open("w") as out:
        done = subprocess.run([sys.executable, "-m", "avatarkit", *args], env=child_env(tree), cwd=cwd,
                              stdout=subprocess.PIPE, stderr=out, text=True)  # fmt: skip
    if done.returncode != 0:
        tail = log.read_text().splitlines()[-15:]
        raise RunFailed(f"{tree.label}: avatarkit {' '.join(args)} failed ({done.returncode}):\n" + "\n".join(tail))
    return done.stdout


def read_run(run_dir: Path) -> Result:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    elapsed = [0.0] + [r["elapsed_s"] for r in rows]
    steps = [1e3 * (b - a) for a, b in zip(elapsed, elapsed[1:])]
    steady = rows[SKIP:] if len(rows) > 2 * SKIP else rows
    stages = {s: statistics.fmean(r[f"stage_ms/{s}"] for r in steady) for s in (*STAGES, "total")
              if f"stage_ms/{s}" in rows[-1]}  # fmt: skip
    return Result(steps, [r["loss"] for r in rows], stages, int(rows[-1]["n"]), statistics.fmean(r["psnr"] for r in rows[-PSNR_TAIL:]),
                  rows[-1]["elapsed_s"], extra={"peak_memory_mb": rows[-1].get("peak_memory_mb")})  # fmt: skip


def run_once(tree: Tree, method: str, args: argparse.Namespace, work: Path, tag: str) -> Result:
    outputs = work / tag
    outputs.mkdir(parents=True)
    stdout = avatarkit(tree, ["train", *train_args(method, args.steps, args.set, outputs)], work, outputs / "train.log")
    run_dir = Path(next(line for line in stdout.splitlines() if line.startswith("run: "))[5:].strip())
    result = read_run(run_dir)
    if args.eval or args.steps is None:
        avatarkit(tree, ["eval", f"run={run_dir}", "splits=[val]", "write_images=false"], work, outputs / "eval.log")
        result.eval_psnr = json.loads((run_dir / "results.json").read_text())["splits"]["val"]["psnr"]
    return result


def loss_gap(a: Result, b: Result) -> float:
    """Largest relative difference of two runs' training losses over their common steps."""
    return max(abs(x - y) / max(abs(y), 1e-12) for x, y in zip(a.losses, b.losses))


def table(results: dict[str, dict[str, list[Result]]], trees: list[Tree], steps: int | None) -> str:
    """Markdown: one row per method and tree (medians over rounds; the loss gap from the first
    round), then the stage profile."""
    psnr_kind = "novel-view PSNR" if steps is None else "train PSNR (last 10 steps) / novel-view PSNR"
    lines = [f"| method | tree | ms/step (median, steady) | first step (ms) | training wall (s) | Gaussians | {psnr_kind} "
             "| vs baseline | loss Δ vs baseline (max, rel.) |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for method, by_tree in results.items():
        if not all(by_tree.values()):
            lines.append(f"| {method} | " + ", ".join(f"{t} failed" for t, rs in by_tree.items() if not rs) + " |" * 8)
            continue
        base = statistics.median(r.median_ms for r in by_tree[trees[-1].label]) if len(trees) > 1 else None
        for tree in trees:
            rs = by_tree[tree.label]
            ms = statistics.median(r.median_ms for r in rs)
            ratio = f"{base / ms:.2f}×" if base is not None and tree is not trees[-1] else ("1.00×" if base else "–")
            gap = f"{loss_gap(rs[0], by_tree[trees[-1].label][0]):.1e}" if base is not None and tree is not trees[-1] else "–"
            psnr = statistics.fmean(r.eval_psnr if steps is None else r.train_psnr for r in rs)
            if steps is not None and rs[0].eval_psnr is not None:
                psnr_s = f"{psnr:.2f} / {statistics.fmean(r.eval_psnr for r in rs):.2f}"
            else:
                psnr_s = f"{psnr:.2f}"
            lines.append(f"| {method} | {tree.label} | {ms:.1f} | {statistics.median(r.first_ms for r in rs):.0f} | "
                         f"{statistics.median(r.wall_s for r in rs):.1f} | {rs[0].gaussians} | {psnr_s} | {ratio} | {gap} |")  # fmt: skip
    lines += ["", "Stage profile (mean ms per steady step, % of the step; raster_backward is part of backward):", "",
              "| method | tree | " + " | ".join(STAGES) + " |", "|---|---|" + "---|" * len(STAGES)]  # fmt: skip
    for method, by_tree in results.items():
        for tree in trees:
            rs = [r for r in by_tree[tree.label] if r.stages]
            if not rs:
                continue
            mean = {s: statistics.fmean(r.stages.get(s, 0.0) for r in rs) for s in (*STAGES, "total")}
            cells = [f"{mean[s]:.1f} ({100 * mean[s] / mean['total']:.0f} %)" for s in STAGES]
            lines.append(f"| {method} | {tree.label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--steps", type=int, default=None, help="the schedule scaled to N steps (default: the full run)")
    parser.add_argument("--baseline", metavar="REV", help="also run this commit, alternating, and print the ratio")
    parser.add_argument("--rounds", type=int, default=1, help="runs per method and tree, alternating trees")
    parser.add_argument("--eval", action="store_true", help="with --steps: also the novel-view PSNR")
    parser.add_argument("--out", type=Path, help="folder to write table.md and results.json into")
    parser.add_argument("--set", action="append", default=[], metavar="OVERRIDE", help="an extra Hydra override")
    args = parser.parse_args(argv)
    if args.steps is not None and args.steps < 2 * SKIP + 1:
        parser.error(f"--steps must be at least {2 * SKIP + 1}, got {args.steps}")
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")
    return args


def main(argv: list[str] | None = None) -> str:
    args = parse(argv)
    # A stop (SIGTERM, or SIGINT even where a background shell ignores it) ends the running
    # child and removes the worktree and the runs through the ``finally`` below.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _frame: sys.exit(128 + signum))
    work = Path(tempfile.mkdtemp(prefix="avatarkit-bench-runs-"))
    head = Tree("working tree", ROOT, git("rev-parse", "HEAD"))
    changed = " with uncommitted changes" if git("status", "--porcelain", "-uno") else ""
    trees = [head]
    try:
        if args.baseline:
            trees.append(add_worktree(args.baseline, Path(tempfile.gettempdir())))
        for tree in trees:
            check_import(tree)
            precompile(tree)
        results: dict[str, dict[str, list[Result]]] = {m: {t.label: [] for t in trees} for m in args.methods}
        total, done = len(args.methods) * len(trees) * args.rounds, 0
        for method in args.methods:
            for r in range(args.rounds):
                for tree in trees if r % 2 == 0 else trees[::-1]:
                    done += 1
                    say(f"[{done}/{total}] {method}, {tree.label}, round {r + 1}: "
                        f"{args.steps or 'full'} steps (load {os.getloadavg()[0]:.1f})")  # fmt: skip
                    start = time.perf_counter()
                    name = f"{method}-{'working' if tree is head else 'baseline'}-{r}"  # HEAD may be the baseline
                    try:
                        res = run_once(tree, method, args, work, name)
                    except RunFailed as failed:
                        say(f"    failed, skipped: {failed}")
                        continue
                    results[method][tree.label].append(res)
                    say(f"    {res.median_ms:.1f} ms/step, first {res.first_ms:.0f} ms, {res.gaussians} Gaussians, "
                        f"{time.perf_counter() - start:.0f} s")  # fmt: skip
            if args.out:  # what is done so far, should a later method be stopped
                write_out(args.out, report(args, argv, trees, changed, results), results)
    finally:
        for tree in trees[1:]:
            remove_worktree(tree)
        shutil.rmtree(work, ignore_errors=True)
    text = report(args, argv, trees, changed, results)
    print(text)
    if args.out:
        write_out(args.out, text, results)
    return text


def report(args: argparse.Namespace, argv: list[str] | None, trees: list[Tree], changed: str,
           results: dict[str, dict[str, list[Result]]]) -> str:  # fmt: skip
    done = {m: bt for m, bt in results.items() if any(bt.values())}
    header = (f"`python benchmarks/bench_methods_speed.py {' '.join(argv if argv is not None else sys.argv[1:])}`; "
              f"working tree at {trees[0].commit[:8]}{changed}{'' if len(trees) == 1 else f', baseline {trees[1].commit[:8]}'}; "
              f"load average {' / '.join(f'{v:.1f}' for v in os.getloadavg())} at the end\n\n")  # fmt: skip
    return header + table(done, trees, args.steps)


def write_out(out: Path, text: str, results: dict[str, dict[str, list[Result]]]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(text)
    raw = {m: {t: [vars(r) for r in rs] for t, rs in bt.items()} for m, bt in results.items()}
    (out / "results.json").write_text(json.dumps(raw, indent=1))


if __name__ == "__main__":
    main()
