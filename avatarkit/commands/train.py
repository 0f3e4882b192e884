"""``avatarkit train``: compose a method from config groups and train it."""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from avatarkit.engine.trainer import Trainer


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="train")
def main(cfg: DictConfig) -> float:
    """Trains and returns the final training PSNR, the objective for Hydra sweepers."""
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(plain))
    stats = Trainer(plain, run_dir).fit()
    print(f"run: {run_dir}")
    return stats.get("psnr", float("nan"))
