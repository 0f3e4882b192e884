"""Mutation check: do the tests catch a plausible bug in the code they cover?

Applies, one at a time, the single mutations listed in ``benchmarks/mutations.json`` (an
operator, a constant, an off-by-one, a swapped axis, a dropped term) to a private copy of
the source tree, runs the tests listed for each, and prints the kill rate per room
(``avatarkit/<room>/``): a mutant is *killed* when a listed test fails (or the run passes
its timeout, reported apart), *survives* when they all pass.

    .venv/bin/python benchmarks/mutation_check.py --rooms engine deformers --out /tmp/mutation.md
    .venv/bin/python benchmarks/mutation_check.py --list
    .venv/bin/python benchmarks/mutation_check.py --only engine-ssim-c1

Why a driver of its own rather than mutmut or cosmic-ray (both install from PyPI): they
enumerate every mutable site of a module (thousands here) and run the tests for each, or
first a coverage pass of the whole suite; neither takes a short list of chosen mutations
with the test files that cover each, which is what fits a suite whose test files take
20-60 s each on two cores. The list is kept by hand: each entry names the module, an exact
snippet that occurs once there, its replacement, and the covering test files (or node ids).
``tests/benchmarks/test_mutation_check.py`` checks the list against the current source.

Safety: the source tree is never written. It is copied (without .git, .venv, caches) under
``--work``; every test run imports avatarkit from that copy (``PYTHONPATH``), and a pytest
plugin written into the copy stops the run unless ``avatarkit.__file__`` and the mutated
module come from there. Runs write no bytecode, and a mutated module is restored with its
original bytes and modification time. Kernel modules (numba) keep their JIT cache keyed by
path and mtime, so a mutant of one compiles into a throwaway cache of its own.
"""

from __future__ import annotations

import argparse
import ast
import concurrent.futures
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MUTATIONS = Path(__file__).resolve().with_name("mutations.json")
ROOMS = ("engine", "deformers", "densifiers", "rasterizers", "eval")
#: Exit status of the guard plugin when a run would import avatarkit from outside the copy.
GUARD_STATUS = 86
#: What a copy leaves out: git state, environments, caches, run outputs.
IGNORED = (".git", ".venv", "__pycache__", ".pytest_cache", "*.pyc", "outputs", "multirun", "*.egg-info", "build", "dist")
MARKER = ".avatarkit-mutation-tree"
GUARD_MODULE = "_avatarkit_mutation_guard"
GUARD_SOURCE = '''"""Written by benchmarks/mutation_check.py: refuses a run that imports avatarkit from elsewhere."""
import json
import os
import re
import sys

import pytest

_TREE = os.path.realpath(os.environ["AVATARKIT_MUTATION_TREE"])


def _inside(path):
    return path is not None and os.path.realpath(path).startswith(_TREE + os.sep)


def pytest_configure(config):
    import avatarkit

    if not _inside(avatarkit.__file__):
        pytest.exit(f"mutation guard: avatarkit imported from {avatarkit.__file__}, not from {_TREE}",
                    returncode=%d)


def pytest_sessionfinish(session, exitstatus):
    name = os.environ.get("AVATARKIT_MUTATION_MODULE")
    report = os.environ.get("AVATARKIT_MUTATION_REPORT")
    module = sys.modules.get(name) if name else None
    where = getattr(module, "__file__", None)
    if report:
        with open(report, "w") as f:
            json.dump({"module": name, "imported": module is not None, "file": where}, f)
    if module is not None and not _inside(where):
        session.exitstatus = %d
''' % (GUARD_STATUS, GUARD_STATUS)


@dataclass(frozen=True)
class Mutation:
    """One single-point change of a module and the tests that should notice it."""

    id: str
    module: str  # path from the repository root, avatarkit/<room>/...
    find: str  # exact text, occurring once in the module
    replace: str
    description: str
    tests: tuple[str, ...]  # test files or node ids, from the repository root
    kind: str = ""  # operator | constant | comparison | off-by-one | axis | dropped-term | ...

    @property
    def room(self) -> str:
        parts = Path(self.module).parts
        return parts[1] if len(parts) > 2 and parts[0] == "avatarkit" else parts[0]

    @property
    def module_name(self) -> str:
        return ".".join(Path(self.module).with_suffix("").parts)


