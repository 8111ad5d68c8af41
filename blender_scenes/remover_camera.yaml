# Training pairs for the learned marker remover (`make remover`, docs/removal.md): realistic rooms, every
# scene under an HDRI sky, seen through the realistic colour camera (metered exposure, white-balance
# error, shot and read noise, shake, JPEG), 16 samples denoised by OIDN, small markers (4 mm) that are
# seen in reflections and bounced light too (markers.indirect). Units: mm and degrees.
name: remover_camera
scenes: 3
objects:
  targets:
    - {object: can, count: 1}
    - {object: teabox, count: 1}
    - {object: mug, count: 1}
  distractors:
    count: [4, 8]
    library: [sugarbox, puddingbox, woodblock]
    primitives: [box, sphere, cylinder, cone, torus, capsule]
    size_mm: [20, 140]
    families: [plastic, metal, wood, paper, fabric, concrete, printed]
room:
  size_mm: [3000, 3000, 2500]
lights:
  hdri_prob: 1.0
physics:
  drop_region_mm: [300, 300]
  drop_height_mm: [100, 500]
  max_time_s: 8.0
cameras:
  views_per_scene: 5
  distance_mm: [350, 800]
  elevation_deg: [15, 75]
  inplane_deg: [-30, 30]
  lookat_jitter_mm: 40
  min_visib_fract: 0.3
  max_tries: 50
render:
  resolution: [640, 480]
  intrinsics: {fx: 610.0, fy: 610.0, cx: 322.5, cy: 237.0}
  samples: 16
  adaptive_threshold: 0
  denoiser: oidn
  denoise_prefilter: fast
  max_bounces: 3
  light_tree: false
  seed: 400
markers:
  fixed: true
  random_count: [1, 5]
  radius_mm: 4.0
  indirect: true
sensor:
  rgb:
    model: realistic
    jpeg_quality: [80, 95]
output:
  rgb_format: png
  depth_scale: 0.1
