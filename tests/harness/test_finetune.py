"""Full-rotation training: SO(3)-uniform and heading (yaw) augmentation, fine-tuning from a checkpoint,
rotated val."""
import numpy as np
import pytest
import torch
from scipy import stats

from harness_utils import CONFIGS, tiny_config_file
from rgm_scene.config import ConfigError, load_config
from rgm_scene.geometry import apply_transform, random_rotation, rotation_error_deg, uniform_rotation, yaw_rotation
from rgm_scene.train import start_state, train
from rgm_scene.validation import rotated_val_set


def _angles(rotations):
    return np.array([np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)) for R in rotations])


def _haar_angle_cdf(theta):
    # the rotation angle of a Haar-uniform rotation has density (1 - cos t) / pi on [0, pi]
    return (theta - np.sin(theta)) / np.pi


def test_uniform_rotation_follows_the_haar_angle_law():
    rng = np.random.default_rng(3)
    Rs = [uniform_rotation(rng) for _ in range(3000)]
    assert all(np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1) for R in Rs[:50])
    assert stats.kstest(_angles(Rs), _haar_angle_cdf).pvalue > 0.01
    # the axis-angle sampler at 360 deg is not Haar-uniform: the same test rejects it clearly
    axis_angle = [random_rotation(rng, 180.0) for _ in range(3000)]
    assert stats.kstest(_angles(axis_angle), _haar_angle_cdf).pvalue < 1e-6
    # seeded: the same generator state gives the same rotation
    np.testing.assert_array_equal(uniform_rotation(np.random.default_rng(5)), uniform_rotation(np.random.default_rng(5)))


