"""``avatarkit eval run=DIR``: PSNR/SSIM on the novel-view (val) and novel-pose (test) splits."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig
from rich.console import Console
from rich.table import Table

from avatarkit.cli import reports_errors
from avatarkit.engine.avatar import find_run, load_run
from avatarkit.eval.evaluate import evaluate

SPLIT_NAMES = {"val": "novel view", "test": "novel pose", "train": "train"}


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="eval")
@reports_errors
def main(cfg: DictConfig) -> None:
    run_dir = find_run(cfg.run, cfg.outputs)
    results = evaluate(load_run(run_dir), run_dir, list(cfg.splits), cfg.max_frames, cfg.write_images)
    table = Table(title=f"{results['method']} on {results['subject']} (step {results['checkpoint_step']})")
    for col in ("split", "frames", "PSNR ↑", "SSIM ↑", "render FPS", "Gaussians"):
        table.add_column(col, justify="right")
    for split, r in results["splits"].items():
        table.add_row(SPLIT_NAMES.get(split, split), str(r["frames"]), f"{r['psnr']:.2f}", f"{r['ssim']:.4f}",
                      f"{r['render_fps']:.1f}", str(results["num_gaussians"]))  # fmt: skip
    Console().print(table)
    print(f"results: {run_dir / 'results.json'}")
