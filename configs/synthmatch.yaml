# The embedded default: a small RGM that trains on a 2-core CPU on SynthMatch. Against the paper
# settings (configs/3dmatch.yaml) it is narrower (KPFCN width 16, V = 128, head width 128) and
# coarser: input voxel 0.05 m, so superpoints sit on a 0.2 m grid (~300 per fragment instead of
# ~1.3k), which makes a training step ~10x cheaper. The gt-match radius (1.5 x node voxel) and the
# RANSAC inlier distance (half the node voxel) scale with the node spacing; tau, the loss and the
# evaluation protocol are the paper's.
backbone:
  first_subsampling_dl: 0.05
  num_layers: 4
  conv_radius: 2.5
  kp_extent: 2.0
  num_kernel_points: 15
  in_features_dim: 1
  first_feats_dim: 16
  final_feats_dim: 128
  neighbor_limits: [38, 36, 36, 38]
  norm: instance
  group_norm_groups: 8
  share_influence: true    # speed switches (kpconv/config.py): same outputs up to float rounding
  cpu_kernels: true
  two_pass_norm: true
  # radius neighbours of the pyramid: auto = Numba for a CPU model, pykeops (else torch) beside a
  # CUDA one (kpconv.neighbors.resolve_backend) | numba | torch | keops; the same tables from each
  neighbor_backend: auto
  local_frames: false     # true: KPConv offsets in per-point local frames, rotation-invariant (beyond the paper)
  frame_context_sigma: 0.5   # metres: the frames' reference point, a Gaussian mean of the coarsest level (kpconv/local_frames.py)
  frame_axes: xyz           # with local_frames: xyz, or normal (height along the normal and distance from it only)
  architecture: [simple, resnetb, resnetb_strided, resnetb, resnetb, resnetb_strided, resnetb, resnetb,
                 resnetb_strided, resnetb, resnetb, nearest_upsample, unary]
head:
  in_dim: 128
  hidden_dim: 128
  num_heads: 4
  ff_dim: 256
  num_blocks: 2
  sinkhorn_iterations: 20
  sinkhorn_slack: rpm  # rpm (the paper: slack of ones, never normalised) | ot (slack marginals m, n)
loss:
  type: focal          # focal | ce
  alpha: 0.25
  gamma: 2.0
  gt_match_radius: 0.3
  supervise_slack: false       # the paper's loss covers the real n x m entries only
  ignore_radius: 0.3           # metres: unmatched pairs closer than this are not negatives; = gt_match_radius;
                               # chosen on val over 0 (val RR 81 % vs 69 % at 1500 steps, docs/results.md, "Loss ablation")
  feature_weight: 1.0          # InfoNCE on backbone superpoints (rgm_scene.loss.feature_loss): see docs/checkpoint.md
  feature_temperature: 0.1
matching:
  tau: 0.7
  min_score: 0.0               # Soft2Hard drops Hungarian pairs scoring below this (0: only zero-valued ones)
  num_corr: [250, 500, 1000, 2500, 5000]
  ransac_backend: torch
  ransac_distance: 0.1
  ransac_max_iteration: 50000
  ransac_confidence: 1.0         # torch RANSAC: adaptive termination below 1 (1 = off, every hypothesis)
  test_time_iterations: 2
  rotation_hypotheses: 1     # beyond the paper: 12 | 24 | 60 rotation hypotheses for pass 1 (1 = off)
  rotation_beam: 8           # with hypotheses: the later passes follow this many best ones
  rotation_margin: 1.5       # another hypothesis replaces src as given only with this x its inliers
  rotation_frame: none       # beyond the paper: manhattan = the 24 hypotheses from the clouds' Manhattan frames
  frame_normal_radius: 0.25  # metres: the normals the frames are fitted to (with manhattan)
  frame_angle_deg: 10.0      # a normal within this of an axis votes for it
  moved_cloud: src           # src (the paper) | tgt: the cloud pass 2 and the hypotheses move; the other is seen as given
  # Beyond the paper: the final estimate's estimator, ransac | sc2 (SC2-PCR, docs/estimators.md);
  # the test-time pre-alignment always uses RANSAC. sc2's settings: the SC2-PCR paper's 3DMatch values.
  estimator: ransac
  sc2:
    d_thr: 0.1                 # metres: compatible below this change of length
    inlier_distance: 0.1       # metres: a hypothesis's inliers
    seed_ratio: 0.2            # seeds: this fraction of the correspondences
    nms_radius: 0.1            # metres: non-maximum suppression of the seed scores
    k1: 30                     # first-stage consensus set
    k2: 20                     # second-stage consensus set
    refine_iterations: 10      # reweighted SVD rounds on the winner's inliers
  # Beyond the paper: point-to-plane ICP after RANSAC. This is pipeline.register's default; the
  # benchmark follows its --method (rgm or rgm+icp), rgm-register refines unless --no-refine.
  refine: none                 # none | icp
  # 0.1, 0.05, 0.025 m at 0.05 m, chosen on SynthMatch val (docs/results.md, "ICP refinement"): a coarser
  # first stage (6 voxels) slid right estimates of low-overlap pairs onto other surfaces.
  icp_distance_voxels: [2, 1, 0.5]   # input voxels (data.voxel_size), coarse to fine, one ICP stage each
  icp_max_iteration: 30        # per stage
data:
  root: data/synthmatch
  train_split: train
  val_split: val
  train_list: null      # pair-list pkl; null = <root>/<train_split>.pkl (e.g. Predator configs/indoor/train_info.pkl)
  val_list: null
  mix_root: null        # beyond the paper: a second training set mixed in (rgm_scene.data.mixed)
  mix_list: null        # its pair list; null = <mix_root>/<train_split>.pkl
  mix_max_pairs: null   # a seeded subset of at most this many of its pairs; null = all
  voxel_size: 0.05      # metres; must equal backbone.first_subsampling_dl (the RGM methods)
  max_points: 20000
  max_superpoints: 3000   # rgm-register stops before the network above this per cloud (real fragments: 90-455)
  augment:
    rotation_deg: 15.0    # on top of the natural fragment-to-fragment rotations; a CPU-sized model
    rotation_sampling: axis_angle   # axis_angle (uniform axis, angle in [0, rotation_deg]) | so3
    noise_std: 0.005
    scale_range: 0.0
train:
  optimizer: adam       # converges in the few CPU epochs we can afford; configs/3dmatch.yaml keeps SGD
  lr: 0.002
  momentum: 0.9
  nesterov: true
  weight_decay: 0.000001
  milestones: [22, 27]
  lr_gamma: 0.2
  epochs: 30
  batch_size: 1
  max_steps_per_epoch: 300   # an "epoch" here is 300 pairs: frequent logs and checkpoints
  grad_clip: null
  num_workers: 0           # DataLoader workers that build the pyramids beside the network
  hard_match_every: 10     # hard-match inlier ratio (Soft2Hard + Hungarian) every N steps; 0 = validation only
  seed: 0
  deterministic: true   # deterministic torch kernels (CPU index_put is otherwise not), for exact resume
  device: cpu
  out_dir: out/train_synthmatch
  val_max_pairs: 16
  init_from: null       # a checkpoint of the same architecture to fine-tune from
  val_rotated: false    # also validate on a seeded SO(3)-rotated copy of the val pairs
  skip_nonfinite_grad: false   # true: a step with NaN / inf gradients is skipped and counted
  keep_epoch_weights: false   # true: every validated epoch's weights in <out_dir>/epochs/step_<step>.pt
