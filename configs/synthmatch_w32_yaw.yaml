# The upright-heading fine-tune of the width-32 default (issue 19, beyond the paper):
# configs/synthmatch_yaw.yaml (each cloud of a pair turned by any heading about the camera's vertical
# (y) axis plus 15 deg of axis-angle jitter, Adam at 1e-4) at width 32, fine-tuned from the shipped
# width-32 checkpoint on all 180 training rooms, in half the width-16 run's steps (4,500: one
# session here); validation on 32 val pairs and their seeded SO(3)-rotated copy.
base: synthmatch_yaw.yaml   # every key not set below is synthmatch_yaw.yaml's
backbone:
  first_feats_dim: 32
train:
  milestones: [10, 13]
  epochs: 15               # 4,500 steps of 300-pair epochs, resumable across sessions
  out_dir: out/train_synthmatch_w32_yaw
  init_from: rgm_scene/checkpoints/synthmatch.pt
