# avatarkit eval run=DIR (or run=last): renders held-out splits, writes results.json.
run: last
outputs: outputs
splits: [val, test]
max_frames: 0          # 0: every frame of each split
write_images: true
defaults:
  - _self_
  - override hydra/job_logging: disabled

hydra:
  run:
    dir: .
  output_subdir: null
