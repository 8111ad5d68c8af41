# Training pairs for the learned marker remover (`make remover`, docs/removal.md): the five YCB-V-like
# shipped objects as targets in lamp-lit realistic rooms (no HDRI), the paper's 12 mm markers, 2-6 random
# ones per target, 8 samples denoised by OIDN. Units: mm and degrees.
name: remover_large
scenes: 3
objects:
  targets:
    - {object: can, count: 1}
    - {object: sugarbox, count: 1}
    - {object: puddingbox, count: 1}
    - {object: mug, count: 1}
    - {object: woodblock, count: 1}
  distractors:
    count: [2, 6]
    library: [teabox]
    primitives: [box, sphere, cylinder, cone, torus, capsule]
    size_mm: [30, 150]
room:
  size_mm: [3000, 3000, 2500]
lights:
  hdri_prob: 0.0
physics:
  drop_region_mm: [450, 450]
  drop_height_mm: [100, 700]
  max_time_s: 8.0
cameras:
  views_per_scene: 5
  distance_mm: [450, 1000]
  elevation_deg: [15, 80]
  inplane_deg: [-30, 30]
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
  seed: 500
markers:
  fixed: true
  random_count: [2, 6]
  radius_mm: 12.0
output:
  rgb_format: png
  depth_scale: 0.1
