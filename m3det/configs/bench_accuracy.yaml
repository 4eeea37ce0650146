# `m3det bench accuracy`: the long accuracy benchmark (hours on a CPU; run it in the background, not in CI).
# VoD layout: on each synthetic world of `worlds`, each stage-1 detector, then the stage-2 controls table of
# configs/ablations.yaml (stage 1, (a) stage 1 trained on, (b) n = 1, (c) shuffled history, stage 2) over `seeds`
# seeds, mean +- std; then each row's gain over its world's stage 1, pooled over worlds x seeds. TJ4D layout: stage 1
# and stage 2 on synthetic TJ4DRadSet-layout data, scored with the TJ4D protocol (the paper's Table III layout).
seeds: 5
# both layouts' stage-2 recipe (docs/BENCHMARKS.md "Stage 2 vs stage 1"): the synthetic preset's own values, restated
# so that the benchmark keeps its recipe if the preset changes, and so that the TJ4D part runs it too (tj4d.yaml
# keeps the library defaults, not tuned on TJ4D data); applied before each layout's `overrides`
stage2_recipe:
  - training.stage2_epochs=6         # stage 2 and control (a): the preset's 6 epochs
  - tracking.birth_score_threshold=0.1
  - tracking.max_age=4               # a coasting track reaches stage 2 for 4 missed frames (the bank's n - 1)
  - tracking.continuation.enabled=true
  - model.stage2.fusion_scope=tracks
  - model.head.tracker_score_threshold=0.1
  - cache.camera_dropout=0.3         # 30 % black stage-2 training images
  - cache.full_maps=true             # stage 2 trains without a stage-1 forward per sample
vod:
  preset: synthetic
  synth: {clips: 12, frames: 80}     # each world's data (`m3det synth`'s config, its seed aside)
  # two synthetic worlds (`m3det synth --seed W`), each with its own data, stage 1 and stage 2: a world validates on
  # 3 clips, and on another world's clips the same checkpoints gained 0.7 (camera + radar) and 2.4 (radar only) mAP
  # less (docs/BENCHMARKS.md, session 16), so the gains are pooled over worlds x seeds and the control verdicts
  # averaged over the worlds, each judged within its world; world 0 is the one-world benchmark of sessions 2-16
  # (same folders)
  worlds: [0, 1]
  # a third world that no run trains on: every checkpoint of both worlds is also scored on its 8 held-out clips
  # (640 frames, against a world's own 3), which no setting was chosen on either (0.5-2 min a checkpoint, 1 thread)
  test: {seed: 100, synth: {clips: 9, val_fraction: 0.9}}
  detectors: [camera_radar, radar_only]
  overrides:
    - training.num_threads=1
    - training.epochs=12               # stage 1: the preset's 12 epochs, as the tables' stage-1 checkpoints (those were
    - training.val_every=6             #   validated at 4, 8, 12; best at 12); its best.pt builds the cache
tj4d:
  preset: tj4d
  # TJ4DRadSet's protocol has no pixel-height filter, so the small 640 x 400 PNG suffices (PNGs decode in full)
  synth: {clips: 12, frames: 80, layout: tj4d, image_width: 640, image_height: 400}
  worlds: [0]                        # one world: its Table III layout is a figure for scale, not a target
  overrides:                         # the synthetic preset's small model on TJ4D's range, classes and anchors
    - training.num_threads=1
    - data.image_size=[320, 200]
    - model.radar.pillar_size=[0.32, 0.32]
    - model.radar.max_points_per_pillar=8
    - model.radar.pfn_channels=[32]
    - model.camera.backbone=small_cnn
    - model.camera.small_cnn_channels=[16, 32, 64]
    - model.camera.neck_channels=64
    - model.camera.channels=32
    - model.camera.depth_bins=[1.0, 72.0, 1.0]
    - model.camera.depth_hint_channels=[8, 16, 32]
    - model.bev.local_channels=32
    - model.bev.layer_nums=[1, 2, 2]
    - model.bev.num_filters=[32, 64, 64]
    - model.bev.num_upsample_filters=[32, 32, 32]
    - model.stage2.crop_expansion=2
    - model.stage2.attention_heads=2
    - model.stage2.mstr_heads=2
    - model.stage2.radar_encoder.pfn_channels=[16]
    - training.batch_size=4
    - training.epochs=12
    - training.lr=0.002
