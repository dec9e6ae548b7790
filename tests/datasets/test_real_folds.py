"""The scene-held-out folds (configs/real_folds.yaml) and the pair lists they give."""
from pathlib import Path

import numpy as np
import pytest
import yaml

from rgm_scene.data.real_folds import (ALL_SCENES, first_val_fragment, load_folds, training_pairs,
                                       write_fold_lists)
from rgm_scene.data.gt_files import write_gt_info, write_gt_log
from rgm_scene.data.threedmatch import list_scenes, load_benchmark, load_pair_list
from rgm_scene.paths import shared_3dmatch

REPO = Path(__file__).resolve().parents[2]


def _tiny_root(tmp: Path, scenes=("s0", "s1", "s2"), n=10) -> Path:
    """Benchmark root with, per scene, every pair (i, i + 1) and (i, i + 3) of n fragments."""
    root = tmp / "bench"
    rng = np.random.default_rng(0)
    for split, step in (("3DMatch", 1), ("3DLoMatch", 3)):
        for s in scenes:
            pairs = [(i, i + step) for i in range(n - step)]
            T = [np.eye(4) for _ in pairs]
            for t in T:
                t[:3, 3] = rng.normal(size=3)
            folder = root / split / s
            folder.mkdir(parents=True)
            write_gt_log(folder / "gt.log", [(i, j, n, t) for (i, j), t in zip(pairs, T)])
            write_gt_info(folder / "gt.info", [(i, j, n, np.eye(6)) for i, j in pairs])
    return root


def _folds_file(tmp: Path, **changes) -> Path:
    d = {"folds": {"A": ["s0"], "B": ["s1", "s2"]}, "val_fraction": 0.2, "splits": ["3DMatch", "3DLoMatch"]}
    d.update(changes)
    path = tmp / "folds.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def test_fold_pairs_by_hand(tmp_path):
    root = _tiny_root(tmp_path)
    folds = load_folds(_folds_file(tmp_path))
    assert folds.fold_of("s0") == "A" and folds.training_scenes("A") == ["s1", "s2"]
    assert first_val_fragment(10, 0.2) == 8  # fragments 8 and 9 are held out
    train, val, dropped = training_pairs(folds, "A", root)
    # per scene: 3DMatch pairs (0,1)..(8,9): (8,9) val, (7,8) dropped, 7 train;
    #            3DLoMatch (0,3)..(6,9): (5,8) and (6,9) dropped, 5 train, none val
    assert len(train) == 2 * (7 + 5) and len(val) == 2 * 1 and dropped == 2 * (1 + 2)
    assert {r.scene for r in train + val} == {"s1", "s2"}
    assert all(r.i < 8 and r.j < 8 for r in train) and all(r.i >= 8 and r.j >= 8 for r in val)
    # the written lists read back as the same pairs and transforms
    counts = write_fold_lists(folds, root, tmp_path / "lists", ["A", ALL_SCENES])
    assert counts["A"]["train"] == len(train) and counts[ALL_SCENES]["scenes"] == ["s0", "s1", "s2"]
    back = load_pair_list(tmp_path / "lists" / "A_train.pkl")
    assert [(r.scene, r.i, r.j) for r in back] == [(r.scene, r.i, r.j) for r in train]
    for a, b in zip(back, train):
        np.testing.assert_allclose(a.transform, b.transform, atol=1e-12)
        assert a.src_path == f"{a.scene}/cloud_bin_{a.j}.pth"


@pytest.mark.parametrize("changes, match", [
    ({"folds": {"A": ["s0"], "B": ["s0"]}}, "in folds 'A' and 'B'"),
    ({"folds": {"A": ["s0"]}}, "two or more"),
    ({"val_fraction": 0.7}, "val_fraction"),
    ({"splits": []}, "splits"),
    ({"extra": 1}, "exactly the keys"),
])
def test_bad_folds_files_are_refused(tmp_path, changes, match):
    with pytest.raises(ValueError, match=match):
        load_folds(_folds_file(tmp_path, **changes))


def test_unknown_fold_and_missing_scene_are_refused(tmp_path):
    root = _tiny_root(tmp_path, scenes=("s0", "s1"))
    folds = load_folds(_folds_file(tmp_path))
    with pytest.raises(ValueError, match="unknown fold 'C'"):
        training_pairs(folds, "C", root)
    with pytest.raises(ValueError, match="s2"):
        training_pairs(folds, "A", root)
    with pytest.raises(ValueError, match="in no fold"):
        folds.fold_of("elsewhere")


