# Training pairs for the learned marker remover's default model (`make remover` renders this beside
# default.yaml). The tea box among distractors as in default.yaml, with two changes that teach the
# remover more per render: the OIDN denoiser with its accurate prefilter (`make remover` renders
# default.yaml without one, so the model sees both noisy and denoised images) and 3-8 random markers per
# view. Units: mm and degrees.
name: remover
scenes: 4
objects:
  targets:
    - {object: teabox, count: 1}
  distractors:
    count: [4, 7]
    library: [can, sugarbox, puddingbox, mug, woodblock]
    primitives: [box, sphere, cylinder, cone, torus, capsule]
    size_mm: [30, 120]
room:
  size_mm: [3000, 3000, 2500]
physics:
  drop_region_mm: [300, 300]
  drop_height_mm: [100, 500]
  max_time_s: 8.0
cameras:
  views_per_scene: 5
  distance_mm: [350, 800]
  elevation_deg: [20, 75]
  inplane_deg: [-20, 20]
  lookat_jitter_mm: 40
  min_visib_fract: 0.3
  max_tries: 50
render:
  resolution: [640, 480]
  intrinsics: {fx: 610.0, fy: 610.0, cx: 322.5, cy: 237.0}
  samples: 8
  adaptive_threshold: 0
  denoiser: oidn
  denoise_prefilter: accurate  # as the shipped model's training pairs were rendered
  max_bounces: 2
  light_tree: false
  seed: 200
markers:
  fixed: true
  random_count: [3, 8]
  radius_mm: 6.0
output:
  rgb_format: png
  depth_scale: 0.1
