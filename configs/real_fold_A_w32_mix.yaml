# Scene-held-out real training, fold A (issue 22, docs/real_training.md), with SynthMatch mixed in:
# configs/real_fold_A_w32.yaml (the shipped width-32 fold run) plus a seeded subset of 1372 SynthMatch
# training pairs (as many as the fold's own real pairs, so each epoch draws about half of each), read
# from data/synthmatch (rgm-synthmatch --root data/synthmatch --split train --seed 0). Validation
# stays on the fold's own held-out real fragments, so val says whether the mix helps (beyond the
# paper).
# Lists:
#   python -m rgm_scene.data.real_folds --benchmark-root <configs/benchmarks> --out data/real_folds
# Data: data.root is the fragments root (<scene>/cloud_bin_<k>.pth), --data-root to read it elsewhere.
base: real_fold_A_w32.yaml   # every key not set below is real_fold_A_w32.yaml's
data:
  mix_root: data/synthmatch        # beyond the paper: a second training set mixed in (rgm_scene.data.mixed)
  mix_max_pairs: 1372   # a seeded subset of at most this many of its pairs; null = all
train:
  out_dir: training/real_fold_A_w32_mix
