# Training data for a real BOP dataset (LM, LM-O, YCB-V, T-LESS, ...): its own objects and camera, in the
# spirit of the BOP challenge's PBR training sets. Give the dataset with
#   datagen render blender_scenes/bop_pbr.yaml --out OUT --bop-dataset DIR    (or objects.bop_dataset: DIR)
# DIR holds models/ (obj_XXXXXX.ply: vertex colours or a UV texture, ASCII or binary, with or without
# normals), models/models_info.json (its symmetries reach the estimator) and camera.json (fx != fy, any
# principal point; the resolution is the camera's). Every object of the dataset is a target in every scene
# and an occluder of the others; primitive distractors in the realistic PBR families crowd the floor among
# them, as a cluttered desk does; cameras sit on a shell around the pile, and the images are rendered clean
# (OIDN). For YCB-V's 21 objects, set objects.targets_per_scene (e.g. [8, 15]). Units: mm and degrees.
name: bop_pbr
scenes: 50
objects:
  distractors:
    count: [6, 14]
    primitives: [box, sphere, cylinder, cone, torus, capsule]
    size_mm: [20, 160]
    families: [plastic, metal, wood, paper, fabric, concrete]
room:
  size_mm: [3000, 3000, 2500]
  style: realistic
physics:
  drop_region_mm: [400, 400]
  drop_height_mm: [100, 600]
  max_time_s: 8.0
cameras:
  views_per_scene: 25
  distance_mm: [400, 1100]
  elevation_deg: [10, 80]
  inplane_deg: [-30, 30]
  lookat_jitter_mm: 80
  min_visib_fract: 0.1
  max_tries: 100
render:
  samples: 8
  adaptive_threshold: 0
  denoiser: oidn
  denoise_prefilter: fast
  max_bounces: 2
  light_tree: false
  seed: 5
markers:
  fixed: true
  random_count: [1, 5]
  radius_mm: 6.0
output:
  rgb_format: png
  depth_scale: 0.1
