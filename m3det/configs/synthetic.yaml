# The embedded default: synthetic sequences in the VoD layout (`m3det synth`), sized to train in minutes
# on 2 CPU cores. Same range, classes and anchors as vod.yaml; coarser pillars and small channels.
base: vod.yaml
name: synthetic
data:
  image_size: [320, 200]
  label_field2: track_id
model:
  radar:
    pillar_size: [0.32, 0.32]        # F_L 160 x 160, F_G 80 x 80
    max_points_per_pillar: 8
    pfn_channels: [32]
  camera:
    backbone: small_cnn
    small_cnn_channels: [16, 32, 64]
    neck_channels: 64
    channels: 32
    depth_bins: [1.0, 52.0, 1.0]
    downsample: 8
    depth_hint_channels: [8, 16, 32]
  bev:
    local_channels: 32
    layer_nums: [1, 2, 2]
    layer_strides: [2, 2, 2]
    num_filters: [32, 64, 64]
    upsample_strides: [1, 2, 4]
    num_upsample_filters: [32, 32, 32]
  head:
    tracker_score_threshold: 0.1     # the tracker reads stage 1's own output set (BENCHMARKS, "Stage 2 vs stage 1",
                                     # session 7: at least as accurate as 0.05 here; the step's NMS skips ~450 boxes
                                     # a frame and the tracker ~120 detections)
  stage2:
    fusion_scope: tracks             # the configuration that beats the controls on this data (BENCHMARKS)
    num_frames: 5
    crop_expansion: 2
    attention_heads: 2
    sampling_points: 4
    mstr_heads: 2
    radar_encoder:
      pfn_channels: [16]
tracking:                            # with fusion_scope tracks: the measured configuration (BENCHMARKS)
  birth_score_threshold: 0.1         # every output detection may start a track: most objects stage 1 misses
                                     # were seen only below 0.3 in the frames before (BENCHMARKS, session 3)
  max_age: 4                         # a coasting track reaches stage 2 for 4 missed frames (the bank's n - 1)
  continuation:                      # coasting tracks' predictions join the output (BENCHMARKS, session 14:
    enabled: true                    # stage 2 33.98 -> 34.84 over 5 seeds; stage 1 + tracker 30.41 -> 32.21)
training:
  batch_size: 4
  epochs: 12
  stage2_epochs: 6
  lr: 0.002
cache:
  full_maps: true                    # dense F_G is 96 x 80 x 80 (1.2 MB a frame in fp16): stored
  camera_dropout: 0.3                # 30 % of the stage-2 training frames with a black image: real stage-1 misses
                                     # to learn from (BENCHMARKS, "Stage 2 vs stage 1", session 8: camera + radar
                                     # 33.92 -> 34.77); validation is unaffected; no effect on radar only
