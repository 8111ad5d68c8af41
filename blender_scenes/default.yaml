# Default recipe for `make render`: the tea box among distractors, 4 scenes x 5 views at 640x480.
# Units: mm and degrees. Every field is documented in datagen/recipe.py; unset fields take its defaults.
name: default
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
  pattern_scale: [2, 30]
  roughness: [0.3, 1.0]
lights:
  ceiling_strength: [0.5, 2.0]
  point_strength_w: [30, 150]
  point_height_mm: [800, 2000]
physics:
  drop_region_mm: [300, 300]
  drop_height_mm: [100, 500]
  max_time_s: 8.0
cameras:
  views_per_scene: 5
  distance_mm: [400, 800]
  elevation_deg: [20, 75]
  inplane_deg: [-20, 20]
  lookat_jitter_mm: 40
  min_visib_fract: 0.3
  max_tries: 50
render:
  resolution: [640, 480]
  intrinsics: {fx: 610.0, fy: 610.0, cx: 322.5, cy: 237.0}
  # 16 samples and 2 bounces keep `make render` near 10 minutes on 2 CPU cores with the realistic room
  # (measured from a fresh clone: 24 samples took 14.1 min to render, 42.3 s per view; at 16 samples
  # the 20 views render in 5.9 min, 17.6 s per view, the influence twins costing 1.25x one render);
  # blender_scenes/gpu.yaml is the clean recipe for a GPU.
  samples: 16
  adaptive_threshold: 0
  denoiser: none
  max_bounces: 2
  light_tree: false
  seed: 0
markers:
  fixed: true
  random_count: [1, 5]
  radius_mm: 6.0
output:
  rgb_format: png
  depth_scale: 0.1
