# The default scene for a GPU: `default.yaml` rendered clean (128 samples, OpenImageDenoise with albedo
# and normal guides, influence twins denoised after compositing). `datagen render blender_scenes/gpu.yaml --out DIR`.
# Units: mm and degrees. Every field is documented in datagen/recipe.py; unset fields take its defaults.
name: gpu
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
  samples: 128
  adaptive_threshold: 0
  denoiser: oidn
  denoise_prefilter: accurate  # the guides denoised too: on a GPU the two more OIDN passes cost little
  max_bounces: 4
  device: auto
  light_tree: false
  seed: 0
markers:
  fixed: true
  random_count: [1, 5]
  radius_mm: 6.0
output:
  rgb_format: png
  depth_scale: 0.1
