# nerfbaselines' default protocol (nerfbaselines/evaluation.py, metrics.py): the default of
# `avatarkit eval`, the one to compare methods with. Both images on the dataset background,
# rounded to sRGB uint8, then per-image PSNR (one MSE), SSIM (dm_pix: Gaussian σ=1.5 on the
# valid region, equal to scikit-image's) and LPIPS-AlexNet on inputs mapped to [-1, 1].
defaults:
  - /settings/protocol@_here_   # Protocol's defaults (avatarkit/eval/protocol.py): nerfbaselines'
  - _self_
