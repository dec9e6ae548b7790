# Rotation-invariant width-32 model (issue 19, beyond the paper): configs/synthmatch_w32.yaml with
# every KPConv reading its neighbours' offsets in per-point local frames (kpconv/local_frames.py).
# The head never sees coordinates, so the whole network is then invariant to a turn of either
# cloud, up to the voxel grid of the subsampling, which stays in the world axes. Trained from
# scratch on all 180 SynthMatch 2 training rooms with the width-32 default's schedule; each cloud
# of a pair turned uniformly over SO(3), so the network meets every grid orientation; validation
# on 32 val pairs and their seeded SO(3)-turned copy.
base: synthmatch_w32.yaml   # every key not set below is synthmatch_w32.yaml's
backbone:
  local_frames: true
data:
  augment:
    rotation_deg: 360.0
    rotation_sampling: so3          # uniform over SO(3), each cloud of a pair independently
train:
  out_dir: out/train_synthmatch_w32_lrf
  val_rotated: true
  keep_epoch_weights: true        # the epoch picked by val RR, not only best.pt's (val loss)
