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
  # Clean as a photograph (docs/render.md, "Clean by default"): 8 samples denoised by OIDN with its
  # guides as rendered (fast prefilter) measure a wavelet noise sigma of 0.7-0.8 (LM-O's real photographs
  # 0.7-1.5) and 42-43 dB against a 128-sample render, where 16 samples without a denoiser measured 4.3 and
  # 33.7 dB; the accurate prefilter adds ~1 dB for 5x the denoising time on 2 cores (31.5 s a view against
  # 5.9). `make render` took 9 min 19 s on 2 cores (27.0 s per view; 16 samples without the denoiser
  # 10 min 23 s, 30.7 s per view, the same hour). blender_scenes/gpu.yaml is the recipe for a GPU.
  samples: 8
  adaptive_threshold: 0
  denoiser: oidn
  denoise_prefilter: fast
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
