# Real training on all 8 test scenes (issue 22, docs/real_training.md), from the width-32 default: the
# checkpoint for users' own indoor scans, configs/real_fold_A_w32.yaml's recipe (the width-32 model and
# its 15-degree augmentation, fine-tuned from rgm_scene/checkpoints/synthmatch.pt for 3,000 steps, the
# step both w32 folds' val chose) on every scene's real pairs, validated on every scene's held-out
# fragments. It has seen every 3DMatch test scene: it must never be scored on the 3DMatch test pairs,
# and rgm-benchmark refuses it there (trained_scenes).
base: real_all_rot15.yaml   # every key not set below is real_all_rot15.yaml's
backbone:
  first_feats_dim: 32
train:
  out_dir: training/real_all_w32
  init_from: rgm_scene/checkpoints/synthmatch.pt
