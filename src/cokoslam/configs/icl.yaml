# ICL-NUIM living room (Open3D .log trajectory, 640x480, depth in mm). Synthetic, clean depth, so
# the Replica reference values apply. Scaled for a CPU: frames are downscaled 4x to 160x120 and the
# mapping iterations and seed counts reduced in proportion to the pixel count (DESIGN §9).
name: icl
dataset:
  kind: icl
  resize: [160, 120]
tracking:
  iterations: 30
mapping:
  iterations: 30
  new_submap_iterations: 300
  new_submap_points: 4000
  new_submap_gradient_points: 400
