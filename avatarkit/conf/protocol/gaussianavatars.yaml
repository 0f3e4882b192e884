# GaussianAvatars (Qian et al., CVPR 2024), metrics.py in the 3DGS lineage: renders and
# ground truth saved as PNG (uint8) on the dataset background (white for NeRSemble), full
# image, PSNR of one MSE over the [1, 3, H, W] batch, the 3DGS SSIM (Gaussian σ=1.5, zero
# padding, whole-image mean) and LPIPS-VGG on 0..1 inputs (lpipsPyTorch, no rescale).
name: gaussianavatars
mirrors: "GaussianAvatars (Qian et al. CVPR 2024), metrics.py: 3DGS SSIM, LPIPS-VGG"
background: dataset
quantize: true
region: full
extra_regions: []
bbox_inclusive: true
fill_outside_box: false
box_margin: 0.05
psnr: image
ssim: 3dgs
lpips: {net: vgg, rescale: false, scale: 1.0}
tto: {enabled: false, splits: [test], steps: 300, lr: 3.0e-3, decay_every: 70, decay_factor: 0.5,
      optimizer: sgd, params: [global_orient, body_pose, transl]}
