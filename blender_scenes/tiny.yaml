# Tiny recipe for the test suite: 80x60, few samples, two scenes of two views.
name: tiny
scenes: 2
objects:
  targets:
    - {object: teabox, count: 1}
    - {object: can, count: 1}
  distractors:
    count: [1, 2]
    size_mm: [30, 80]
cameras:
  views_per_scene: 2
  distance_mm: [450, 700]
  elevation_deg: [30, 70]
  min_visib_fract: 0.3
render:
  resolution: [80, 60]
  intrinsics: {fx: 75.0, fy: 75.0, cx: 40.3, cy: 29.1}
  samples: 4
  adaptive_threshold: 0
  max_bounces: 2
  seed: 7
physics:
  max_time_s: 8.0
