# nerfbaselines' default protocol (nerfbaselines/evaluation.py, metrics.py): the default of
# `avatarkit eval`, the one to compare methods with. Both images on the dataset background,
# rounded to sRGB uint8, then per-image PSNR (one MSE), SSIM (dm_pix: Gaussian σ=1.5 on the
# valid region, equal to scikit-image's) and LPIPS-AlexNet on inputs mapped to [-1, 1].
name: nerfbaselines
mirrors: "nerfbaselines default protocol (evaluation.py DefaultEvaluationProtocol, metrics.py)"
background: dataset
quantize: true
region: full            # nerfbaselines multiplies by a dataset's evaluation masks: region=mask
extra_regions: []
bbox_inclusive: true
fill_outside_box: false
box_margin: 0.05
psnr: image
ssim: skimage
lpips: {net: alex, rescale: true, scale: 1.0}
tto: {enabled: false, splits: [test], steps: 300, lr: 3.0e-3, decay_every: 70, decay_factor: 0.5,
      optimizer: sgd, params: [global_orient, body_pose, transl]}
