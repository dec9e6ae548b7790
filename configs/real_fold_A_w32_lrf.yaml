# Scene-held-out real training, fold A (issue 22, docs/real_training.md), rotation-invariant (beyond
# the paper): configs/real_fold_A_w32_mix.yaml (the shipped fold run, SynthMatch pairs mixed in)
# with the KPConvs in local frames (kpconv/local_frames.py), fine-tuned from the local-frames
# SynthMatch run's chosen epoch (configs/synthmatch_w32_lrf.yaml, step 11,400; docs/checkpoint.md)
# instead of the shipped default, each cloud turned over SO(3), and the turned val copy.
base: real_fold_A_w32_mix.yaml   # every key not set below is real_fold_A_w32_mix.yaml's
backbone:
  local_frames: true
data:
  augment:
    rotation_deg: 360.0
    rotation_sampling: so3          # uniform over SO(3), each cloud of a pair independently
train:
  out_dir: training/real_fold_A_w32_lrf
  init_from: training/synthmatch_w32_lrf/chosen_step_11400.pt
  keep_epoch_weights: true
