# ICL-NUIM living room (Open3D .log trajectory, 640x480, depth in mm). Synthetic, clean depth:
# the CPU default's settings apply (frames downscaled 4x to 160x120, reduced iterations and seeds,
# DESIGN §9), with the registration scaled for ICL's ~2.5 m depths instead of ~4.5 m.
# Two agents from the one recording (each at its own origin, DESIGN §7):
#   coko run icl --dataset ../shared/data/icl_livingroom1_micro --set dataset.split_agents=2
inherit_from: synthetic.yaml
name: icl
dataset:
  kind: icl
  resize: [160, 120]
tracking:
  # The reference step sizes, not the CPU default's 5x / 2.5x larger ones: measured on the 211
  # frames (`coko run icl --dataset ../shared/data/icl_livingroom1_micro --agents-only`), ATE
  # 2.31 cm with these, 4.23 cm with the synthetic config's (drift after frame 90).
  lr_rotation: 0.0002
  lr_translation: 0.002
registration:
  scene_scale: 4
