# The paper's View-of-Delft setting (M3Detection §IV-B; PointPillars anchors as in PP-Radar / HGSFusion).
name: vod
data:
  dataset: vod
  radar_folder: radar
  classes: [Car, Pedestrian, Cyclist]
  point_cloud_range: [0.0, -25.6, -3.0, 51.2, 25.6, 2.0]
  point_features: [x, y, z, rcs, v_r, v_r_compensated, time]
  used_features: [x, y, z, rcs, v_r_compensated, time]
  # PP-Radar.md normalisation hints; x, y, z and time are not normalised.
  feature_mean: {rcs: -13.0, v_r: -3.0, v_r_compensated: -0.1}
  feature_std: {rcs: 14.0, v_r: 8.0, v_r_compensated: 6.0}
  frame_period_s: 0.1
  image_size: [800, 502]
  camera_hfov_deg: 64.0
  label_field2: moving
model:
  detector: camera_radar
  radar:
    pillar_size: [0.16, 0.16]        # F_L 320 x 320, F_G 160 x 160
    max_points_per_pillar: 16
    pfn_channels: [64]
  camera:
    enabled: true
    backbone: resnet
    resnet_depth: 50
    pretrained: null                 # a local torchvision-format ResNet file, e.g. resnet50-0676ba61.pth
    neck_channels: 256
    channels: 80
    depth_bins: [1.0, 60.0, 0.5]     # D = 118 (BEVFusion's dbound)
    downsample: 8
    radar_depth_hint: true
    depth_hint_channels: [8, 32, 64]
  bev:
    local_channels: 128
    layer_nums: [3, 5, 5]
    layer_strides: [2, 2, 2]
    num_filters: [64, 128, 256]
    upsample_strides: [1, 2, 4]
    num_upsample_filters: [128, 128, 128]
  head:
    anchors:
      - {name: Car, size: [3.9, 1.6, 1.56], rotations: [0.0, 1.5707963], bottom_z: -1.78, matched_iou: 0.6, unmatched_iou: 0.45}
      - {name: Pedestrian, size: [0.8, 0.6, 1.73], rotations: [0.0, 1.5707963], bottom_z: -0.6, matched_iou: 0.5, unmatched_iou: 0.35}
      - {name: Cyclist, size: [1.76, 0.6, 1.73], rotations: [0.0, 1.5707963], bottom_z: -0.6, matched_iou: 0.5, unmatched_iou: 0.35}
    num_dir_bins: 2
    dir_offset: 0.78539
    focal_alpha: 0.25
    focal_gamma: 2.0
    smooth_l1_beta: 0.1111111111111111
    loss_weights: {loc: 2.0, cls: 1.0, dir: 0.2}
    score_threshold: 0.1
    tracker_score_threshold: 0.05
    nms_threshold: 0.01
    nms_pre_max: 4096
    nms_post_max: 500
  stage2:
    num_frames: 5
    global_channels: null            # C_g = F_G's channels (384)
    use_goa: true
    use_lga: true
    use_mstr: true
    multi_hypothesis: true
    position_embedding: true
    radar_guidance: true
    crop_expansion: 3                # K: LGA reads a 6 x 6 window of F_L
    deformable_attention: true
    attention_heads: 4
    sampling_points: 4
    mstr_heads: 4
    footprint_reprojection: true
    fusion_identity_init: true
    fusion_scope: map                # map: CBR over all of F_G; tracks: only near the reprojected tracks
    radar_encoder:                   # F_r^g: velocity and RCS channels
      features: [x, y, z, rcs, v_r_compensated]
      pfn_channels: [32]
      max_points_per_pillar: 32
      context_kernel: 3
tracking:
  giou_thr_low: -0.5
  giou_thr_high: 0.0
  max_candidates: 5
  max_age: 2
  birth_score_threshold: 0.3         # births from confident detections only; the low ones still match tracks
  world_frame: pose
training:
  batch_size: 4
  epochs: 80
  stage2_epochs: 18
  lr: 0.0002
  weight_decay: 0.01
  schedule: onecycle
  grad_clip: 10.0
evaluation:
  protocol: vod
  distance_bins: [0.0, 25.0, 50.0]
cache:                               # m3det cache: the stage-2 training cache
  full_maps: false                   # dense F_G would be 384 x 160 x 160 (about 19.7 MB a frame in fp16);
  dtype: float16                     # the frozen stage 1 recomputes it during stage-2 training instead