@dataclass
class Outcome:
    mutation: Mutation
    status: str  # killed | timeout | survived | error
    seconds: float
    detail: str = ""


def load_mutations(path: Path = DEFAULT_MUTATIONS) -> list[Mutation]:
    """The mutation list; ids must be unique and every entry complete."""
    data = json.loads(Path(path).read_text())
    out, seen = [], set()
    for i, entry in enumerate(data["mutations"]):
        missing = [k for k in ("id", "module", "find", "replace", "description", "tests") if k not in entry]
        if missing:
            raise ValueError(f"{path}: mutation #{i} lacks {missing}")
        if entry["id"] in seen:
            raise ValueError(f"{path}: mutation id {entry['id']!r} listed twice")
        if entry["find"] == entry["replace"]:
            raise ValueError(f"{path}: mutation {entry['id']!r} replaces its snippet by itself")
        seen.add(entry["id"])
        tests = entry["tests"]
        out.append(Mutation(entry["id"], entry["module"], entry["find"], entry["replace"], entry["description"],
                            tuple([tests] if isinstance(tests, str) else tests), entry.get("kind", "")))  # fmt: skip
    return out


def problems(mutations: list[Mutation], root: Path = REPO) -> list[str]:
    """What is wrong with the list against the source under ``root`` (empty: nothing)."""
    found = []
    for m in mutations:
        path = root / m.module
        if not path.is_file():
            found.append(f"{m.id}: module {m.module} does not exist")
            continue
        n = path.read_text().count(m.find)
        if n != 1:
            found.append(f"{m.id}: the snippet occurs {n} times in {m.module}, expected once: {m.find!r}")
        if not m.tests:
            found.append(f"{m.id}: no test listed")
        for t in m.tests:
            if not (root / t.split("::")[0]).is_file():
                found.append(f"{m.id}: test file {t.split('::')[0]} does not exist")
    return found


# -- the private copy ------------------------------------------------------------------------


def make_tree(dest: Path, source: Path = REPO) -> Path:
    """A fresh copy of ``source`` at ``dest``, with the guard plugin; refuses to write inside ``source``."""
    dest, source = dest.resolve(), source.resolve()
    if dest == source or source in dest.parents or dest in source.parents:
        raise SystemExit(f"mutation_check: the copy {dest} must lie outside the source tree {source}")
    if dest.exists():
        if not (dest / MARKER).is_file():
            raise SystemExit(f"mutation_check: {dest} exists and is not a copy this script made; choose another --work")
        shutil.rmtree(dest)
    shutil.copytree(source, dest, ignore=shutil.ignore_patterns(*IGNORED), symlinks=True)
    (dest / MARKER).write_text(f"copy of {source} for benchmarks/mutation_check.py\n")
    (dest / f"{GUARD_MODULE}.py").write_text(GUARD_SOURCE)
    return dest


def _numba_imports(tree: Path) -> dict[str, set[str]]:
    """For each avatarkit module, the names that numba kernel modules import from it
    (the numba modules themselves map to {"*"}). numba bakes such globals into the compiled
    code and keys its cache on the kernel file's own path and mtime only."""
    out: dict[str, set[str]] = {}
    for path in sorted((tree / "avatarkit").rglob("*.py")):
        try:
            mod = ast.parse(path.read_text())
        except SyntaxError:
            continue
        imports = [n for n in ast.walk(mod) if isinstance(n, (ast.Import, ast.ImportFrom))]
        is_kernel = any(
            (isinstance(n, ast.Import) and any(a.name.split(".")[0] == "numba" for a in n.names))
            or (isinstance(n, ast.ImportFrom) and (n.module or "").split(".")[0] == "numba")
            for n in imports
        )
        if not is_kernel:
            continue
        out.setdefault(".".join(path.relative_to(tree).with_suffix("").parts), set()).add("*")
        for n in imports:
            if isinstance(n, ast.ImportFrom) and n.level == 0 and (n.module or "").startswith("avatarkit."):
                out.setdefault(n.module, set()).update(a.name for a in n.names)
    return out


def needs_fresh_numba(tree: Path, m: Mutation) -> bool:
    """Whether a mutant must compile into a cache of its own: it changes a kernel module, or
    assigns a name that a kernel module imports (a constant compiled into the kernels)."""
    names = _numba_imports(tree).get(m.module_name, set())
    return "*" in names or any(re.search(rf"\b{re.escape(n)}\s*(:[^=\n]*)?=(?!=)", m.find) for n in names)


