# ICL-NUIM living room (Open3D .log trajectory, 640x480, depth in mm). Synthetic, clean depth:
# the CPU default's tracking (Gauss-Newton on the pose, every frame) with frames downscaled 4x to
# 160x120 and the mapping budget the CPU default had at that size (30 iterations a keyframe over 3
# views, 300 for a new submap, 4000 + 400 seeds, 300 compaction steps), and the registration scaled
# for ICL's ~2.5 m depths instead of ~4.5 m.
# Two agents from the one recording (each at its own origin, DESIGN §7):
#   coko run icl --dataset ../shared/data/icl_livingroom1_micro --set dataset.split_agents=2
inherit_from: synthetic.yaml
name: icl
dataset:
  kind: icl
  resize: [160, 120]
mapping:
  iterations: 30
  new_submap_iterations: 300
  new_submap_points: 4000
  new_submap_gradient_points: 400
  keyframes_per_iteration: 3
compaction:
  finalize_iterations: 300
tracking:
  # For Adam steps (tracking.iterations > 0): the reference step sizes, not the CPU default's 5x /
  # 2.5x larger ones: measured on the 211 frames with 30 Adam steps (`coko run icl --dataset
  # ../shared/data/icl_livingroom1_micro --agents-only`), ATE 2.31 cm with these, 4.23 cm with the
  # synthetic config's (drift after frame 90).
  lr_rotation: 0.0002
  lr_translation: 0.002
registration:
  scene_scale: 4
  # The paper's FPFH + RANSAC where the keypoints give too few inliers (the synthetic default drops
  # it, measured on its own scenes only).
  fpfh_fallback: true
  # 500 ICP iterations a stage, the schema's: the synthetic default's 50 was measured on its own scenes only.
  icp_iterations: 500
