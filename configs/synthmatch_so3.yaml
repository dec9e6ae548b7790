# The full-rotation retraining of the embedded default (issue 19): configs/synthmatch.yaml's model
# fine-tuned from the shipped checkpoint with each cloud of a pair turned uniformly over SO(3), a
# decaying learning rate, and validation on the val pairs and on a seeded rotated copy of them
# (val_RR / val_RR_rot in the log). Everything else is configs/synthmatch.yaml's.
base: synthmatch.yaml   # every key not set below is synthmatch.yaml's
data:
  augment:
    rotation_deg: 360.0
    rotation_sampling: so3          # uniform over SO(3), each cloud of a pair independently
train:
  lr: 0.0001               # fine-tuning: 1e-3 collapsed the backbone's features within 300 steps (docs/checkpoint.md)
  milestones: [45, 60, 70]
  lr_gamma: 0.3
  epochs: 80               # 24,000 steps of 300-pair epochs, resumable across sessions
  out_dir: out/train_synthmatch_so3
  val_max_pairs: 32
  init_from: rgm_scene/checkpoints/synthmatch_w16.pt
  val_rotated: true
  skip_nonfinite_grad: true    # NaN gradients in the edge generator's attention at step 500 (docs/checkpoint.md)
