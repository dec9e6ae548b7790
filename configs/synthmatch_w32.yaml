# The width-32 long run of the embedded default (issue 19): configs/synthmatch.yaml with the KPFCN
# twice as wide (the width ablation's lead, docs/results.md "Width and V"), trained from scratch on
# all 180 SynthMatch 2 training rooms for 13,500 steps (2.4x the shipped run) with a decaying
# learning rate from half the shipped run's (2e-3 collapsed this width at step ~4,000, docs/checkpoint.md),
# validated on 32 val pairs, a non-finite step skipped rather than fatal. Everything else is
# configs/synthmatch.yaml's.
base: synthmatch.yaml   # every key not set below is synthmatch.yaml's
backbone:
  first_feats_dim: 32
train:
  lr: 0.001               # 0.002 collapsed at width 32 after 12 epochs (val top-1 0.30 -> 0.11, then NaN steps)
  milestones: [34, 41]
  epochs: 45               # 13,500 steps of 300-pair epochs, resumable across sessions
  out_dir: out/train_synthmatch_w32
  val_max_pairs: 32
  skip_nonfinite_grad: true    # a NaN step is skipped and counted, not the end of a 2-hour run
