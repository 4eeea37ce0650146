# A tiny preset for smoke runs and CI: the synthetic data settings with very small images, grids and channels,
# so that a few training steps take seconds on a CPU. Not for accuracy.
# (Presets resolve one `base:` level only, and synthetic.yaml already has one, so this one restates the
# synthetic data settings on top of vod.yaml.)
base: vod.yaml
name: tiny
data:
  image_size: [96, 64]
  label_field2: track_id
model:
  radar:
    pillar_size: [0.8, 0.8]          # F_L 64 x 64, F_G 32 x 32
    max_points_per_pillar: 8
    pfn_channels: [16]
  camera:
    backbone: small_cnn
    small_cnn_channels: [8, 8, 16]
    neck_channels: 16
    channels: 8
    depth_bins: [1.0, 52.0, 3.0]
    downsample: 8
    depth_hint_channels: [4, 8, 8]
  bev:
    local_channels: 16
    layer_nums: [1, 1, 1]
    layer_strides: [2, 2, 2]
    num_filters: [16, 16, 16]
    upsample_strides: [1, 2, 4]
    num_upsample_filters: [8, 8, 8]
  stage2:
    num_frames: 3
    crop_expansion: 1
    attention_heads: 1
    sampling_points: 2
    mstr_heads: 1
    radar_encoder:
      pfn_channels: [8]
training:
  batch_size: 2
  epochs: 2
  stage2_epochs: 1
  lr: 0.003
  log_every: 1
  eval_batch_size: 4
