# TUM RGB-D (single agent per sequence, 640x480, depth / 5000): the authors' TUM values.
# Real sensor: hybrid odometry, more tracking iterations, stronger opacity pruning.
name: tum
dataset:
  kind: tum
tracking:
  iterations: 200
  w_color: 0.6
  lr_rotation: 0.002
  lr_translation: 0.01
  odometry_method: hybrid
  filter_outlier_depth: false
  mask_invalid_depth: true
mapping:
  iterations: 100
  new_submap_iterations: 100
  new_submap_points: 100000
  new_submap_gradient_points: 50000
  prune_opacity: 0.5