class Applied:
    """Context manager: the mutation written into the copy, then the original bytes and mtime restored."""

    def __init__(self, tree: Path, mutation: Mutation):
        self.path = tree / mutation.module
        self.mutation = mutation

    def __enter__(self) -> Path:
        self.original = self.path.read_bytes()
        self.stat = self.path.stat()
        text = self.original.decode()
        n = text.count(self.mutation.find)
        if n != 1:
            raise ValueError(f"{self.mutation.id}: the snippet occurs {n} times in {self.mutation.module}, expected once")
        self.path.write_text(text.replace(self.mutation.find, self.mutation.replace))
        _drop_bytecode(self.path)
        return self.path

    def __exit__(self, *exc) -> None:
        self.path.write_bytes(self.original)
        os.utime(self.path, ns=(self.stat.st_atime_ns, self.stat.st_mtime_ns))
        _drop_bytecode(self.path)


def _drop_bytecode(path: Path) -> None:
    cache = path.parent / "__pycache__"
    if cache.is_dir():
        for pyc in cache.glob(f"{path.stem}.*.pyc"):
            pyc.unlink(missing_ok=True)


# -- running the tests ---------------------------------------------------------------------


def run_env(tree: Path, numba_cache: Path, module: str | None, report: Path | None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tree), *filter(None, [env.get("PYTHONPATH")])])
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env["PYTHONNOUSERSITE"] = "1"
    env["NUMBA_CACHE_DIR"] = str(numba_cache)
    env["AVATARKIT_MUTATION_TREE"] = str(tree)
    env.pop("AVATARKIT_MUTATION_MODULE", None)
    env.pop("AVATARKIT_MUTATION_REPORT", None)
    if module:
        env["AVATARKIT_MUTATION_MODULE"] = module
    if report:
        env["AVATARKIT_MUTATION_REPORT"] = str(report)
    return env


def check_imports(tree: Path, python: str, numba_cache: Path) -> str:
    """Where a test run in the copy imports avatarkit from; exits unless it is the copy."""
    out = subprocess.run([python, "-c", "import avatarkit; print(avatarkit.__file__)"], cwd=tree,
                         env=run_env(tree, numba_cache, None, None), capture_output=True, text=True, timeout=300)  # fmt: skip
    where = out.stdout.strip()
    if out.returncode or not os.path.realpath(where).startswith(str(tree.resolve()) + os.sep):
        raise SystemExit(f"mutation_check: avatarkit imports from {where or out.stderr.strip()!r}, not from the copy {tree}")
    return where


def pytest_cmd(python: str, tests: tuple[str, ...], stop_first: bool = True) -> list[str]:
    return [python, "-m", "pytest", *(["-x"] if stop_first else []), "-q", "-p", "no:cacheprovider",
            "-p", GUARD_MODULE, "--rootdir", ".", *tests]  # fmt: skip


