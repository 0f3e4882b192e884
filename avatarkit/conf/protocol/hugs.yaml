# HUGS (Kocabas et al., CVPR 2024), gs_trainer.validate: black background, float images (no
# rounding), metrics on the full image and on the crop to the mask's bounding box
# (img[:, ymin:ymax, xmin:xmax], last row and column excluded). PSNR per channel then
# averaged (3DGS psnr on [3, H, W]), the 3DGS SSIM, LPIPS-AlexNet on 0..1 inputs.
defaults:
  - /settings/protocol@_here_   # Protocol's defaults (avatarkit/eval/protocol.py): nerfbaselines'
  - _self_
name: hugs
mirrors: "HUGS (Kocabas et al. CVPR 2024), hugs/trainer/gs_trainer.py validate: full image and human bbox crop"
background: [0.0, 0.0, 0.0]
quantize: false
extra_regions: [bbox]
bbox_inclusive: false
psnr: channel_mean
ssim: 3dgs
lpips: {rescale: false}
