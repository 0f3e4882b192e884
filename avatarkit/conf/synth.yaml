# avatarkit synth kind=head|body out=DIR: writes a synthetic subject (nersemble layout);
# layout=peoplesnapshot|zjumocap|colmap|capture out=DIR writes a body in that layout.
kind: null             # head | body; null: head for layout=nersemble, body for the others
layout: nersemble      # nersemble | peoplesnapshot | zjumocap | colmap | capture (the last four: bodies)
out: null              # null: into the cache folder the `synth` data format reads
seed: 0
resolution: 128
n_cameras: null
n_frames: null
variant: default       # default (Anny-derived model where installed) | procedural
defaults:
  - _self_
  - override hydra/job_logging: disabled
hydra:
  run:
    dir: .
  output_subdir: null
