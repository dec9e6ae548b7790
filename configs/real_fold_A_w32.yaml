# Scene-held-out real training, fold A (issue 22, docs/real_training.md), from the width-32 default:
# configs/real_fold_A_rot15.yaml (the 15-degree fine-tune on the real pairs of fold B's scenes, 3,000
# steps) with the KPFCN at width 32 and fine-tuned from the shipped width-32 SynthMatch checkpoint
# (rgm_scene/checkpoints/synthmatch.pt) instead of the width-16 one. Everything else is the rot15 run's.
# It is scored only on fold A's scenes, which it never sees.
# Lists:
#   python -m rgm_scene.data.real_folds --benchmark-root <configs/benchmarks> --out data/real_folds
# Data: data.root is the fragments root (<scene>/cloud_bin_<k>.pth), --data-root to read it elsewhere.
base: real_fold_A_rot15.yaml   # every key not set below is real_fold_A_rot15.yaml's
backbone:
  first_feats_dim: 32
train:
  out_dir: training/real_fold_A_w32
  init_from: rgm_scene/checkpoints/synthmatch.pt
