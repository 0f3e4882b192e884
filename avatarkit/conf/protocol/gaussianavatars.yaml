# GaussianAvatars (Qian et al., CVPR 2024), train.py training_report: the metrics of every
# evaluation interval on the val (novel view) and test (self-reenactment) cameras. Float
# renders and ground truth clamped to 0..1 (no rounding), the dataset background (white
# with --white_background, as NeRSemble is trained), full image, PSNR per channel then
# averaged (3DGS psnr on [3, H, W]), the 3DGS SSIM and lpipsPyTorch's default LPIPS
# (AlexNet) on 0..1 inputs. The paper's numbers come from this code, not from the repo's
# metrics.py (LPIPS-VGG): the maintainer says so in GaussianAvatars issue #35.
defaults:
  - /settings/protocol@_here_   # Protocol's defaults (avatarkit/eval/protocol.py): nerfbaselines'
  - _self_
name: gaussianavatars
mirrors: "GaussianAvatars (Qian et al. CVPR 2024), train.py training_report: 3DGS PSNR/SSIM, LPIPS-AlexNet"
quantize: false
psnr: channel_mean
ssim: 3dgs
lpips: {rescale: false}
