# Scene-held-out real training, fold A (issue 22, docs/real_training.md), FROM SCRATCH: the shipped
# width-32 architecture trained only on the real pairs of fold B's scenes, with no SynthMatch
# weights (init_from: null) and no SynthMatch pairs. Everything but the start, the lr and the length
# is configs/real_fold_A_w32.yaml's (the 15-degree fine-tune). The lr and its schedule are the
# from-scratch width-32 SynthMatch run's (configs/synthmatch_w32.yaml: Adam 1e-3, x0.2 at 3/4 and
# 9/10 of the run), over the same 13,500 steps. It answers the issue's "from scratch as well as
# fine-tuned; keep the better by validation" on fold A's held-out fragments.
base: real_fold_A_w32.yaml   # every key not set below is real_fold_A_w32.yaml's
train:
  init_from: null
  lr: 0.001                # the width-32 from-scratch lr (0.002 collapsed on SynthMatch)
  milestones: [20, 24]
  lr_gamma: 0.2
  epochs: 27               # 13,500 steps of 500-pair epochs (about 10 passes over the 1.3k pairs)
  out_dir: training/real_fold_A_w32_scratch
  keep_epoch_weights: true
