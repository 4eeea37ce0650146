# `m3det demo` (and `make demo`): what the end-to-end run generates, trains and reports, sized to finish in about
# 15 minutes on 2 CPU cores. The detector settings are the `preset`; the lists below are `--set` overrides on it.
# `--seed S` replaces synth.seed and training.seed.
preset: synthetic
synth:                               # m3det synth knobs: 12 clips keep a dark, a normal and a shiny clip in val
  clips: 12
  frames: 40
workers: 2                           # processes generating clips (the data does not depend on it)
overrides:                           # both stages (the cache checks that data, model and tracking match)
  - training.num_threads=1           # one torch thread: on 2 shared cores more threads run slower
  - training.log_every=20
  - evaluation.distance_bins=[0, 15, 30, 60]
stage1:
  - training.epochs=6
  - training.val_every=6             # validate once, after the last epoch
stage2:
  - training.stage2_epochs=3
  - training.val_every=3
report:
  bev_frames: 3                      # BEV pictures of this many frames of the streamed clip
  image_frames: 2                    # camera overlays of this many frames
  trajectory_frames: 5               # trajectory polylines span this many frames (the memory bank's n)
speed:
  warmup: 5
  frames: 30
  threads: 1
