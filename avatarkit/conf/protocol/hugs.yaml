# HUGS (Kocabas et al., CVPR 2024), gs_trainer.validate: black background, float images (no
# rounding), metrics on the full image and on the crop to the mask's bounding box
# (img[:, ymin:ymax, xmin:xmax], last row and column excluded). PSNR per channel then
# averaged (3DGS psnr on [3, H, W]), the 3DGS SSIM, LPIPS-AlexNet on 0..1 inputs.
name: hugs
mirrors: "HUGS (Kocabas et al. CVPR 2024), hugs/trainer/gs_trainer.py validate: full image and human bbox crop"
background: [0.0, 0.0, 0.0]
quantize: false
region: full
extra_regions: [bbox]
bbox_inclusive: false
fill_outside_box: false
box_margin: 0.05
psnr: channel_mean
ssim: 3dgs
lpips: {net: alex, rescale: false, scale: 1.0}
tto: {enabled: false, splits: [test], steps: 300, lr: 3.0e-3, decay_every: 70, decay_factor: 0.5,
      optimizer: sgd, params: [global_orient, body_pose, transl]}
