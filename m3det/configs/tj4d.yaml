# The paper's TJ4DRadSet setting (M3Detection §IV-B).
name: tj4d
data:
  dataset: tj4d
  classes: [Car, Pedestrian, Cyclist, Truck]
  point_cloud_range: [0.0, -39.68, -4.0, 69.12, 39.68, 2.0]
  point_features: [x, y, z, v_r, range, power, alpha, beta]
  used_features: [x, y, z, v_r, power]
  feature_mean: {v_r: -8.0, power: 10.0}
  feature_std: {v_r: 8.0, power: 6.0}
  frame_period_s: 0.1
  image_size: [640, 480]
  camera_hfov_deg: 60.0
  label_field2: moving
model:
  detector: camera_radar
  radar:
    pillar_size: [0.16, 0.16]        # F_L 432 x 496, F_G 216 x 248
    max_points_per_pillar: 16
    pfn_channels: [64]
  camera:
    enabled: true
    backbone: resnet
    resnet_depth: 50
    channels: 80
    depth_bins: [1.0, 70.0, 0.5]
    downsample: 8
  bev:
    local_channels: 128
  head:
    anchors:
      - {name: Car, size: [4.56, 1.84, 1.7], rotations: [0.0, 1.5707963], bottom_z: -1.78, matched_iou: 0.6, unmatched_iou: 0.45}
      - {name: Pedestrian, size: [0.8, 0.6, 1.69], rotations: [0.0, 1.5707963], bottom_z: -0.6, matched_iou: 0.5, unmatched_iou: 0.35}
      - {name: Cyclist, size: [1.77, 0.78, 1.6], rotations: [0.0, 1.5707963], bottom_z: -0.6, matched_iou: 0.5, unmatched_iou: 0.35}
      - {name: Truck, size: [10.76, 2.66, 3.47], rotations: [0.0, 1.5707963], bottom_z: -1.78, matched_iou: 0.6, unmatched_iou: 0.45}
  stage2:
    num_frames: 5
    radar_encoder:                   # F_r^g: velocity and power (TJ4DRadSet's RCS-like channel)
      features: [x, y, z, v_r, power]
tracking:
  world_frame: radar_ego_motion
training:
  lr: 0.0002
  stage2_epochs: 18
  val_split: test                    # TJ4DRadSet ships ImageSets/{train,test,trainval,all}.txt and no val.txt
evaluation:
  protocol: tj4d
  distance_bins: [0.0, 25.0, 50.0, 70.0]
  tj4d_max_range: 70.0
cache:
  full_maps: false
  dtype: float16