def test_shipped_folds_cover_the_official_scenes_in_two_balanced_halves():
    shared = shared_3dmatch()
    if not (shared / "benchmarks" / "3DMatch").is_dir():
        pytest.skip("../shared/data/3dmatch (the official benchmark lists) is not here")
    folds = load_folds(REPO / "configs" / "real_folds.yaml")
    bench = shared / "benchmarks"
    assert sorted(s for f in folds.folds.values() for s in f) == list_scenes(bench, "3DMatch")
    pairs = {name: 0 for name in folds.folds}
    for split in folds.splits:
        for rec in load_benchmark(bench, split):
            pairs[folds.fold_of(rec.scene)] += 1
    assert sum(pairs.values()) == 1623 + 1781
    assert max(pairs.values()) - min(pairs.values()) < 0.05 * sum(pairs.values())


@pytest.mark.parametrize("fold", ["A", "B"])
def test_fold_training_configs_train_the_shipped_model_on_their_own_lists(fold):
    """configs/real_fold_<F>.yaml: the full-rotation config's model (so a fine-tune from the
    shipped checkpoint loads), fold F's lists, its own out folder."""
    from rgm_scene.config import load_config

    cfg = load_config(REPO / "configs" / f"real_fold_{fold}.yaml")
    so3 = load_config(REPO / "configs" / "synthmatch_so3.yaml")
    assert cfg.backbone == so3.backbone and cfg.head == so3.head and cfg.loss == so3.loss
    assert cfg.data.augment == so3.data.augment and cfg.data.augment.rotation_sampling == "so3"
    assert (cfg.data.train_list, cfg.data.val_list) == (f"data/real_folds/{fold}_train.pkl",
                                                        f"data/real_folds/{fold}_val.pkl")
    assert cfg.train.out_dir == f"training/real_fold_{fold}"
    assert cfg.train.init_from == "rgm_scene/checkpoints/synthmatch_w16.pt" and cfg.train.val_rotated
    folds = load_folds(REPO / "configs" / "real_folds.yaml")
    assert fold in folds.folds


@pytest.mark.parametrize("fold", ["A", "B"])
def test_fifteen_degree_fold_configs_differ_only_in_augmentation_and_schedule(fold):
    import dataclasses

    from rgm_scene.config import load_config

    base = load_config(REPO / "configs" / f"real_fold_{fold}.yaml")
    rot15 = load_config(REPO / "configs" / f"real_fold_{fold}_rot15.yaml")
    shipped_aug = load_config(REPO / "configs" / "synthmatch.yaml").data.augment
    assert rot15.data.augment == shipped_aug and shipped_aug.rotation_deg == 15.0
    assert dataclasses.replace(rot15.data, augment=base.data.augment) == base.data
    assert rot15.backbone == base.backbone and rot15.head == base.head and rot15.loss == base.loss
    same = {"epochs", "milestones", "out_dir"}
    assert {k: v for k, v in dataclasses.asdict(rot15.train).items() if k not in same} == \
        {k: v for k, v in dataclasses.asdict(base.train).items() if k not in same}
    assert rot15.train.out_dir == f"training/real_fold_{fold}_rot15"


def test_all_scenes_config_is_the_fold_recipe_on_every_scene():
    import dataclasses

    from rgm_scene.config import load_config

    fold = load_config(REPO / "configs" / "real_fold_A_rot15.yaml")
    every = load_config(REPO / "configs" / "real_all_rot15.yaml")
    assert (every.data.train_list, every.data.val_list) == (f"data/real_folds/{ALL_SCENES}_train.pkl",
                                                            f"data/real_folds/{ALL_SCENES}_val.pkl")
    assert dataclasses.replace(every.data, train_list=fold.data.train_list, val_list=fold.data.val_list) == fold.data
    assert every.backbone == fold.backbone and every.head == fold.head and every.loss == fold.loss
    differ = {"out_dir", "val_max_pairs", "val_rotated"}
    assert {k: v for k, v in dataclasses.asdict(every.train).items() if k not in differ} == \
        {k: v for k, v in dataclasses.asdict(fold.train).items() if k not in differ}


def test_all_scenes_w32_config_is_the_w32_fold_recipe_on_every_scene():
    import dataclasses

    from rgm_scene.config import load_config

    fold = load_config(REPO / "configs" / "real_fold_A_w32.yaml")
    every = load_config(REPO / "configs" / "real_all_w32.yaml")
    old = load_config(REPO / "configs" / "real_all_rot15.yaml")
    assert every.data == old.data and every.train.out_dir == "training/real_all_w32"
    assert every.backbone == fold.backbone and every.head == fold.head and every.loss == fold.loss
    assert every.train.init_from == fold.train.init_from == "rgm_scene/checkpoints/synthmatch.pt"
    assert dataclasses.replace(every.train, out_dir=old.train.out_dir, init_from=old.train.init_from) == old.train
