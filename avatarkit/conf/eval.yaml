# avatarkit eval run=DIR (or run=last): renders held-out splits, writes the results file.
# avatarkit eval runs='outputs/**' table=DIR: evaluates what is missing, then tabulates.
# protocol=<preset> picks how to measure (conf/protocol/: nerfbaselines, gaussianavatars,
# gart, hugs, gauhuman); docs/evaluation.md describes each.
defaults:
  - _self_
  - protocol: nerfbaselines
  - override hydra/job_logging: disabled

run: last
outputs: outputs
device: auto           # auto (CUDA when PyTorch sees one, else the CPU), cpu, cuda, cuda:N
runs: null             # glob(s) of folders holding runs ('outputs/**', 'outputs/multirun/<date>/*')
table: null            # with runs=: folder for table.{md,csv,json,tex} and plots (null: print only)
metrics: null          # with runs=: metrics to tabulate (null: psnr, ssim, lpips and region variants)
reuse: true            # with runs=: keep results matching the newest checkpoint and these settings
splits: [val, test]
max_frames: 0          # 0: every frame of each split
write_images: true
image_scale: null      # images at this fraction of the dataset's size; null: the run's train.image_scale
lpips:                 # weights are never downloaded; see docs/evaluation.md
  alex: null           # torchvision AlexNet state dict (alexnet-owt-7be5be79.pth); env AVATARKIT_LPIPS_ALEX
  vgg: null            # torchvision VGG16 state dict (vgg16-397923af.pth); env AVATARKIT_LPIPS_VGG
  heads: null          # folder with the lpips v0.1 heads {alex,vgg}.pth; default: the lpips package's

hydra:
  run:
    dir: .
  output_subdir: null
