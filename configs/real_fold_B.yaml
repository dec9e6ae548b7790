# Scene-held-out real training, fold B (issue 22, docs/real_training.md): configs/synthmatch_so3.yaml's
# model and full-rotation augmentation, fine-tuned from the shipped SynthMatch checkpoint on the real
# pairs of fold A's scenes (configs/real_folds.yaml), validated on those scenes' held-out fragments
# (plain and rotated). It is scored only on fold B's scenes, which it never sees. Lists:
#   python -m rgm_scene.data.real_folds --benchmark-root <configs/benchmarks> --out data/real_folds
# Data: data.root is the fragments root (<scene>/cloud_bin_<k>.pth), --data-root to read it elsewhere.
base: real_fold_A.yaml   # every key not set below is real_fold_A.yaml's
data:
  train_list: data/real_folds/B_train.pkl
  val_list: data/real_folds/B_val.pkl
train:
  out_dir: training/real_fold_B
