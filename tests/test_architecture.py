"""The package's layering, read from its imports (module level and inside functions alike).

docs/architecture.md's table says which rooms each room may import; this test reads that
table and keeps the code to it: every room on disk has a row, every import of a room's
modules lies inside its row, and no import cycle of any length exists.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from functools import lru_cache
from pathlib import Path

import pytest

import avatarkit

ROOT = Path(avatarkit.__file__).parent
DOC = ROOT.parent / "docs" / "architecture.md"
#: Top-level modules and packages that make up the core (the table's first row).
CORE_NAME = "core"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@lru_cache(maxsize=None)
def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def resolve(name: str, known: dict[str, Path]) -> str | None:
    """The avatarkit module an imported name lives in (``a.b.c`` may be the function c of a.b)."""
    while name:
        if name in known:
            return name
        name = name.rpartition(".")[0]
    return None


@lru_cache(maxsize=None)
def imports() -> dict[str, frozenset[str]]:
    """Every avatarkit module each module imports, wherever in the file the import stands."""
    known = modules()
    graph: dict[str, frozenset[str]] = {}
    for name, path in known.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*anchor, base] if base else anchor)
                # ``from pkg import sub`` depends on the submodule, not on the package's __init__.
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
            for target in targets:
                hit = resolve(target, known)
                if hit is not None and hit != name:
                    found.add(hit)
        graph[name] = frozenset(found)
    return graph


def package_of(module: str) -> str:
    """The room of a module: its package below avatarkit, its own name for a top-level
    module, "avatarkit" for the package root."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


