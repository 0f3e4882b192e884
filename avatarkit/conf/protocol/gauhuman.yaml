# GauHuman (Hu & Liu, CVPR 2024), render.py on ZJU-MoCap: black background, render pixels
# outside the projected 3D box of the posed SMPL (grown by 5 cm) set to the background,
# float images clamped to 0..1 (no rounding), full image. PSNR per channel then averaged,
# the 3DGS SSIM, LPIPS-VGG on 0..1 inputs; tables show LPIPS* = LPIPS × 1000.
defaults:
  - /settings/protocol@_here_   # Protocol's defaults (avatarkit/eval/protocol.py): nerfbaselines'
  - _self_
name: gauhuman
mirrors: "GauHuman (Hu & Liu CVPR 2024), render.py: bound-mask fill, 3DGS SSIM, LPIPS-VGG (LPIPS* ×1000)"
background: [0.0, 0.0, 0.0]
quantize: false
fill_outside_box: true
psnr: channel_mean
ssim: 3dgs
lpips: {net: vgg, rescale: false, scale: 1000.0}
