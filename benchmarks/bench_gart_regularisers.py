"""GART's regularisers and voxel lookup at its default deformer config: the previous autograd
formulas against the deformer's, term by term, forward + backward, on the same inputs in one
process.

The previous formulas are transcribed here (``values[idx].std(1)`` per attribute,
``diff().abs().mean()``, ``norm(dim=0).mean()`` and ``grid_sample`` of the three grids at
the means); rounds alternate old and new so that both see the same load.

    python benchmarks/bench_gart_regularisers.py [--gaussians 18000] [--reps 15] [--threads 0]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import avatarkit  # noqa: F401  (its OpenMP wait policy applies only if set before torch loads)
import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from builders import compose_group  # noqa: E402

from avatarkit.body_models import build as build_body  # noqa: E402
from avatarkit.body_models.files import write_smpl  # noqa: E402
from avatarkit.deformers import DEFORMERS  # noqa: E402
from avatarkit.deformers import skinning_weights as sw  # noqa: E402
from avatarkit.gaussians import GaussianSet  # noqa: E402


def old_tv(volume):
    return sum(volume.diff(dim=d).abs().mean() for d in (1, 2, 3)) / 3


def old_magnitude(volume):
    return volume.norm(dim=0).mean()


def old_knn_std(gs, k):
    x = gs["means"].detach().cpu().double().numpy()
    idx = torch.as_tensor(cKDTree(x).query(x, k=k)[1])
    return sum(0.001 * v[idx].std(1).mean() for v in attributes(gs))


def old_lookup(src, x):
    return sw.sample_volume(src.base, src.correction, src.extra, src.bounds.normalise(x))


def attributes(gs):
    return [gs["quats"], gs["scales"].exp(), torch.sigmoid(gs["opacities"]), gs["sh_dc"].flatten(1),
            gs["sh_rest"].flatten(1)]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gaussians", type=int, default=18000)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    body = build_body("smpl", model_path=str(write_smpl(Path(tempfile.mkdtemp()) / "SMPL_NEUTRAL.npz", fmt="npz")))
    deformer = DEFORMERS.build(compose_group("deformer", "gart", [f"deformer.init_count={args.gaussians}"]), body=body)
    deformer.prepare({"betas": torch.zeros(1, 10)})
    params, attrs = deformer.initial(None, sh_degree=1)
    g = torch.Generator().manual_seed(0)
    gs = GaussianSet({k: v + 0.01 * torch.randn(v.shape, generator=g) for k, v in params.items()}, attrs)
    src, cfg = deformer.weight_source, deformer.cfg
    with torch.no_grad():  # a non-zero correction, as after GART's step 1500
        src.correction.normal_(0, 0.01, generator=g)
    visible = torch.ones(len(gs), dtype=torch.bool)
    upstream = torch.randn(len(gs), src.correction.shape[0] + src.extra.shape[0], generator=g)
    cases = {  # name: (old, new)
        "voxel lookup at the means": (lambda: (old_lookup(src, gs["means"]) * upstream).sum(),
                                      lambda: (src(gs["means"]) * upstream).sum()),  # fmt: skip
        "voxel TV (correction)": (lambda: old_tv(src.correction), lambda: sw.total_variation(src.correction)),
        "latent TV": (lambda: old_tv(src.extra), lambda: sw.total_variation(src.extra)),
        "magnitude (correction)": (lambda: old_magnitude(src.correction), lambda: sw.magnitude(src.correction)),
        "latent magnitude": (lambda: old_magnitude(src.extra), lambda: sw.magnitude(src.extra)),
        "k-NN std, 5 terms (with the query)": (lambda: old_knn_std(gs, cfg.knn_std_k),
                                               lambda: sum(deformer._knn_std(gs).values())),  # fmt: skip
        "regularisers(), all terms": (
            lambda: old_all(deformer, gs, visible),
            lambda: sum(deformer.regularisers(gs, None, visible).values())),
    }
    with torch.no_grad():
        old, new = (fn().item() for fn in cases["regularisers(), all terms"])
        lookup = (old_lookup(src, gs["means"]) - src(gs["means"])).abs().max().item()
    print(f"sum of the terms: before {old:.9g}, after {new:.9g}; voxel lookup: largest difference {lookup:.2g}")
    times = {(name, which): [] for name in cases for which in (0, 1)}
    for _ in range(args.reps):
        for name, fns in cases.items():
            for which, fn in enumerate(fns):
                for p in [*gs.parameters(), *src.parameters()]:
                    p.grad = None
                t = time.perf_counter()
                fn().backward()
                times[name, which].append(time.perf_counter() - t)
    print(f"N = {len(gs)}, grid {tuple(src.correction.shape)} + {tuple(src.extra.shape)}, "
          f"{torch.get_num_threads()} threads, median of {args.reps}, forward + backward")  # fmt: skip
    print("| term | before (ms) | after (ms) | ratio |\n|---|---|---|---|")
    for name in cases:
        old, new = (1e3 * np.median(times[name, w]) for w in (0, 1))
        print(f"| {name} | {old:.1f} | {new:.1f} | {old / new:.2f}x |")


def old_all(deformer, gs, visible):
    src, wc = deformer.weight_source, deformer.weight_source.cfg
    total = wc.tv * old_tv(src.correction) + wc.magnitude * old_magnitude(src.correction)
    total = total + wc.latent_tv * old_tv(src.extra) + wc.latent_magnitude * old_magnitude(src.extra)
    total = total + old_knn_std(gs, deformer.cfg.knn_std_k)
    return total + deformer.cfg.small_scale * gs["scales"].exp().max(-1).values.pow(2).mean()


if __name__ == "__main__":
    main()
