"""The package's layering, read from its imports (module level and inside functions alike).

docs/architecture.md draws the layers; this test keeps the code to the drawing:
components never reach up into the engine or the commands, the tools that open a trained
avatar (eval, export, viewer) never import the engine, and no two modules import each other.
"""

from __future__ import annotations

import ast
from functools import lru_cache
from pathlib import Path

import pytest

import avatarkit

ROOT = Path(avatarkit.__file__).parent
COMPONENTS = ("body_models", "deformers", "densifiers", "rasterizers", "data")
UPPER = ("engine", "eval", "export", "viewer", "commands")
#: The packages that open a trained avatar; they use avatarkit.avatar, not the trainer's engine.
AVATAR_USERS = ("eval", "export", "viewer")
#: engine modules these may use: the photometric loss (pure functions) and its numba kernels,
#: which eval's test-time pose refinement fits with, as training does.
ENGINE_SHARED = ("avatarkit.engine.losses", "avatarkit.engine.ssim_kernel")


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
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def offending(sources: tuple[str, ...], targets: tuple[str, ...]) -> list[str]:
    return sorted(
        f"{m} imports {t}"
        for m, deps in imports().items()
        if package_of(m) in sources
        for t in deps
        if package_of(t) in targets
    )


def test_the_import_reader_sees_function_level_imports():
    # avatarkit.cli imports avatarkit.errors inside a function only.
    assert "avatarkit.errors" in imports()["avatarkit.cli"]
    assert "avatarkit.engine.trainer" in imports()["avatarkit.commands.train"]


def test_components_do_not_import_the_layers_above_them():
    assert offending(COMPONENTS, UPPER) == []


#: The rest of docs/architecture.md's table: package -> packages it never imports.
#: "" is the core: the top-level modules (registry, gaussians, rotations, errors ...).
NEVER = {
    "body_models": ("deformers", "densifiers", "rasterizers", "data", "avatar"),
    "rasterizers": ("body_models", "deformers", "densifiers", "data", "avatar"),
    "avatar": UPPER,
    "safe_io": (*COMPONENTS, "avatar", *UPPER),
}


@pytest.mark.parametrize("package", sorted(NEVER))
def test_layers_below_do_not_import_their_neighbours_or_above(package):
    assert offending((package,), NEVER[package]) == []


def test_core_modules_import_only_the_core():
    packages = {p.name for p in ROOT.iterdir() if p.is_dir()} | {"cli", "__main__"}  # the command line is the top
    core = [m for m in imports() if m.count(".") == 1 and package_of(m) not in packages]
    assert [f"{m} imports {t}" for m in core for t in imports()[m] if package_of(t) in {*COMPONENTS, "avatar", *UPPER}] == []


def test_eval_export_and_viewer_do_not_import_the_engine():
    assert [line for line in offending(AVATAR_USERS, ("engine",)) if not line.endswith(ENGINE_SHARED)] == []


def test_the_shared_engine_modules_import_no_other_engine_module():
    shared = [t for m in ENGINE_SHARED for t in imports()[m] if package_of(t) == "engine"]
    assert [t for t in shared if t not in ENGINE_SHARED] == []


def test_no_two_modules_import_each_other():
    graph = imports()
    pairs = sorted({tuple(sorted((a, b))) for a, deps in graph.items() for b in deps if a in graph.get(b, ())})
    assert pairs == []


def cycles() -> list[list[str]]:
    """Strongly connected groups of more than one module (Tarjan's algorithm)."""
    graph, index, low, stack, on, out = imports(), {}, {}, [], set(), []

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


@pytest.mark.parametrize("package", COMPONENTS + ("avatar", "safe_io"))
def test_no_longer_import_cycles_within_a_component(package):
    inside = [c for c in cycles() if all(package_of(m) == package for m in c)]
    assert inside == []
