# The local-frames run (configs/synthmatch_w32_lrf.yaml, beyond the paper) with its KPConvs reading
# each offset by its height along the frame's normal and its distance from it only
# (backbone.frame_axes: normal, kpconv/conv.py), so the frames' in-plane axes, the least consistent
# part of a frame between two fragments (docs/checkpoint.md), play no part. Trained from scratch.
base: synthmatch_w32_lrf.yaml   # every key not set below is synthmatch_w32_lrf.yaml's
backbone:
  frame_axes: normal
train:
  out_dir: out/train_synthmatch_w32_lrf_normal