def run_tests(tree: Path, python: str, tests: tuple[str, ...], timeout: float, numba_cache: Path,
              module: str | None = None, log: Path | None = None) -> tuple[int | None, float, dict]:  # fmt: skip
    """Runs pytest on ``tests`` in the copy; (exit status or None on timeout, seconds, guard report)."""
    report = Path(tempfile.mkstemp(prefix="guard-", suffix=".json", dir=tree.parent)[1])
    report.write_text("{}")
    t0 = time.perf_counter()
    with open(log or os.devnull, "w") as out:
        proc = subprocess.Popen(pytest_cmd(python, tests), cwd=tree, env=run_env(tree, numba_cache, module, report),
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
        try:
            code = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the run's own process group (pytest and what it started)
            proc.wait()
            code = None
    seconds = time.perf_counter() - t0
    try:
        guard = json.loads(report.read_text() or "{}")
    finally:
        report.unlink(missing_ok=True)
    if code == GUARD_STATUS:
        raise SystemExit(f"mutation_check: the guard stopped a run in {tree} (avatarkit or {module} imported "
                         f"from outside the copy); see {log}")  # fmt: skip
    return code, seconds, guard


def judge(code: int | None) -> str:
    """pytest's exit status as the mutant's fate: 0 all passed, 1 failed, 2 interrupted (an import error
    at collection), 3 internal error; 4 (usage) and 5 (nothing collected) are the list's fault."""
    if code is None:
        return "timeout"
    if code == 0:
        return "survived"
    if code in (1, 2, 3):
        return "killed"
    return "error"


def mutate_and_run(tree: Path, python: str, m: Mutation, timeout: float, numba_cache: Path, logs: Path) -> Outcome:
    log = logs / f"{m.id}.log"
    cache = numba_cache
    fresh = needs_fresh_numba(tree, m)
    if fresh:  # its kernels would otherwise come from the cache of the original source
        cache = Path(tempfile.mkdtemp(prefix=f"numba-{m.id}-", dir=tree.parent))
    try:
        with Applied(tree, m):
            code, seconds, guard = run_tests(tree, python, m.tests, timeout, cache, m.module_name, log)
    finally:
        if fresh:
            shutil.rmtree(cache, ignore_errors=True)
    status = judge(code)
    detail = ""
    if status == "survived" and guard.get("imported") is False:
        detail = f"{m.module_name} never imported by the tests"
    elif status == "error":
        detail = f"pytest exit status {code}, see {log}"
    elif status == "timeout":
        detail = f"over {timeout:.0f} s"
    else:
        detail = _last_failure(log) if status == "killed" else ""
    return Outcome(m, status, seconds, detail)


def _last_failure(log: Path) -> str:
    """The first FAILED/ERROR line pytest's short summary printed."""
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    for line in lines:
        if line.startswith(("FAILED ", "ERROR ")):
            return line[:200]
    return ""


# -- reporting ------------------------------------------------------------------------------


@dataclass
class RoomTally:
    mutations: int = 0
    killed: int = 0  # timeouts included
    timeouts: int = 0
    survived: int = 0
    errors: int = 0
    survivors: list[Outcome] = field(default_factory=list)

    @property
    def rate(self) -> float | None:
        judged = self.killed + self.survived
        return self.killed / judged if judged else None


def tally(outcomes: list[Outcome], rooms: list[str]) -> dict[str, RoomTally]:
    out = {r: RoomTally() for r in rooms}
    for o in outcomes:
        t = out.setdefault(o.mutation.room, RoomTally())
        t.mutations += 1
        if o.status in ("killed", "timeout"):
            t.killed += 1
            t.timeouts += o.status == "timeout"
        elif o.status == "survived":
            t.survived += 1
            t.survivors.append(o)
        else:
            t.errors += 1
    return out


def _pct(rate: float | None) -> str:
    return "n/a" if rate is None else f"{100 * rate:.0f} %"


def markdown(outcomes: list[Outcome], rooms: list[str], seconds: float) -> str:
    tallies = tally(outcomes, rooms)
    total = RoomTally()
    lines = ["| room | mutations | killed | of which timeouts | survived | errors | kill rate |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for room, t in tallies.items():
        if not t.mutations:
            continue
        lines.append(f"| {room} | {t.mutations} | {t.killed} | {t.timeouts} | {t.survived} | {t.errors} | {_pct(t.rate)} |")
        for k in ("mutations", "killed", "timeouts", "survived", "errors"):
            setattr(total, k, getattr(total, k) + getattr(t, k))
    lines.append(f"| **all** | {total.mutations} | {total.killed} | {total.timeouts} | {total.survived} | "
                 f"{total.errors} | **{_pct(total.rate)}** |")  # fmt: skip
    lines += ["", f"Wall time: {seconds / 60:.1f} min.", ""]
    survivors = [o for o in outcomes if o.status == "survived"]
    lines.append("Survivors:" if survivors else "Survivors: none.")
    for o in survivors:
        m = o.mutation
        note = f" ({o.detail})" if o.detail else ""
        lines.append(f"- `{m.id}` ({m.module}): {m.description}{note}")
    errors = [o for o in outcomes if o.status == "error"]
    if errors:
        lines += ["", "Errors (not counted):"] + [f"- `{o.mutation.id}`: {o.detail}" for o in errors]
    return "\n".join(lines) + "\n"


def list_mutations(mutations: list[Mutation]) -> str:
    lines = []
    for m in mutations:
        lines.append(f"{m.id:32s} {m.room:11s} {m.kind:12s} {m.module}: {m.description}")
        lines.append(f"{'':32s} tests: {' '.join(m.tests)}")
    return "\n".join(lines)


# -- command line -----------------------------------------------------------------------------


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mutations", type=Path, default=DEFAULT_MUTATIONS, help="the mutation list (JSON)")
    p.add_argument("--rooms", nargs="+", choices=ROOMS, default=list(ROOMS), help="rooms to mutate (default: all)")
    p.add_argument("--only", action="append", default=[], metavar="ID", help="run only these mutation ids (repeatable)")
    p.add_argument("--list", action="store_true", help="print the selected mutations and exit")
    p.add_argument("--jobs", type=int, default=1, help="mutants run at once, each in its own copy (default 1)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per mutant's test run; over it counts as killed")
    p.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "avatarkit-mutation",
                   help="folder for the private copies, logs and caches (outside the repository)")
    p.add_argument("--no-baseline", action="store_true", help="skip the run of the selected tests on the unmutated copy")
    p.add_argument("--out", type=Path, help="write the results table as Markdown here")
    p.add_argument("--json", type=Path, help="write every outcome as JSON here")
    p.add_argument("--python", default=sys.executable, help="interpreter that runs pytest (default: this one)")
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error("--jobs must be >= 1")
    if args.timeout <= 0:
        p.error("--timeout must be > 0")
    return args


def select(mutations: list[Mutation], rooms: list[str], only: list[str]) -> list[Mutation]:
    ids = {i for item in only for i in item.split(",") if i}
    unknown = ids - {m.id for m in mutations}
    if unknown:
        raise SystemExit(f"mutation_check: unknown mutation id(s) {sorted(unknown)}")
    return [m for m in mutations if (m.id in ids if ids else m.room in rooms)]


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    mutations = select(load_mutations(args.mutations), args.rooms, args.only)
    if args.list:
        print(list_mutations(mutations))
        return 0
    bad = problems(mutations)
    if bad:
        print("mutation_check: the list does not match the source:\n  " + "\n  ".join(bad), file=sys.stderr)
        return 2
    if not mutations:
        print("mutation_check: nothing selected", file=sys.stderr)
        return 2
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    logs = work / "logs"
    logs.mkdir(exist_ok=True)
    numba_cache = work / "numba-cache"
    t_start = time.perf_counter()
    jobs = min(args.jobs, len(mutations))
    trees = [make_tree(work / f"tree-{i}") for i in range(jobs)]
    where = check_imports(trees[0], args.python, numba_cache)
    print(f"copies: {', '.join(map(str, trees))}; avatarkit imports from {where}", flush=True)

    if not args.no_baseline:
        union = tuple(dict.fromkeys(t for m in mutations for t in m.tests))
        print(f"baseline: {len(union)} test files/ids on the unmutated copy ...", flush=True)
        code, seconds, _ = run_tests(trees[0], args.python, union, max(args.timeout, 60.0) * 4, numba_cache,
                                     log=logs / "baseline.log")  # fmt: skip
        if code != 0:
            print(f"mutation_check: the unmutated tests fail (status {code}, {seconds:.0f} s); see {logs / 'baseline.log'}",
                  file=sys.stderr)  # fmt: skip
            return 2
        print(f"baseline: passed in {seconds:.0f} s", flush=True)

    outcomes: list[Outcome] = []
    free = list(trees)

    def one(m: Mutation) -> Outcome:
        tree = free.pop()
        try:
            return mutate_and_run(tree, args.python, m, args.timeout, numba_cache, logs)
        finally:
            free.append(tree)

    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        for i, o in enumerate(pool.map(one, mutations), 1):
            outcomes.append(o)
            print(f"[{i}/{len(mutations)}] {o.status:8s} {o.seconds:6.1f} s  {o.mutation.id}"
                  + (f"  {o.detail}" if o.detail else ""), flush=True)  # fmt: skip
    seconds = time.perf_counter() - t_start
    table = markdown(outcomes, args.rooms, seconds)
    print()
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)
    if args.json:
        args.json.write_text(json.dumps([{"id": o.mutation.id, "room": o.mutation.room, "status": o.status,
                                          "seconds": round(o.seconds, 1), "detail": o.detail} for o in outcomes],
                                        indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
