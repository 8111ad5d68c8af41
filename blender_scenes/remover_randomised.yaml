# Training pairs for the learned marker remover (`make remover`, docs/removal.md): randomised rooms (random
# patterns and colours on every surface, coloured lamps), three boxes of the shipped objects as targets,
# 16 samples without a denoiser (render noise the twins share) and larger markers (9 mm), 5-10 random
# ones per target. Units: mm and degrees.
name: remover_randomised
scenes: 3
objects:
  targets:
    - {object: sugarbox, count: 1}
    - {object: puddingbox, count: 1}
    - {object: woodblock, count: 1}
  distractors:
    count: [3, 6]
    library: [teabox, can, mug]
    primitives: [box, sphere, cylinder, cone, torus, capsule]
    size_mm: [30, 150]
room:
  size_mm: [3000, 3000, 2500]
  style: randomised
physics:
  drop_region_mm: [350, 350]
  drop_height_mm: [100, 500]
  max_time_s: 8.0
cameras:
  views_per_scene: 5
  distance_mm: [400, 900]
  elevation_deg: [15, 80]
  inplane_deg: [-30, 30]
  lookat_jitter_mm: 60
  min_visib_fract: 0.3
  max_tries: 50
render:
  resolution: [640, 480]
  intrinsics: {fx: 610.0, fy: 610.0, cx: 322.5, cy: 237.0}
  samples: 16
  adaptive_threshold: 0
  denoiser: none
  max_bounces: 2
  light_tree: false
  seed: 300
markers:
  fixed: true
  random_count: [5, 10]
  radius_mm: 9.0
output:
  rgb_format: png
  depth_scale: 0.1
