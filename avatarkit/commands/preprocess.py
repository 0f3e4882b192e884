"""``avatarkit preprocess input=DIR out=DIR``: raw footage to avatarkit's ``colmap`` layout."""

from __future__ import annotations

import dataclasses

import hydra
from omegaconf import DictConfig, OmegaConf

from avatarkit.cli import reports_errors
from avatarkit.errors import AvatarkitError


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="preprocess")
@reports_errors
def main(cfg: DictConfig) -> None:
    from avatarkit.preprocess import PreprocessSettings, preprocess

    plain = OmegaConf.to_container(cfg, resolve=True)
    known = {f.name for f in dataclasses.fields(PreprocessSettings)}
    unknown = sorted(set(plain) - known)
    if unknown:
        raise AvatarkitError(f"unknown key(s) {unknown}; accepted: {sorted(known)}")
    out = preprocess(PreprocessSettings(**plain))
    print(f"capture in {out}; add smpl_params.npz (docs/data.md, 'colmap') and train with "
          f"avatarkit train data=colmap data.root={out}")
