# Real training on all 8 test scenes (issue 22, docs/real_training.md): the checkpoint for users' own
# indoor scans, configs/real_fold_A_rot15.yaml's recipe (the shipped model and its 15-degree
# augmentation, fine-tuned from the shipped checkpoint for 3,000 steps) on every scene's real pairs,
# validated on every scene's held-out fragments. It has seen every 3DMatch test scene: it must never
# be scored on the 3DMatch test pairs, and rgm-benchmark refuses it there (trained_scenes).
# Lists:
#   python -m rgm_scene.data.real_folds --benchmark-root <configs/benchmarks> --out data/real_folds
# Data: data.root is the fragments root (<scene>/cloud_bin_<k>.pth), --data-root to read it elsewhere.
base: real_fold_A_rot15.yaml   # every key not set below is real_fold_A_rot15.yaml's
data:
  train_list: data/real_folds/all_train.pkl
  val_list: data/real_folds/all_val.pkl
train:
  out_dir: training/real_all_rot15
  val_max_pairs: 200        # every val pair (173)
  val_rotated: false       # its plain val only, for time (the 15-degree folds score 0-4 % rotated)
