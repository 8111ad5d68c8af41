# The paper's teabox set: 800 physics-settled scenes x 25 views = 20,000 images at 640x480.
# Paper scale: render on a GPU or a cluster (see docs/render.md, "Rendering at scale").
name: teabox
scenes: 800
objects:
  targets:
    - {object: teabox, count: 1}
  distractors:
    count: [5, 10]
    library: [can, sugarbox, puddingbox, mug, woodblock]
    size_mm: [30, 150]
physics:
  drop_region_mm: [400, 400]
  drop_height_mm: [100, 600]
  max_time_s: 8.0
cameras:
  views_per_scene: 25
  distance_mm: [350, 900]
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
  seed: 1
markers:
  fixed: true
  random_count: [1, 5]
  radius_mm: 6.0
