"""Forward and forward+backward time of avatarkit's SMPL and FLAME against smplx.

Both load the same generated model file (Anny-derived where ``anny`` is installed) and
run in the same process on the same inputs. Writes the table into the ``## Body models``
section of ``docs/benchmarks.md``.

    python benchmarks/bench_body_models.py [--repeats 30] [--no-write]
"""

from __future__ import annotations

import argparse
import pickle
import platform
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avatarkit.body_models import build  # noqa: E402
from avatarkit.body_models.files import default_model_file, write_flame, write_smpl  # noqa: E402
from avatarkit.body_models.model_file import load_model_file  # noqa: E402

DOC = ROOT / "docs" / "benchmarks.md"
COMMAND = "python benchmarks/bench_body_models.py"
FACE_IDS = {k: 0 for k in ("nose", "reye", "leye", "rear", "lear")}
SIZES = {
    "smpl": {"betas": 10, "global_orient": 3, "body_pose": 69, "transl": 3},
    "flame": {"betas": 300, "expression": 100, "global_orient": 3, "neck_pose": 3, "jaw_pose": 3,
              "leye_pose": 3, "reye_pose": 3, "transl": 3},
}  # fmt: skip


def smplx_model(kind: str, path: Path, folder: Path):
    """smplx's model of the same file (chumpy-free copy, as smplx unpickles it)."""
    import smplx

    data = load_model_file(path, 24 if kind == "smpl" else 5)
    extras = dict(vertex_ids=FACE_IDS, use_hands=False, use_feet_keypoints=False)
    if kind == "smpl":
        return smplx.SMPL(model_path=str(folder), data_struct=smplx.utils.Struct(**data), num_betas=10, **extras)
    with open(folder / "FLAME_NEUTRAL.pkl", "wb") as f:
        pickle.dump(data, f)
    with open(folder / "flame_static_embedding.pkl", "wb") as f:
        pickle.dump({"lmk_face_idx": np.arange(51), "lmk_b_coords": np.full((51, 3), 1 / 3)}, f)
    return smplx.FLAME(model_path=str(folder), num_betas=300, num_expression_coeffs=100, **extras)


def calls(model, kind: str, batch: int):
    """The forward and the forward+backward call of ``model`` on fixed random inputs."""
    g = torch.Generator().manual_seed(0)
    inputs = {k: (0.3 * torch.randn(batch, n, generator=g)).requires_grad_() for k, n in SIZES[kind].items()}

    def forward():
        with torch.no_grad():
            model(**inputs)

    def backward():
        out = model(**inputs)
        torch.autograd.grad(out.vertices.sum(), list(inputs.values()))

    return forward, backward


def fastest(fns, repeats: int) -> list[float]:
    """Fastest wall time of each function in milliseconds, calling them in turn.

    Interleaving makes every function see the same background load, and the minimum
    (not the median) drops what other processes add.
    """
    for fn in fns:
        for _ in range(3):
            fn()
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            start = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - start)
    return [1e3 * b for b in best]


def model_files(tmp: Path) -> list[tuple[str, str, Path]]:
    """(kind, file label, path): the default files and procedural ones with pose correctives."""
    default = "Anny-derived" if "anny" in default_model_file("smpl").name else "procedural"
    files = [(kind, default, default_model_file(kind)) for kind in ("smpl", "flame")]
    if default != "procedural":  # Anny files have no pose correctives; these do
        files += [("smpl", "procedural", write_smpl(tmp / "smpl.npz", fmt="npz")),
                  ("flame", "procedural", write_flame(tmp / "flame.npz", fmt="npz"))]  # fmt: skip
    return files


def run(repeats: int) -> list[tuple[str, str, int, int, float, float, float, float]]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind, label, path in model_files(Path(tmp)):
            ours = build(kind, model_path=str(path))
            folder = Path(tmp) / f"smplx-{kind}-{label}"
            folder.mkdir()
            ref = smplx_model(kind, path, folder)
            for batch in (1, 64):
                (fwd, bwd), (ref_fwd, ref_bwd) = calls(ours, kind, batch), calls(ref, kind, batch)
                f_ours, f_ref, b_ours, b_ref = fastest([fwd, ref_fwd, bwd, ref_bwd], repeats)
                rows.append((kind, label, ours.num_vertices, batch, f_ours, f_ref, b_ours, b_ref))
                print(f"{kind} ({label}, V={ours.num_vertices}) B={batch}: forward {f_ours:.2f} ms vs smplx "
                      f"{f_ref:.2f} ms, fwd+bwd {b_ours:.2f} ms vs {b_ref:.2f} ms", flush=True)  # fmt: skip
    return rows


def section(rows, repeats: int) -> str:
    lines = [
        "## Body models",
        "",
        f"`{COMMAND}` — avatarkit's `smpl`/`flame` against smplx 0.1.28, both loading the same "
        "generated model file, float32, "
        f"{platform.processor() or platform.machine()} CPU, "
        f"{torch.get_num_threads()} torch threads, torch {torch.__version__}. Fastest of {repeats} "
        "interleaved calls in milliseconds; "
        "ratio = smplx time / avatarkit time (above 1: avatarkit is faster). Backward is "
        "`autograd.grad` of the vertex sum with respect to every input. Anny-derived files have "
        "no pose correctives, which avatarkit skips; the procedural files have them. Both "
        "models run in the same process, their calls interleaved, so compare ratios within one "
        "run: on a busy machine single rows move by tens of percent between runs.",
        "",
        "| model | file | vertices | batch | forward (ms) | smplx (ms) | ratio | fwd+bwd (ms) | smplx (ms) | ratio |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for kind, label, V, B, fo, fr, bo, br in rows:
        lines.append(f"| {kind} | {label} | {V} | {B} | {fo:.2f} | {fr:.2f} | {fr / fo:.2f} | {bo:.2f} | {br:.2f} | {br / bo:.2f} |")
    return "\n".join(lines) + "\n"


def write_section(text: str) -> None:
    """Replaces (or appends) this benchmark's section, leaving the rest of the file alone."""
    doc = DOC.read_text() if DOC.exists() else "# Benchmarks\n"
    pattern = re.compile(r"^## Body models\n.*?(?=^## |\Z)", re.S | re.M)
    doc = pattern.sub(lambda _: text + "\n", doc) if pattern.search(doc) else doc.rstrip("\n") + "\n\n" + text
    DOC.parent.mkdir(parents=True, exist_ok=True)
    DOC.write_text(doc)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = parser.parse_args()
    rows = run(args.repeats)
    if not args.no_write:
        write_section(section(rows, args.repeats))
        print(f"wrote the '## Body models' section of {DOC}")


if __name__ == "__main__":
    main()
