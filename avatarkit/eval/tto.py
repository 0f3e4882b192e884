"""Test-time pose refinement: a frame's body parameters fitted to its image, the avatar fixed."""

from __future__ import annotations

import torch
from torch import Tensor

from avatarkit.data.base import Frame
from avatarkit.avatar.run import LoadedRun
from avatarkit.engine.losses import LossConfig, photometric
from avatarkit.errors import AvatarkitError
from avatarkit.eval.protocol import TTOSettings


def refine_pose(run: LoadedRun, frame: Frame, params: dict[str, Tensor], gt: Tensor, background: Tensor,
                settings: TTOSettings, image_scale: float = 1.0) -> tuple[dict[str, Tensor], list[float]]:  # fmt: skip
    """Optimises ``settings.params`` of ``params`` so the render of ``frame`` matches ``gt``.

    The loss is the run's own photometric training loss (its L1 and D-SSIM weights), the
    schedule a step decay: ``lr × decay_factor^⌊step / decay_every⌋``.

    Args:
        run: the trained avatar; its parameters are not changed.
        frame: the test image's camera.
        params: batch-1 body parameters of the frame's timestep. {name: [1, k]}
        gt: the ground truth on ``background``. [H, W, 3]
        background: RGB the render is composited on. [3]
        settings: steps, learning rate, decay and which parameters move.
        image_scale: the render's size as a fraction of the frame's (``gt`` is at that size).

    Returns:
        The refined parameters (all of them, detached) and the loss at every step.
    """
    missing = [k for k in settings.params if k not in params]
    if missing:
        raise AvatarkitError(f"protocol.tto.params {missing}: not body parameters of this run; "
                             f"its parameters are {sorted(params)}; set protocol.tto.params=[...]")  # fmt: skip
    free = {k: params[k].detach().clone().requires_grad_(True) for k in settings.params}
    kind = torch.optim.SGD if settings.optimizer == "sgd" else torch.optim.Adam
    opt = kind(list(free.values()), lr=settings.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=settings.decay_every, gamma=settings.decay_factor)
    # The L1 and D-SSIM weights only: the mask-weighted and cropped variants need the frame's mask.
    loss_cfg = LossConfig(**{k: v for k, v in dict(run.cfg.get("loss", {})).items() if k in ("l1", "ssim")})
    run.avatar.requires_grad_(False)
    losses: list[float] = []
    for _ in range(settings.steps):
        opt.zero_grad(set_to_none=True)
        gs = run.avatar.pose({**params, **free})
        out = run.avatar.render(gs, frame, background, image_scale)
        terms = photometric(loss_cfg, out.rgb, gt)
        loss = sum(terms.values()) if terms else (out.rgb - gt).abs().mean()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    return {**params, **{k: v.detach() for k, v in free.items()}}, losses
