# The CPU default (`coko demo`, `coko synth` data, 320x240 frames): reduced resolution and iterations
# so a whole multi-agent run takes minutes on a 2-core laptop (DESIGN §9). Relative to the reference
# (replica_multiagent): frames are mapped at 160x120 (1/2 of the generated size in each axis),
# tracking uses 30 instead of 60 iterations with 5x / 2.5x larger rotation / translation steps
# (fewer iterations at a lower resolution need larger steps to converge from the same error),
# mapping 30 instead of 50 iterations per keyframe and 300 instead of 1000 for a new submap, each
# step renders the current keyframe and 2 random others instead of all of the submap's keyframes,
# and seeding uses 4000 + 400 pixels instead of 60000 + 5000.
# Measured with `OMP_NUM_THREADS=1 coko run synthetic --dataset out/demo_scene --set agents=[0]`
# (agent 0 of the `make demo` scene, 300 frames): ATE 0.84 cm, keyframe PSNR 33.3 dB,
# 0.89 frames/s on one core (all keyframes per step instead: 0.63 cm, 33.7 dB, 0.56 frames/s on two).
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
  keyframes_per_iteration: 3
registration:
  # At 160x120 and ~4.5 m median depth the point spacing is ~8x Replica's full-resolution one, so
  # the metric registration parameters are scaled by 8 (measured: 4 -> fitness too low, no loop;
  # 1 -> no loop and 806 s of RANSAC; 8 -> agent 1 within 2.65 cm / 0.44 deg, benchmarks/bm_server.py).
  scene_scale: 8
merge:
  # A CPU budget for the refinement (the reference runs 3000 steps on a GPU), with larger steps, and
  # opacities refined too, so Gaussians that one submap fitted and another's views contradict can
  # fade. Measured with benchmarks/bm_server.py on a demo store (2 agents, 7 submaps): merged PSNR
  # 32.71 dB (300 steps, opacities fixed), 33.35 (300, opacity lr 0.05), 34.10 (600, 0.05); the
  # agents' own submaps 35.74 dB.
  refine_iterations: 600
  refine_lr_means: 3.2e-4
  refine_lr_colors: 0.01
  refine_lr_opacities: 0.05