def test_yaw_rotation_turns_about_y_by_a_uniform_heading_then_jitters():
    rng = np.random.default_rng(4)
    Rs = [yaw_rotation(rng, 0.0) for _ in range(2000)]
    for R in Rs[:50]:
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1)
        np.testing.assert_allclose(R @ [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)   # y stays put
    # the heading: where z goes in the x-z plane, uniform over the circle
    headings = np.array([np.arctan2(R[0, 2], R[2, 2]) for R in Rs])
    assert stats.kstest(headings, stats.uniform(loc=-np.pi, scale=2 * np.pi).cdf).pvalue > 0.01
    # the jitter: y moves by at most the jitter angle, and does move
    tilts = [np.degrees(np.arccos(np.clip((yaw_rotation(rng, 15.0) @ [0.0, 1.0, 0.0])[1], -1, 1)))
             for _ in range(500)]
    assert max(tilts) <= 15.0 + 1e-9 and np.median(tilts) > 1.0
    with pytest.raises(ValueError, match="rng"):
        yaw_rotation(4, 15.0)


def test_yaw_sampling_turns_each_cloud_and_t_follows(tiny_setup):
    from rgm_scene.config import AugmentConfig
    from rgm_scene.data.threedmatch import PairDataset
    from rgm_scene.train import _datasets

    _, val = _datasets(tiny_setup[2])
    plain = val[0]
    ds = PairDataset(val.records, val.fragment_root, voxel_size=val.voxel_size, seed=7,
                     augment=AugmentConfig(rotation_deg=0.0, noise_std=0.0, rotation_sampling="yaw"))
    a = ds[0]
    assert _gt_residual(a) == pytest.approx(_gt_residual(plain), abs=1e-4)
    # each cloud turned about y only (jitter 0): its y coordinates are unchanged, x-z are not
    np.testing.assert_allclose(np.sort(a["src"][:, 1]), np.sort(plain["src"][:, 1]), atol=1e-5)
    assert np.abs(np.sort(a["src"][:, 0]) - np.sort(plain["src"][:, 0])).max() > 0.05
    # the two clouds' headings are drawn independently: the relative rotation changes
    assert rotation_error_deg(a["T"][:3, :3], plain["T"][:3, :3]) > 1.0


def test_so3_sampling_needs_the_full_angle_and_a_known_name(tmp_path, tiny_setup):
    root = tiny_setup[0]
    with pytest.raises(ConfigError, match="data.augment.rotation_deg"):
        load_config(tiny_config_file(tmp_path, root, data={"augment": {"rotation_deg": 15.0, "noise_std": 0.0,
                                                                          "scale_range": 0.0,
                                                                          "rotation_sampling": "so3"}}))
    with pytest.raises(ConfigError, match="data.augment.rotation_sampling"):
        load_config(tiny_config_file(tmp_path, root, data={"augment": {"rotation_deg": 15.0, "noise_std": 0.0,
                                                                          "scale_range": 0.0,
                                                                          "rotation_sampling": "euler"}}))


def _gt_residual(item):
    """Median distance from T(src) to the nearest tgt point, metres (small when T is right)."""
    from scipy.spatial import cKDTree
    d, _ = cKDTree(item["tgt"]).query(apply_transform(item["src"], item["T"]))
    return float(np.median(d))


def test_rotated_val_copy_turns_each_pair_and_keeps_its_ground_truth(tiny_setup):
    from rgm_scene.train import _datasets

    cfg = tiny_setup[2]
    _, val = _datasets(cfg)
    rot = rotated_val_set(val)
    a, b = val[0], rot[0]
    assert len(a["src"]) == len(b["src"])
    # a real turn of the clouds (not the identity), with T still mapping src onto tgt
    assert np.abs(np.sort(a["src"], 0) - np.sort(b["src"], 0)).max() > 0.05
    assert _gt_residual(b) == pytest.approx(_gt_residual(a), abs=1e-4)
    # fixed per pair: the same rotation for every epoch
    rot.set_epoch(3)
    np.testing.assert_array_equal(rot[0]["src"], b["src"])


def test_init_from_loads_the_checkpoint_weights_and_a_missing_one_is_an_error(tmp_path, tiny_setup):
    root, ckpt, _ = tiny_setup
    cfg = load_config(tiny_config_file(tmp_path, root, train={"init_from": str(ckpt)}))
    state = start_state(cfg, resume=False, log=lambda *_: None)
    stored = torch.load(ckpt, weights_only=True)["model"]
    for name, tensor in state.model.state_dict().items():
        torch.testing.assert_close(tensor, stored[name], rtol=0, atol=0)
    bad = load_config(tiny_config_file(tmp_path, root, train={"init_from": str(tmp_path / "none.pt")}))
    with pytest.raises(FileNotFoundError, match="train.init_from"):
        start_state(bad, resume=False, log=lambda *_: None)
    # the same tensors in local frames would read the offsets in other axes: refused, named
    framed = load_config(tiny_config_file(tmp_path, root, train={"init_from": str(ckpt)},
                                          backbone={"local_frames": True}))
    with pytest.raises(ValueError, match="train.init_from: .* backbone.local_frames: false, this config has true"):
        start_state(framed, resume=False, log=lambda *_: None)
    # a local-frames checkpoint under another frame_context_sigma: other frames, refused too
    (tmp_path / "lf").mkdir()
    lf = load_config(tiny_config_file(tmp_path / "lf", root, backbone={"local_frames": True},
                                      train={"epochs": 1, "max_steps_per_epoch": 1}))
    lf_ckpt = train(lf, progress=False, log=lambda *_: None)["checkpoint"]
    other = load_config(tiny_config_file(tmp_path / "lf", root, train={"init_from": lf_ckpt},
                                         backbone={"local_frames": True, "frame_context_sigma": 0.3}))
    with pytest.raises(ValueError, match="frame_context_sigma: 0.5, this config has 0.3"):
        start_state(other, resume=False, log=lambda *_: None)
    # ... or read in other axes of its frames (the radial reading drops x and y)
    radial = load_config(tiny_config_file(tmp_path / "lf", root, train={"init_from": lf_ckpt},
                                          backbone={"local_frames": True, "frame_axes": "normal"}))
    with pytest.raises(ValueError, match="backbone.frame_axes: xyz, this config has normal"):
        start_state(radial, resume=False, log=lambda *_: None)


def test_val_rotated_logs_the_rotated_figures(tmp_path, tiny_setup):
    root = tiny_setup[0]
    cfg = load_config(tiny_config_file(tmp_path, root, train={"epochs": 1, "max_steps_per_epoch": 1,
                                                              "val_rotated": True}))
    row = train(cfg, progress=False, log=lambda *_: None)["history"][-1]
    for key in ("val_RR", "val_RR_rot", "val_loss_rot", "val_inlier_ratio_rot", "val_feature_top1_rot"):
        assert key in row
    assert 0.0 <= row["val_RR_rot"] <= 1.0 and np.isfinite(row["val_loss_rot"])


def test_checkpoint_records_the_scenes_it_was_trained_on(tiny_setup):
    from rgm_scene.checkpoint import export_for_inference, load_checkpoint
    from rgm_scene.data.threedmatch import load_pair_list

    root, ckpt, _ = tiny_setup
    want = sorted({r.scene for r in load_pair_list(root / "train.pkl")})
    assert want and load_checkpoint(ckpt)["trained_scenes"] == want
    out = ckpt.parent / "exported.pt"
    export_for_inference(ckpt, out)
    assert load_checkpoint(out)["trained_scenes"] == want


@pytest.mark.parametrize("skip", [False, True])
def test_a_step_with_nonfinite_gradients_is_an_error_or_skipped(tmp_path, tiny_setup, skip):
    from rgm_scene.network import collate_pairs
    from rgm_scene.train import _datasets, train_step

    root = tiny_setup[0]
    cfg = load_config(tiny_config_file(tmp_path, root, train={"skip_nonfinite_grad": skip}))
    state = start_state(cfg, resume=False, log=lambda *_: None)
    train_set, _ = _datasets(cfg)
    batch = collate_pairs([train_set[0]], cfg)
    name, param = next(iter(state.model.named_parameters()))
    hook = param.register_hook(lambda g: g * float("nan"))  # one poisoned gradient, the loss finite
    before = {k: v.clone() for k, v in state.model.state_dict().items()}
    if not skip:
        with pytest.raises(FloatingPointError, match="non-finite gradient.*skip_nonfinite_grad"):
            train_step(state, batch, cfg)
        return
    fig = train_step(state, batch, cfg)
    assert fig["skipped"] and state.step == 1 and np.isfinite(fig["loss"])
    for k, v in state.model.state_dict().items():  # no parameter moved, none became NaN
        torch.testing.assert_close(v, before[k], rtol=0, atol=0)
    hook.remove()
    fig = train_step(state, batch, cfg)  # the next, clean step trains again
    assert not fig["skipped"] and not torch.equal(state.model.state_dict()[name], before[name])


def test_resume_may_move_the_data_root(tmp_path, tiny_setup):
    import shutil

    root = tiny_setup[0]
    cfg = load_config(tiny_config_file(tmp_path, root, train={"epochs": 2, "max_steps_per_epoch": 1}))
    train(cfg, max_steps=1, progress=False, log=lambda *_: None)
    moved = tmp_path / "moved"
    shutil.copytree(root, moved)
    cfg2 = load_config(tiny_config_file(tmp_path, moved, train={"epochs": 2, "max_steps_per_epoch": 1}))
    res = train(cfg2, resume=True, max_steps=2, progress=False, log=lambda *_: None)
    assert res["step"] == 2
    # any other change is still refused
    cfg3 = load_config(tiny_config_file(tmp_path, moved, train={"epochs": 2, "max_steps_per_epoch": 1,
                                                                "lr": 0.5}))
    with pytest.raises(ValueError, match="train.lr"):
        train(cfg3, resume=True, max_steps=3, progress=False, log=lambda *_: None)


def test_resume_may_find_the_init_checkpoint_at_a_new_path_but_not_drop_it(tmp_path, tiny_setup):
    """init_from is read at a run's first step only: a renamed file resumes; from scratch <-> fine-tuned
    are two runs and are refused."""
    import shutil

    root = tiny_setup[0]
    for d in ("base", "c1", "c2", "c3"):
        (tmp_path / d).mkdir()
    base = load_config(tiny_config_file(tmp_path / "base", root, train={"epochs": 1, "max_steps_per_epoch": 1}))
    init = train(base, max_steps=1, progress=False, log=lambda *_: None)["checkpoint"]

    def cfg(init_from, out):
        return load_config(tiny_config_file(tmp_path / out, root, train={
            "epochs": 3, "max_steps_per_epoch": 1, "init_from": init_from, "out_dir": str(tmp_path / "run")}))

    train(cfg(init, "c1"), max_steps=1, progress=False, log=lambda *_: None)
    moved = tmp_path / "renamed.pt"
    shutil.move(init, moved)
    assert train(cfg(str(moved), "c2"), resume=True, max_steps=2, progress=False, log=lambda *_: None)["step"] == 2
    with pytest.raises(ValueError, match="train.init_from"):
        train(cfg(None, "c3"), resume=True, max_steps=3, progress=False, log=lambda *_: None)


def test_yaw_config_differs_from_the_so3_run_only_in_augmentation_and_schedule():
    """configs/synthmatch_yaw.yaml: the so3 run's model, lr, init and val, its own augmentation,
    schedule and out folder, so that the two runs compare augmentations."""
    import dataclasses

    yaw, so3 = (load_config(CONFIGS / f"synthmatch_{n}.yaml") for n in ("yaw", "so3"))
    assert (yaw.data.augment.rotation_sampling, yaw.data.augment.rotation_deg) == ("yaw", 15.0)
    assert dataclasses.replace(yaw.data, augment=so3.data.augment) == so3.data
    assert (yaw.backbone, yaw.head, yaw.loss, yaw.matching) == (so3.backbone, so3.head, so3.loss, so3.matching)
    schedule = {"epochs", "milestones", "out_dir"}
    assert {k: v for k, v in dataclasses.asdict(yaw.train).items() if k not in schedule} == \
        {k: v for k, v in dataclasses.asdict(so3.train).items() if k not in schedule}
    assert yaw.train.init_from == "rgm_scene/checkpoints/synthmatch_w16.pt" and yaw.train.val_rotated


def test_width32_config_is_the_shipped_one_wider_and_longer():
    """configs/synthmatch_w32.yaml: the shipped config with the KPFCN twice as wide, a longer decaying
    schedule and 32 val pairs; loss, matching, data and the rest of the model are the shipped run's."""
    import dataclasses

    w32, base = (load_config(CONFIGS / f"{n}.yaml") for n in ("synthmatch_w32", "synthmatch"))
    assert (w32.backbone.first_feats_dim, base.backbone.first_feats_dim) == (32, 16)
    assert dataclasses.replace(w32.backbone, first_feats_dim=16) == base.backbone
    assert (w32.head, w32.loss, w32.matching, w32.data) == (base.head, base.loss, base.matching, base.data)
    run = {"epochs", "milestones", "out_dir", "val_max_pairs", "skip_nonfinite_grad", "lr"}
    assert {k: v for k, v in dataclasses.asdict(w32.train).items() if k not in run} == \
        {k: v for k, v in dataclasses.asdict(base.train).items() if k not in run}
    assert w32.train.epochs > base.train.epochs and max(w32.train.milestones) < w32.train.epochs
    assert w32.train.lr == base.train.lr / 2
    assert w32.train.init_from is None   # from scratch


@pytest.mark.parametrize("fold, size", [("A", 1372), ("B", 1287)])
def test_mix_configs_are_the_w32_runs_with_as_many_synthmatch_pairs(fold, size):
    """configs/real_fold_<F>_w32_mix.yaml: the shipped width-32 fold run plus SynthMatch training
    pairs, as many as the fold has real ones, so the two runs compare the mix alone."""
    import dataclasses

    mix, base = (load_config(CONFIGS / f"real_fold_{fold}_w32{s}.yaml") for s in ("_mix", ""))
    assert (mix.data.mix_root, mix.data.mix_list, mix.data.mix_max_pairs) == ("data/synthmatch", None, size)
    assert dataclasses.replace(mix.data, mix_root=None, mix_max_pairs=None) == base.data
    assert dataclasses.replace(mix.train, out_dir=base.train.out_dir) == base.train
    assert mix.train.out_dir == f"training/real_fold_{fold}_w32_mix"
    assert (mix.backbone, mix.head, mix.loss, mix.matching) == (base.backbone, base.head, base.loss, base.matching)


@pytest.mark.parametrize("fold", ["A", "B"])
def test_lrf_fold_configs_are_the_mix_runs_in_local_frames(fold):
    """configs/real_fold_<F>_w32_lrf.yaml: the shipped (mix) fold run with the KPConvs in local
    frames, fine-tuned from the local-frames SynthMatch run's model, every cloud turned over SO(3)
    and the turned val copy; the architecture is the local-frames SynthMatch run's, so the
    init_from check passes."""
    import dataclasses

    lrf, base = (load_config(CONFIGS / f"real_fold_{fold}_w32{s}.yaml") for s in ("_lrf", "_mix"))
    assert lrf.backbone.local_frames and not base.backbone.local_frames
    assert dataclasses.replace(lrf.backbone, local_frames=False) == base.backbone
    assert lrf.backbone == load_config(CONFIGS / "synthmatch_w32_lrf.yaml").backbone
    assert lrf.data.augment.rotation_sampling == "so3" and lrf.data.augment.rotation_deg == 360.0
    assert dataclasses.replace(lrf.data, augment=base.data.augment) == base.data
    assert (lrf.head, lrf.loss, lrf.matching) == (base.head, base.loss, base.matching)
    assert lrf.train.init_from == "training/synthmatch_w32_lrf/chosen_step_11400.pt"
    assert (CONFIGS.parent / lrf.train.init_from).is_file()
    assert lrf.train.out_dir == f"training/real_fold_{fold}_w32_lrf" and lrf.train.val_rotated   # (the base has it)
    assert dataclasses.replace(lrf.train, init_from=base.train.init_from, out_dir=base.train.out_dir,
                               keep_epoch_weights=False) == base.train


@pytest.mark.parametrize("fold", ["A", "B"])
def test_w32_fold_configs_are_the_rot15_runs_from_the_width32_default(fold):
    """configs/real_fold_<F>_w32.yaml: the 15-degree fold run at width 32, fine-tuned from the shipped
    width-32 checkpoint; width, init and out dir are the only differences."""
    import dataclasses

    w32, base = (load_config(CONFIGS / f"real_fold_{fold}_{s}.yaml") for s in ("w32", "rot15"))
    assert (base.backbone.first_feats_dim, w32.backbone.first_feats_dim) == (16, 32)
    assert dataclasses.replace(w32.backbone, first_feats_dim=16) == base.backbone
    assert w32.train.init_from == "rgm_scene/checkpoints/synthmatch.pt"
    assert w32.train.out_dir == f"training/real_fold_{fold}_w32"
    assert dataclasses.replace(w32.train, init_from=base.train.init_from, out_dir=base.train.out_dir) == base.train
    assert (w32.head, w32.loss, w32.matching, w32.data) == (base.head, base.loss, base.matching, base.data)
    shipped = load_config(CONFIGS / "synthmatch_w32.yaml")
    assert w32.backbone == shipped.backbone and w32.head == shipped.head


def test_scratch_fold_config_is_the_real_only_fine_tune_from_random_weights_on_the_synthmatch_schedule():
    """configs/real_fold_A_w32_scratch.yaml: the real-only width-32 fold A run with no start weights,
    on the from-scratch width-32 SynthMatch run's optimiser (lr, its two x0.2 steps at the same
    shares of the run, its 13,500 steps); data, model, loss and matching unchanged."""
    import dataclasses

    scratch, base = (load_config(CONFIGS / f"real_fold_A_w32{s}.yaml") for s in ("_scratch", ""))
    synth = load_config(CONFIGS / "synthmatch_w32.yaml").train
    assert base.train.init_from is not None and scratch.train.init_from is None
    assert (scratch.train.lr, scratch.train.lr_gamma) == (synth.lr, synth.lr_gamma)
    steps = scratch.train.epochs * scratch.train.max_steps_per_epoch
    assert steps == synth.epochs * synth.max_steps_per_epoch == 13_500
    shares = [m / e.epochs for e in (scratch.train, synth) for m in e.milestones]
    assert np.allclose(shares[:2], shares[2:], atol=0.03)
    assert scratch.train.out_dir == "training/real_fold_A_w32_scratch" and scratch.train.keep_epoch_weights
    assert dataclasses.replace(scratch.train, init_from=base.train.init_from, lr=base.train.lr,
                               lr_gamma=base.train.lr_gamma, milestones=base.train.milestones,
                               epochs=base.train.epochs, out_dir=base.train.out_dir,
                               keep_epoch_weights=base.train.keep_epoch_weights) == base.train
    assert (scratch.backbone, scratch.head, scratch.loss, scratch.matching, scratch.data) == \
        (base.backbone, base.head, base.loss, base.matching, base.data)
    assert scratch.data.mix_root is None


def test_w32_yaw_config_is_the_heading_run_at_width32_in_half_the_steps():
    """configs/synthmatch_w32_yaw.yaml: configs/synthmatch_yaw.yaml at width 32, from the shipped
    width-32 checkpoint, 15 epochs with the lr steps moved in proportion."""
    import dataclasses

    w32, base = (load_config(CONFIGS / f"synthmatch_{s}.yaml") for s in ("w32_yaw", "yaw"))
    assert dataclasses.replace(w32.backbone, first_feats_dim=16) == base.backbone
    assert w32.backbone == load_config(CONFIGS / "synthmatch_w32.yaml").backbone
    assert (w32.train.epochs, w32.train.milestones) == (15, [10, 13])
    assert w32.train.init_from == "rgm_scene/checkpoints/synthmatch.pt"
    run = {"epochs", "milestones", "out_dir", "init_from"}
    assert {k: v for k, v in dataclasses.asdict(w32.train).items() if k not in run} == \
        {k: v for k, v in dataclasses.asdict(base.train).items() if k not in run}
    assert (w32.head, w32.loss, w32.matching, w32.data) == (base.head, base.loss, base.matching, base.data)
    assert w32.data.augment.rotation_sampling == "yaw"


def test_v025_config_is_the_width32_default_one_octave_finer():
    """configs/synthmatch_w32_v025.yaml: configs/synthmatch_w32.yaml at the paper's 0.025 m first
    voxel, every metric radius tied to the node spacing halved with it, fine-tuned from the shipped
    width-32 checkpoint (same weights: KPConv radii are in voxels)."""
    import dataclasses

    fine, base = (load_config(CONFIGS / f"synthmatch_{s}.yaml") for s in ("w32_v025", "w32"))
    assert fine.backbone.first_subsampling_dl == fine.data.voxel_size == 0.025
    assert dataclasses.replace(fine.backbone, first_subsampling_dl=0.05) == base.backbone
    assert dataclasses.replace(fine.loss, gt_match_radius=0.3, ignore_radius=0.3) == base.loss
    assert (fine.loss.gt_match_radius, fine.loss.ignore_radius) == (0.15, 0.15)
    assert dataclasses.replace(fine.matching, ransac_distance=0.1) == base.matching
    # a real fragment holds up to ~30k points at 0.025 m: the cap must not thin the finer grid
    assert dataclasses.replace(fine.data, voxel_size=0.05, max_points=20000) == base.data
    assert fine.data.max_points >= 40000
    assert fine.head == base.head
    assert (fine.train.lr, fine.train.init_from) == (1e-4, "rgm_scene/checkpoints/synthmatch.pt")
    run = {"lr", "epochs", "milestones", "lr_gamma", "out_dir", "init_from"}
    assert {k: v for k, v in dataclasses.asdict(fine.train).items() if k not in run} == \
        {k: v for k, v in dataclasses.asdict(base.train).items() if k not in run}


def test_lrf_config_is_the_width32_default_in_local_frames():
    """configs/synthmatch_w32_lrf.yaml: configs/synthmatch_w32.yaml (from scratch, same schedule)
    with the KPConvs in local frames, every cloud turned over SO(3), and the turned val copy."""
    import dataclasses

    lrf, base = (load_config(CONFIGS / f"synthmatch_{s}.yaml") for s in ("w32_lrf", "w32"))
    assert lrf.backbone.local_frames and not base.backbone.local_frames
    assert dataclasses.replace(lrf.backbone, local_frames=False) == base.backbone
    assert lrf.data.augment.rotation_sampling == "so3"
    assert dataclasses.replace(lrf.data, augment=base.data.augment) == base.data
    assert (lrf.head, lrf.loss, lrf.matching) == (base.head, base.loss, base.matching)
    assert lrf.train.init_from is None and lrf.train.val_rotated and lrf.train.keep_epoch_weights
    assert dataclasses.replace(lrf.train, out_dir=base.train.out_dir, val_rotated=False,
                               keep_epoch_weights=False) == base.train


def test_kept_normal_axes_weights_are_the_rule_s_epoch_of_their_run():
    """training/synthmatch_w32_lrf_normal/chosen_step_12900.pt (docs/checkpoint.md): the run's config
    with frame_axes normal, at the epoch of the highest plain val RR in its log (ties to the later),
    and that log is the file's own history up to it."""
    import json

    from rgm_scene.checkpoint import config_from_checkpoint, load_checkpoint

    folder = CONFIGS.parent / "training" / "synthmatch_w32_lrf_normal"
    ckpt = load_checkpoint(folder / "chosen_step_12900.pt")
    cfg = config_from_checkpoint(ckpt, "chosen_step_12900.pt")
    assert cfg.backbone == load_config(CONFIGS / "synthmatch_w32_lrf_normal.yaml").backbone
    assert cfg.backbone.local_frames and cfg.backbone.frame_axes == "normal"
    rows = [json.loads(line) for line in (folder / "train_log.jsonl").read_text().splitlines()]
    best = max(range(len(rows)), key=lambda i: (rows[i]["val_RR"], i))
    assert ckpt["step"] == rows[best]["step"] == 12900 and len(rows) == 45
    assert [r["step"] for r in ckpt["history"]] == [r["step"] for r in rows[:best + 1]]