@lru_cache(maxsize=None)
def table() -> dict[str, frozenset[str]]:
    """docs/architecture.md's rooms table: room -> the rooms (or ``room.module``) it may import,
    with the core's members spelled out."""
    rows, core = {}, set()
    text = DOC.read_text()
    start = text.index("| room | may import |")
    for line in text[start:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        room_cell, allowed_cell = line.strip("|").split("|")[:2]
        rooms = re.findall(r"`([^`]+)`", room_cell)
        if room_cell.strip().startswith(CORE_NAME + ":"):
            core = set(rooms)
            rooms = [CORE_NAME]
        for room in rooms:
            rows[room] = frozenset(re.findall(r"`([^`]+)`", allowed_cell))
    expanded = {}
    for room, allowed in rows.items():
        names = set(allowed - {CORE_NAME}) | (core if CORE_NAME in allowed else set())
        for member in core if room == CORE_NAME else [room]:
            expanded[member] = frozenset(names)
    return expanded


def rooms_on_disk() -> set[str]:
    return {package_of(m) for m in imports()}


def allowed(source: str, target: str) -> bool:
    """Whether module ``source`` may import module ``target`` under the table."""
    room, other = package_of(source), package_of(target)
    row = table()[room]
    if room == other or "*" in row or other in row:
        return True
    module = ".".join(target.split(".")[1:3])  # room.module
    return module in row


def test_the_import_reader_sees_function_level_imports():
    # avatarkit.cli imports avatarkit.errors inside a function only.
    assert "avatarkit.errors" in imports()["avatarkit.cli"]
    assert "avatarkit.engine.trainer" in imports()["avatarkit.commands.train"]


def test_the_table_has_a_row_for_every_room_and_no_other():
    assert sorted(rooms_on_disk() - set(table())) == []
    assert sorted(set(table()) - rooms_on_disk()) == []


def test_the_table_reader_reads_the_rows():
    assert table()["numba_runtime"] >= {"paths", "errors"} and "rasterizers" not in table()["numba_runtime"]
    assert "numba_runtime" in table()["deformers"] and "rasterizers" not in table()["deformers"]
    assert "engine.losses" in table()["eval"] and "engine" not in table()["eval"]


@pytest.mark.parametrize("room", sorted(rooms_on_disk()))
def test_a_room_imports_only_what_its_row_allows(room):
    graph = imports()
    assert sorted(f"{m} imports {t}" for m in graph if package_of(m) == room
                  for t in graph[m] if not allowed(m, t)) == []  # fmt: skip


def test_the_rule_sees_a_forbidden_import():
    # The rooms that share the numba runtime may not import each other's kernels.
    assert not allowed("avatarkit.deformers.voxel_kernel", "avatarkit.rasterizers.cpu_kernels")
    assert not allowed("avatarkit.eval.evaluate", "avatarkit.engine.trainer")
    assert allowed("avatarkit.eval.tto", "avatarkit.engine.losses")
    assert not allowed("avatarkit.errors", "avatarkit.body_models.smpl")


def cycles(graph: dict[str, frozenset[str]] | None = None) -> list[list[str]]:
    """Strongly connected groups of more than one module (Tarjan's algorithm)."""
    graph = imports() if graph is None else graph
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_of_any_length():
    assert cycles() == []


def test_the_cycle_finder_sees_long_cycles():
    ring = {f"m{i}": frozenset({f"m{(i + 1) % 5}"}) for i in range(5)} | {"x": frozenset({"m0"})}
    assert cycles(ring) == [[f"m{i}" for i in range(5)]]


#: Tensor factories that make a tensor on the default device unless told otherwise
#: (``*_like`` functions inherit their argument's device and are fine).
FACTORIES = frozenset({
    "zeros", "ones", "empty", "full", "arange", "linspace", "logspace", "eye", "tensor",
    "as_tensor", "rand", "randn", "randint", "randperm", "from_numpy",
})  # fmt: skip
#: Method calls that move their receiver to a device.
MOVES = frozenset({"to", "cuda"})
CPU_COMMENT = "cpu:"


def _moved(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    """Whether ``node`` is, directly or through a chain of method calls and subscripts,
    the receiver of a ``.to(...)`` or ``.cuda(...)`` call."""
    while True:
        parent = parents.get(node)
        if isinstance(parent, ast.Subscript) and parent.value is node:
            node = parent
            continue
        if not (isinstance(parent, ast.Attribute) and parent.value is node):
            return False
        call = parents.get(parent)
        if not (isinstance(call, ast.Call) and call.func is parent):
            return False
        if parent.attr in MOVES:
            return True
        node = call


def device_violations(source: str, path: str = "<string>") -> list[str]:
    """``path:line: source`` for every ``torch.<factory>(...)`` call in ``source`` that names no
    device, is not moved by ``.to``/``.cuda`` and has no ``# cpu: <reason>`` comment on its lines."""
    tree = ast.parse(source, path)
    lines = source.splitlines()
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = comments.get(tok.start[0], "") + tok.string
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    out = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name) and node.func.value.id == "torch"
                and node.func.attr in FACTORIES):  # fmt: skip
            continue
        if any(k.arg == "device" for k in node.keywords) or _moved(node, parents):
            continue
        span = range(node.lineno, (node.end_lineno or node.lineno) + 1)
        if any(CPU_COMMENT in comments.get(n, "") for n in span):
            continue
        out.append(f"{path}:{node.lineno}: {lines[node.lineno - 1].strip()}")
    return sorted(out, key=lambda s: (s.split(":")[0], int(s.split(":")[1])))


def test_tensor_factories_name_their_device():
    found = []
    for path in sorted(ROOT.rglob("*.py")):
        found += device_violations(path.read_text(), str(path.relative_to(ROOT.parent)))
    assert found == []


def test_the_device_rule_sees_a_factory_without_a_device():
    assert device_violations("torch.zeros(3)\n") == ["<string>:1: torch.zeros(3)"]
    assert device_violations("torch.zeros(3, device=d)\n") == []
    assert device_violations("torch.as_tensor(x).float().to(d)\n") == []
    assert device_violations("torch.as_tensor(x)[0].reshape(-1).cuda()\n") == []
    assert device_violations("torch.zeros(3)  # cpu: why\n") == []
    assert device_violations("torch.zeros(\n    3,  # cpu: why\n)\n") == []
    assert device_violations("torch.zeros_like(x)\n") == []
    assert device_violations("y = 1\ntorch.from_numpy(a)\n") == ["<string>:2: torch.from_numpy(a)"]
    # A comment that does not say why the CPU is meant does not count.
    assert device_violations("torch.from_numpy(a)  # numba\n") == ["<string>:1: torch.from_numpy(a)  # numba"]
    # Moving something the factory is only an argument of does not count.
    assert device_violations("f(torch.ones(2)).to(d)\n") == ["<string>:1: f(torch.ones(2)).to(d)"]
