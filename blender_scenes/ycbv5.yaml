# The paper's five YCB-V objects (here the YCB-V-like shipped ones): 3,200 scenes x 25 views = 80,000
# images at 640x480. To use the real YCB-V models, set objects.models_dir to a BOP ycbv models folder
# and name the targets by obj_id (1: master chef can, 2: sugar box... see its models_info.json).
name: ycbv5
scenes: 3200
objects:
  targets:
    - {object: can, count: 1}
    - {object: sugarbox, count: 1}
    - {object: puddingbox, count: 1}
    - {object: mug, count: 1}
    - {object: woodblock, count: 1}
  distractors:
    count: [3, 8]
    size_mm: [30, 150]
physics:
  drop_region_mm: [450, 450]
  drop_height_mm: [100, 700]
  max_time_s: 8.0
cameras:
  views_per_scene: 25
  distance_mm: [450, 1000]
  elevation_deg: [15, 80]
  inplane_deg: [-30, 30]
  min_visib_fract: 0.3
render:
  resolution: [640, 480]
  intrinsics: {fx: 610.0, fy: 610.0, cx: 322.5, cy: 237.0}
  samples: 64
  adaptive_threshold: 0.02
  denoiser: oidn
  max_bounces: 4
  seed: 2
markers:
  fixed: true
  random_count: [1, 5]
  radius_mm: 6.0
