# Training pairs for the learned marker remover's default model, one of the five renders `make remover`
# trains on (docs/removal.md, "Building the default model"): default.yaml's realistic rooms, lamps and
# HDRI skies with two targets among the other shipped objects and primitives, denoised by OIDN with the
# fast prefilter (the images `make render` makes) and 3-8 random markers per target. Units: mm and degrees.
name: remover
scenes: 3
objects:
  targets:
    - {object: teabox, count: 1}
    - {object: mug, count: 1}
  distractors:
    count: [4, 7]
    library: [can, sugarbox, puddingbox, woodblock]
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
  denoise_prefilter: fast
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
