# GauHuman's densifier (Hu & Liu, CVPR 2024); conf/method/gauhuman.yaml composes it.
# Its values are kl's defaults: grad_threshold 2e-4, prune_opacity 0.005, kl_split 0.4,
# kl_merge 0.1, max_body_distance 0.05, no screen-size pruning.
defaults:
  - kl
  - _self_
