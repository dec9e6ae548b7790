# Scene-held-out real training, fold B (issue 22, docs/real_training.md), the 15-degree variant:
# configs/real_fold_B.yaml with the shipped checkpoint's augmentation (a random axis, an angle up to
# 15 degrees) instead of full rotation, and 3,000 steps. Fine-tuned from the shipped SynthMatch
# checkpoint on the real pairs of fold A's scenes (configs/real_folds.yaml), validated on those scenes'
# held-out fragments (plain and rotated). It is scored only on fold B's scenes, which it never sees.
# Lists:
#   python -m rgm_scene.data.real_folds --benchmark-root <configs/benchmarks> --out data/real_folds
# Data: data.root is the fragments root (<scene>/cloud_bin_<k>.pth), --data-root to read it elsewhere.
base: real_fold_B.yaml   # every key not set below is real_fold_B.yaml's
data:
  augment:
    rotation_deg: 15.0
    rotation_sampling: axis_angle   # the shipped checkpoint's augmentation (configs/synthmatch.yaml)
train:
  milestones: [4, 5]
  epochs: 6                # 3,000 steps of 500-pair epochs (2.2 passes over the 1.3k training pairs)
  out_dir: training/real_fold_B_rot15
