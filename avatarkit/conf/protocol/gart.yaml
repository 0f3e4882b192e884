# GART (Lei et al., CVPR 2024) on PeopleSnapshot, the InstantAvatar protocol
# (test_utils/test_func.py, eval_utils_instant_avatar.py): white background, renders saved
# as PNG and re-read (uint8), full image, torchmetrics PSNR / SSIM (Gaussian σ=1.5 on the
# valid region, equal to scikit-image's) / LPIPS-AlexNet on 0..1 inputs (normalize=False),
# with test-time pose refinement on the test split (solver.py testtime_pose_optimization:
# SGD, lr 3e-3, 300 steps, ×0.5 every 70 as tg_fitting_eval passes it). Results without
# refinement are reported too (split `test`); refined ones as `test_tto`.
defaults:
  - /settings/protocol@_here_   # Protocol's defaults (avatarkit/eval/protocol.py): nerfbaselines'
  - _self_
name: gart
mirrors: "GART (Lei et al. CVPR 2024), PeopleSnapshot: test_utils + solver.py test-time pose optimisation"
background: [1.0, 1.0, 1.0]
lpips: {rescale: false}
tto: {enabled: true}
