"""The mutation check's list matches the current source, and its driver mutates and restores
a private copy without touching the tree it copied; no test suite is run here."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import mutation_check as mc  # noqa: E402


@pytest.fixture(scope="module")
def mutations():
    return mc.load_mutations()


def test_every_snippet_occurs_once_and_every_test_file_exists(mutations):
    assert mc.problems(mutations) == []


def test_the_list_covers_every_room_with_several_kinds(mutations):
    by_room = {}
    for m in mutations:
        assert m.room in mc.ROOMS, m.id
        assert m.module.startswith(f"avatarkit/{m.room}/"), m.id
        assert all(t.startswith("tests/") for t in m.tests), m.id
        by_room.setdefault(m.room, []).append(m)
    assert set(by_room) == set(mc.ROOMS)
    for room, ms in by_room.items():
        assert len(ms) >= 6, room
        assert len({m.kind for m in ms}) >= 3, room


def test_problems_names_a_missing_snippet_a_repeated_one_and_a_missing_test(tmp_path):
    (tmp_path / "avatarkit" / "engine").mkdir(parents=True)
    (tmp_path / "avatarkit" / "engine" / "m.py").write_text("a = 1\nb = 1\n")
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "test_m.py").write_text("")
    ok = mc.Mutation("ok", "avatarkit/engine/m.py", "a = 1", "a = 2", "d", ("tests/test_m.py::test_x",))
    twice = mc.Mutation("twice", "avatarkit/engine/m.py", " = 1", " = 2", "d", ("tests/test_m.py",))
    gone = mc.Mutation("gone", "avatarkit/engine/m.py", "c = 1", "c = 2", "d", ("tests/test_other.py",))
    found = mc.problems([ok, twice, gone], tmp_path)
    assert len(found) == 3
    assert found[0].startswith("twice: the snippet occurs 2 times")
    assert found[1].startswith("gone: the snippet occurs 0 times")
    assert found[2] == "gone: test file tests/test_other.py does not exist"


def test_load_refuses_duplicate_ids_and_no_op_mutations(tmp_path):
    entry = {"id": "a", "module": "m.py", "find": "x", "replace": "y", "description": "d", "tests": ["t.py"]}
    path = tmp_path / "m.json"
    path.write_text(f'{{"mutations": [{_json(entry)}, {_json(entry)}]}}')
    with pytest.raises(ValueError, match="listed twice"):
        mc.load_mutations(path)
    path.write_text(f'{{"mutations": [{_json({**entry, "replace": "x"})}]}}')
    with pytest.raises(ValueError, match="by itself"):
        mc.load_mutations(path)


def _json(obj) -> str:
    import json

    return json.dumps(obj)


def test_apply_then_restore_gives_back_the_bytes_and_the_mtime(tmp_path):
    module = tmp_path / "avatarkit" / "engine" / "tiny.py"
    module.parent.mkdir(parents=True)
    module.write_text("def f(x):\n    return x + 1\n")
    os.utime(module, ns=(1_000_000_000, 1_000_000_000))
    cache = module.parent / "__pycache__"
    cache.mkdir()
    (cache / "tiny.cpython-311.pyc").write_bytes(b"stale")
    before = module.read_bytes()
    m = mc.Mutation("tiny", "avatarkit/engine/tiny.py", "x + 1", "x - 1", "d", ("tests/x.py",))
    with mc.Applied(tmp_path, m) as path:
        assert path.read_text() == "def f(x):\n    return x - 1\n"
        assert not list(cache.glob("*.pyc"))  # no bytecode of the original survives
        (cache / "tiny.cpython-311.pyc").write_bytes(b"mutant")
    assert module.read_bytes() == before
    assert module.stat().st_mtime_ns == 1_000_000_000
    assert not list(cache.glob("*.pyc"))  # nor of the mutant


def test_restore_happens_when_the_run_fails(tmp_path):
    module = tmp_path / "avatarkit" / "eval" / "tiny.py"
    module.parent.mkdir(parents=True)
    module.write_text("K = 0.03\n")
    m = mc.Mutation("tiny", "avatarkit/eval/tiny.py", "0.03", "0.3", "d", ("tests/x.py",))
    with pytest.raises(RuntimeError):
        with mc.Applied(tmp_path, m):
            raise RuntimeError("the run broke")
    assert module.read_text() == "K = 0.03\n"


def test_a_snippet_that_is_not_unique_in_the_copy_is_refused(tmp_path):
    module = tmp_path / "avatarkit" / "eval" / "tiny.py"
    module.parent.mkdir(parents=True)
    module.write_text("a = 1\nb = 1\n")
    with pytest.raises(ValueError, match="occurs 2 times"):
        with mc.Applied(tmp_path, mc.Mutation("t", "avatarkit/eval/tiny.py", " = 1", " = 2", "d", ("t",))):
            pass
    assert module.read_text() == "a = 1\nb = 1\n"


def test_the_copy_must_lie_outside_the_source_and_be_ours_to_replace(tmp_path):
    src = tmp_path / "src"
    (src / "avatarkit").mkdir(parents=True)
    (src / "avatarkit" / "__init__.py").write_text("")
    (src / ".git").mkdir()
    (src / ".git" / "HEAD").write_text("ref")
    with pytest.raises(SystemExit, match="outside the source tree"):
        mc.make_tree(src / "copy", src)
    tree = mc.make_tree(tmp_path / "copy", src)
    assert (tree / "avatarkit" / "__init__.py").is_file()
    assert not (tree / ".git").exists()
    assert (tree / f"{mc.GUARD_MODULE}.py").is_file()
    mc.make_tree(tmp_path / "copy", src)  # a copy it made is replaced
    other = tmp_path / "other"
    other.mkdir()
    with pytest.raises(SystemExit, match="not a copy this script made"):
        mc.make_tree(other, src)


def test_kernel_modules_and_their_imported_constants_get_a_fresh_jit_cache():
    kernel = mc.Mutation("k", "avatarkit/engine/ssim_kernel.py", "x", "y", "d", ("t",))
    constant = mc.Mutation("c", "avatarkit/rasterizers/projection.py", "MAX_EXTENT = 3.33", "MAX_EXTENT = 3.0", "d", ("t",))
    use = mc.Mutation("u", "avatarkit/rasterizers/projection.py", "FOV_MARGIN * 0.5", "FOV_MARGIN * 0.6", "d", ("t",))
    plain = mc.Mutation("p", "avatarkit/engine/losses.py", "x", "y", "d", ("t",))
    assert mc.needs_fresh_numba(ROOT, kernel) and mc.needs_fresh_numba(ROOT, constant)
    assert not mc.needs_fresh_numba(ROOT, use) and not mc.needs_fresh_numba(ROOT, plain)


def test_pytest_statuses_and_the_table(mutations):
    assert [mc.judge(c) for c in (0, 1, 2, 3, 4, 5, None)] == [
        "survived", "killed", "killed", "killed", "error", "error", "timeout"]  # fmt: skip
    a, b, c = mutations[0], mutations[1], mutations[2]
    outcomes = [mc.Outcome(a, "killed", 1.0), mc.Outcome(b, "timeout", 2.0), mc.Outcome(c, "survived", 3.0, "why")]
    table = mc.markdown(outcomes, [a.room], 60.0)
    assert f"| {a.room} | 3 | 2 | 1 | 1 | 0 | 67 % |" in table
    assert f"- `{c.id}` ({c.module}): {c.description} (why)" in table


def test_arguments(mutations):
    args = mc.parse(["--rooms", "engine", "eval", "--jobs", "2"])
    assert args.rooms == ["engine", "eval"] and args.jobs == 2 and args.timeout == 300.0
    assert {m.room for m in mc.select(mutations, ["eval"], [])} == {"eval"}
    assert [m.id for m in mc.select(mutations, ["eval"], [mutations[0].id])] == [mutations[0].id]
    with pytest.raises(SystemExit):
        mc.select(mutations, ["eval"], ["no-such-mutation"])
    for bad in (["--jobs", "0"], ["--rooms", "viewer"], ["--timeout", "0"]):
        with pytest.raises(SystemExit):
            mc.parse(bad)


def test_list_prints_every_selected_mutation(mutations, capsys):
    assert mc.main(["--list", "--rooms", "engine"]) == 0
    out = capsys.readouterr().out
    assert all(m.id in out for m in mutations if m.room == "engine")
    assert not any(m.id in out for m in mutations if m.room != "engine")
