"""``avatarkit synth kind=head|body [layout=...] out=DIR``: write a synthetic subject to disk."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from avatarkit.cli import refuse_added_keys, reports_errors
from avatarkit.data.synth import synth_main


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="synth")
@reports_errors
def main(cfg: DictConfig) -> None:
    refuse_added_keys(cfg, "synth")
    synth_main(cfg.kind, cfg.out, cfg.seed, cfg.resolution, cfg.n_cameras, cfg.n_frames, cfg.variant, cfg.layout)
