# The upright-heading retraining of the embedded default (issue 19, beyond the paper):
# configs/synthmatch.yaml's model fine-tuned from the shipped checkpoint with each cloud of a pair
# turned by any heading about the camera's vertical (y) axis plus 15 deg of axis-angle jitter
# (rotation_sampling yaw), at configs/synthmatch_so3.yaml's lr, so that the two runs differ in the
# augmentation only; validation on the val pairs and their seeded SO(3)-rotated copy.
base: synthmatch.yaml   # every key not set below is synthmatch.yaml's
data:
  augment:
    rotation_sampling: yaw          # any heading about y, then axis_angle at rotation_deg, each cloud independently
train:
  lr: 0.0001               # fine-tuning: 1e-3 collapsed the backbone's features within 300 steps (docs/checkpoint.md)
  milestones: [20, 26]
  lr_gamma: 0.3
  out_dir: out/train_synthmatch_yaw
  val_max_pairs: 32
  init_from: rgm_scene/checkpoints/synthmatch_w16.pt
  val_rotated: true
  skip_nonfinite_grad: true    # NaN gradients in the edge generator's attention at step 500 (docs/checkpoint.md)
