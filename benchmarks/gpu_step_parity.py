"""One training step's loss on CUDA against the CPU's, for the gsplat and the torch backends.

    python benchmarks/gpu_step_parity.py [--methods gaussianavatars gart] [--seed 0] [--out FILE.md]

For each method, builds the ``Trainer`` of its ``debug=tiny`` run three times with the same
seed: ``device=cpu rasterizer=torch`` (the reference), ``device=cuda rasterizer=torch`` and
``device=cuda rasterizer=gsplat``; runs one ``train_step()`` on each and prints (and with
``--out`` writes) a Markdown table of the three losses and their relative differences
from the reference. The trainer builds its Gaussians on the CPU and samples frames with a
CPU generator on every device, so the three steps see the same Gaussians and the same frame.

Tolerance: |Δ| / |loss| ≤ 1e-3. The torch backend on CUDA runs the same operations as on
the CPU, so only the order of float32 sums differs (about 1e-6 relative). gsplat is
another implementation: it clamps alpha at 0.999 where the torch backend clamps at 0.99
(3DGS), and it composites each pixel front to back in one CUDA thread, summing in
another order than the torch backend's tensor reductions, so its images differ from the
torch backend's by up to about 1e-4 where Gaussians are nearly opaque
(``tests/rasterizers/test_rasterizer_gsplat.py`` holds them to 1e-4 on scenes below both
clamps). A loss averaged over the image keeps that well under 1e-3 relative; a wrong device
path (a camera, a background or a parameter that is not what the CPU had) moves it by more.

Exit status: 0 within the tolerance, 1 over it or when a variant fails, 2 when PyTorch
sees no CUDA device.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import avatarkit  # noqa: E402,F401  (before torch: its OpenMP settings apply)
import torch  # noqa: E402

#: (device, rasterizer) of each variant; the first is the reference.
VARIANTS = (("cpu", "torch"), ("cuda", "torch"), ("cuda", "gsplat"))
TOLERANCE = 1e-3


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=["gaussianavatars", "gart"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="also write the table here")
    return parser.parse_args(argv)


def step_loss(method: str, device: str, rasterizer: str, seed: int) -> tuple[float, int]:
    """The loss of the first training step of ``method``'s tiny run, and its Gaussian count."""
    from builders import compose_run

    from avatarkit.engine.trainer import Trainer

    cfg = compose_run([f"method={method}", "debug=tiny", f"device={device}", f"rasterizer={rasterizer}",
                       f"seed={seed}", "train.preview_every=0"])  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp))
        count = len(trainer.avatar.gaussians)
        return trainer.train_step()["loss"], count


def compare(methods: list[str], seed: int) -> tuple[list[str], bool]:
    """The table's rows (one per method and variant) and whether every variant is within tolerance."""
    rows, ok = [], True
    for method in methods:
        reference = None
        for device, rasterizer in VARIANTS:
            name = f"{device}, {rasterizer}"
            try:
                loss, count = step_loss(method, device, rasterizer, seed)
            except Exception as exc:  # a check reports every variant it could run, then fails
                ok = False
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0].replace("|", "\\|")
                rows.append(f"| {method} | {name} | – | failed: {first} | – |")
                continue
            if (device, rasterizer) == VARIANTS[0]:
                reference = loss
                rows.append(f"| {method} | {name} | {count} | {loss:.7g} | reference |")
                continue
            if reference is None:
                rows.append(f"| {method} | {name} | {count} | {loss:.7g} | – (no reference) |")
                continue
            rel = abs(loss - reference) / max(abs(reference), 1e-12)
            ok &= rel <= TOLERANCE
            rows.append(f"| {method} | {name} | {count} | {loss:.7g} | {rel:.1e}{'' if rel <= TOLERANCE else ' (over)'} |")
    return rows, ok


def table(rows: list[str], seed: int, ok: bool) -> str:
    head = [
        f"One training step's loss (`python benchmarks/gpu_step_parity.py`, `debug=tiny`, seed {seed}), "
        f"{torch.cuda.get_device_name()}, torch {torch.__version__}; tolerance |Δ|/|loss| ≤ {TOLERANCE:g}: "
        f"{'within' if ok else 'NOT within'}.",
        "",
        "| method | device, rasterizer | Gaussians | loss | \\|Δ\\| / \\|loss\\| vs cpu, torch |",
        "|---|---|---|---|---|",
    ]
    return "\n".join(head + rows) + "\n"


def cuda_visible() -> bool:
    """Whether PyTorch sees a CUDA device, without the warning a CUDA build prints when it sees no driver."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.cuda.is_available()


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    if not cuda_visible():
        print(f"gpu_step_parity: no CUDA device is visible to PyTorch (torch {torch.__version__}); "
              "it compares a CUDA step with the CPU's", file=sys.stderr)  # fmt: skip
        return 2
    rows, ok = compare(args.methods, args.seed)
    text = table(rows, args.seed, ok)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
