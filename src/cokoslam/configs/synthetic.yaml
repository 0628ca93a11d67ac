# The CPU default (`coko demo`, `coko synth` data, 320x240 frames): reduced resolution and iterations
# so a whole multi-agent run takes minutes on a 2-core laptop (DESIGN §9). Relative to the reference
# (replica_multiagent): frames are mapped at 160x120 (1/2 of the generated size in each axis),
# tracking uses 30 instead of 60 iterations with 5x / 2.5x larger rotation / translation steps
# (fewer iterations at a lower resolution need larger steps to converge from the same error),
# mapping 30 instead of 50 iterations per keyframe and 300 instead of 1000 for a new submap, and
# seeding uses 4000 + 400 pixels instead of 60000 + 5000.
name: synthetic
dataset:
  kind: replica_multiagent
  resize: [160, 120]
tracking:
  iterations: 30
  lr_rotation: 0.001
  lr_translation: 0.005
mapping:
  iterations: 30
  new_submap_iterations: 300
  new_submap_points: 4000
  new_submap_gradient_points: 400
