"""What HUGS's triplane heads cost per step: one Adam step of their fit before training
(``Trimlp.prefit``) at HUGS's 110,210 Gaussians, split into the triplane sampling and the
four heads, against the peer that the per-Gaussian variant (``deformer=hugs_per_gaussian``)
pays: the triplane and the deformation head alone.

Run on the device given (``cpu`` or ``cuda``); printed as a Markdown table for
docs/methods.md (HUGS, "Where avatarkit differs"):

    python benchmarks/bench_trimlp_fit.py [--device cpu] [--count 110210] [--repeats 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

import avatarkit.conf  # noqa: F401  (stores the default nodes)
from avatarkit.body_models import build as build_body
from avatarkit.body_models.files import write_smpl
from avatarkit.deformers import DEFORMERS


def hugs_deformer(count: int, device: torch.device):
    """The preset ``deformer=hugs`` on a generated SMPL-layout body, prepared, with its positions."""
    with tempfile.TemporaryDirectory() as tmp:
        body = build_body("smpl", model_path=str(write_smpl(Path(tmp) / "SMPL_NEUTRAL.npz", fmt="npz")))
    with initialize_config_module("avatarkit.conf", version_base="1.3"):
        cfg = OmegaConf.to_container(compose(overrides=["+deformer=hugs", f"deformer.init_count={count}"]))["deformer"]
    d = DEFORMERS.build(cfg, body=body)
    d.prepare({"betas": torch.zeros(1, 10, device="cpu")})
    params, _ = d.initial(None, 0)
    return d.to(device), params["means"].to(device)


def seconds(fn, repeats: int, device: torch.device) -> float:
    """Mean wall time of ``fn`` after one warm-up call."""
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--count", type=int, default=110210)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    device = torch.device(args.device)
    d, x = hugs_deformer(args.count, device)
    x = torch.nn.Parameter(x)
    ws = d.weight_source

    def sampling():
        ws.features(x).sum().backward()

    f = ws.features(x).detach().requires_grad_(True)

    def deformation_head():
        ws.from_features(f).sum().backward()

    def all_heads():
        offset, rot6d, scale = d.geometry(f)
        opacity, sh = d.appearance(f)
        (offset.sum() + rot6d.sum() + scale.sum() + opacity.sum() + sh.sum() + ws.from_features(f).sum()).backward()

    times = {name: seconds(fn, args.repeats, device) for name, fn in
             (("triplane sampling", sampling), ("deformation head", deformation_head), ("all four heads", all_heads))}  # fmt: skip
    peer = times["triplane sampling"] + times["deformation head"]
    ours = times["triplane sampling"] + times["all four heads"]
    print(f"{len(x)} Gaussians on {device} ({torch.get_num_threads()} threads), forward + backward, s:\n")
    print("| part | s |\n|---|---|")
    for name, t in times.items():
        print(f"| {name} | {t:.3f} |")
    print(f"| per-Gaussian HUGS (sampling + deformation head), the peer | {peer:.3f} |")
    print(f"| triplane heads (sampling + all heads) | {ours:.3f} ({ours / peer:.2f}× the peer) |")
    print(f"\n7,000 fit steps ≈ {7000 * ours / 60:.0f} min")


if __name__ == "__main__":
    main()
