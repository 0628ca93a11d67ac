# AriaMultiagent (3 agents, 512x512): the authors' Aria values (DESIGN §4, reference-code-facts §11).
name: aria_multiagent
dataset:
  kind: aria_multiagent
tracking:
  iterations: 200
  w_color: 0.6
  lr_rotation: 0.002
  lr_translation: 0.01
  filter_outlier_depth: false
  mask_invalid_depth: true
mapping:
  iterations: 100
  new_submap_points: 100000
  new_submap_gradient_points: 50000
keyframing:
  new_submap_every: 20     # baseline (every_n) mode only
registration:
  min_fitness: 0.30
