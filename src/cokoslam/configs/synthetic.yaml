# The CPU default (`coko demo`, `coko synth` data, 320x240 frames): every frame processed, as in
# the paper, mapped at 320x240 (the paper: Replica at 1200x680), with an optimisation budget a
# 2-core laptop can run (DESIGN §9). What still differs from the reference (replica_multiagent) and why:
# - tracking: Levenberg-Marquardt on the pose (up to 6 steps, each a native pass over every 4th row and column,
#   rasterizer/pose_gn.py) from Open3D odometry with at most 100/60/30 instead of 500/500/500
#   iterations per scale, instead of 60 Adam steps: a robust (Huber) version of the same loss at a
#   quarter of the previous default's tracking time (BENCHMARKS.md, "The agent at the paper's
#   protocol"); 20/10/5 odometry iterations lost agent 1 of a stride-3 run (ATE 12.4 cm vs 1.0);
# - mapping: 15 instead of 50 iterations per keyframe and 150 instead of 1000 for a new submap,
#   each step rendering the current keyframe and 1 random other instead of all of the submap's
#   keyframes; seeding 16000 + 1600 pixels of a new submap's first keyframe instead of 60000 + 5000:
#   21 % of a 320x240 image where the reference seeds 7.4 % of Replica's 1200x680 (measured,
#   benchmarks/bm_agent.py, 120 frames: the reference's fraction, 5650 + 470, sends 48.5k instead
#   of 61.9k Gaussians for 0.9 dB less keyframe PSNR, 31.95 vs 32.86 dB, so the denser seeding stays).
#   On one core a mapping step at 320x240 costs ~50-70 ms, so the reference's budget would run at
#   ~0.1 frames/s;
# - compaction: once per finished submap, 250 steps of one random keyframe each (the reference: 300
#   steps over all keyframes). At about the same time, 1 view a step gave +0.5 dB at the keyframes
#   over 150 steps of 2 views (benchmarks/bm_agent.py; BENCHMARKS.md "Compaction's finalize
#   steps"); 250 is the curve's knee (200: -0.7 dB, 300: +0.07 dB).
# Measured: benchmarks/bm_agent.py (BENCHMARKS.md).
name: synthetic
dataset:
  kind: replica_multiagent
  resize: [320, 240]
tracking:
  iterations: 0
  # For runs that add Adam steps (tracking.iterations > 0): 5x / 2.5x the reference step sizes,
  # tuned for 30 steps at 160x120 (the previous default).
  lr_rotation: 0.001
  lr_translation: 0.005
  gn_iterations: 6
  gn_pixel_step: 4
  odometry_iterations: [100, 60, 30]
  # Each scale stops when its update is below 1e-5 m and rad (gn_min_step's threshold), and the
  # previous frame's pyramid is reused: 1.4-2.5x faster odometry (1.6-2.1x on the demo scene) with
  # Open3D's errors to 0.01 mm. The curve (benchmarks/bm_odometry.py): 1e-4 as good and faster,
  # 1e-3 lost a frame pair of every-3rd-frame motion by 66 mm, so two decades of margin (BENCHMARKS.md).
  odometry_min_step: 1.0e-5
mapping:
  iterations: 15
  new_submap_iterations: 150
  new_submap_points: 16000
  new_submap_gradient_points: 1600
  keyframes_per_iteration: 2
compaction:
  finalize_iterations: 250
  finalize_keyframes_per_iteration: 1
registration:
  # The metric registration parameters x8 (measured at 160x120 mapping, ~4.5 m median depth:
  # 4 -> fitness too low, no loop; 1 -> no loop and 806 s of RANSAC; 8 -> agent 1 within
  # 2.65 cm / 0.44 deg, benchmarks/bm_server.py). Kept at 320x240: the voxel and FPFH radii are
  # sizes in the scene (16 cm and 0.8 m), and the clouds are voxel-downsampled first.
  scene_scale: 8
  # No FPFH + RANSAC fallback where the keypoint matches give too few inliers: such a pair is
  # rejected. On these scenes the fallback never gave an accepted loop (0 of 34 over 7 demo runs)
  # and took a third of the registration time beside the agents; replayed with it off, the same
  # loops are accepted at the same poses (benchmarks/bm_server.py; BENCHMARKS.md "The FPFH
  # fallback"). icl.yaml turns it back on: real data was not measured.
  fpfh_fallback: false
  # At most 50 point-to-plane ICP iterations a stage instead of 500. On two demo stores the same
  # loops, poses and merge at 500, 100 and 50 (at 30 a loop moved 0.002 cm, at 20 one 0.35 cm);
  # what ran on was the loops from a wrong keypoint pose, rejected by the colour check at any cap.
  # The server's registration on the demo store: 69 -> 48-49 s with the kept cloud levels,
  # 74-79 s before both (benchmarks/bm_server.py --registration-only; BENCHMARKS.md "The server's
  # registration").
  icp_iterations: 50
merge:
  # A CPU budget for the refinement (the reference runs 3000 steps on a GPU), with larger steps, and
  # opacities refined too, so Gaussians that one submap fitted and another's views contradict can
  # fade. Measured with benchmarks/bm_server.py on a demo store (2 agents, 7 submaps, 160x120):
  # merged PSNR 32.71 dB (300 steps, opacities fixed), 33.35 (300, opacity lr 0.05), 34.10 (600,
  # 0.05); the agents' own submaps 35.74 dB.
  refine_iterations: 600
  # At least 7 passes over the keyframe views, the two-agent demo's 600 / 89: with 3 and 4 agents
  # (181 and 242 views) 600 steps are 3.3 and 2.5 passes, and the merged map ended 1.2-1.6 dB below
  # the submaps; log-scales refined too (lr chosen once, near the mapper's 0.006, not swept).
  # Measured on the same submaps (benchmarks/bm_server.py, BENCHMARKS.md "A merge that keeps the
  # submaps' quality"): 3 agents 1.22 -> 0.81 dB below, 4 agents 1.62 -> 1.00 dB below.
  refine_min_passes: 7
  refine_lr_scales: 0.005
  refine_lr_means: 3.2e-4
  refine_lr_colors: 0.01
  refine_lr_opacities: 0.05
