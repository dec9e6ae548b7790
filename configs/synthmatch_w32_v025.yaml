# The 0.025 m first-voxel ablation (issue 19, item 3; the paper's voxel): configs/synthmatch_w32.yaml
# with the input voxel halved to 0.025 m, so superpoints sit on a 0.1 m grid (about 4x as many), and
# the metric radii that scale with the node spacing halved with it (gt-match and ignore radius 0.15 m,
# RANSAC inlier distance 0.05 m). Fine-tuned from the shipped width-32 checkpoint (KPConv radii are in
# voxels, so the same weights apply one octave finer) with Adam at 1e-4, 15-degree augmentation as
# shipped; validated on 32 val pairs.
base: synthmatch_w32.yaml   # every key not set below is synthmatch_w32.yaml's
backbone:
  first_subsampling_dl: 0.025
loss:
  gt_match_radius: 0.15         # 1.5 x the 0.1 m node spacing, as 0.3 m is at 0.05 m
  ignore_radius: 0.15           # = gt_match_radius, as in the base
matching:
  ransac_distance: 0.05         # half the node spacing, as 0.1 m is at 0.05 m
data:
  voxel_size: 0.025     # metres; must equal backbone.first_subsampling_dl (the RGM methods)
  max_points: 60000     # a real fragment holds up to ~30k points at 0.025 m: no thinning of the finer grid
train:
  lr: 0.0001               # fine-tuning: 1e-3 collapsed the backbone's features within 300 steps (docs/checkpoint.md)
  milestones: [5, 7]
  lr_gamma: 0.3
  epochs: 8                # 2,400 steps of 300-pair epochs, resumable across sessions
  out_dir: out/train_synthmatch_w32_v025
  init_from: rgm_scene/checkpoints/synthmatch.pt
