"""Typed config: the shipped YAML files load; unknown, missing and ill-typed keys are errors."""
from pathlib import Path

import pytest
import yaml

from rgm_scene.config import ConfigError, default_icp_distances, load_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize("name", ["3dmatch.yaml", "synthmatch.yaml"])
def test_shipped_configs_load(name):
    cfg = load_config(CONFIGS / name)
    assert cfg.matching.tau == 0.7
    assert cfg.head.in_dim == cfg.backbone.final_feats_dim
    # The paper's slack and loss scope are the defaults of both shipped configs.
    assert cfg.head.sinkhorn_slack == "rpm" and cfg.loss.supervise_slack is False
    assert cfg.matching.min_score == 0.0
    assert 0.0 <= cfg.loss.ignore_radius <= cfg.loss.gt_match_radius
    # Refinement is off by default (the paper's protocol); its distances follow the config's voxel.
    assert cfg.matching.refine == "none"
    assert cfg.matching.icp_distance_voxels == [2.0, 1.0, 0.5]
    assert cfg.icp_distances() == default_icp_distances(cfg.data.voxel_size)
    assert cfg.icp_distances()[-1] == pytest.approx(0.5 * cfg.data.voxel_size)
    assert cfg.data.voxel_size == cfg.backbone.first_subsampling_dl
    assert cfg.backbone.neighbor_backend == "auto"  # Numba for a CPU model, the GPU beside a CUDA one


def test_paper_settings():
    cfg = load_config(CONFIGS / "3dmatch.yaml")
    assert cfg.backbone.final_feats_dim == 528
    assert cfg.backbone.num_kernel_points == 15
    assert (cfg.loss.type, cfg.loss.alpha, cfg.loss.gamma) == ("focal", 0.25, 2.0)
    assert cfg.loss.feature_weight == 0.0  # the paper supervises only the final C~
    assert cfg.head.num_blocks == 2 and cfg.head.num_heads == 4
    assert cfg.matching.test_time_iterations == 2


def _write(tmp_path, data):
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _base():
    return yaml.safe_load((CONFIGS / "synthmatch.yaml").read_text())


def test_unknown_key_named(tmp_path):
    d = _base()
    d["loss"]["tpye"] = "ce"
    with pytest.raises(ConfigError, match="loss.tpye"):
        load_config(_write(tmp_path, d))


def test_missing_key_named(tmp_path):
    d = _base()
    del d["matching"]["tau"]
    with pytest.raises(ConfigError, match="matching.tau"):
        load_config(_write(tmp_path, d))


@pytest.mark.parametrize("bad", [1.0, 1.5, -0.1, float("nan"), float("inf"), "0.5", True, None])
def test_one_tau_rule_with_one_message(tmp_path, bad):
    """The config, the CLI, the benchmark request and soft2hard refuse the same taus with the same words."""
    import argparse

    import numpy as np

    from rgm_scene.benchmark import BenchmarkRequest
    from rgm_scene.cli import unit_interval
    from rgm_scene.config import Config, check_tau
    from rgm_scene.matching import soft2hard

    rule = r"must be a number in \[0, 1\), got "
    with pytest.raises(ValueError, match="^tau " + rule):
        check_tau(bad)
    cfg = Config()
    cfg.matching.tau = bad
    with pytest.raises(ConfigError, match="'matching.tau' " + rule):
        cfg.validate()
    if bad is not None:   # a request's None is the config's tau
        with pytest.raises(ValueError, match="^tau " + rule):
            BenchmarkRequest("Synth3DMatch", tmp_path, tmp_path / "out", tau=bad).validate()
    with pytest.raises(ValueError, match="soft2hard: tau " + rule):
        soft2hard(np.eye(3), bad)
    if isinstance(bad, float):
        with pytest.raises(argparse.ArgumentTypeError, match="^tau " + rule):
            unit_interval(str(bad))
    assert not (tmp_path / "out").exists()
    for good in (0, 0.0, 0.7, np.float32(0.5), 0.999):
        assert check_tau(good) == float(good)


def test_wrong_type_and_value(tmp_path):
    d = _base()
    d["train"]["epochs"] = "ten"
    with pytest.raises(ConfigError, match="train.epochs"):
        load_config(_write(tmp_path, d))
    d = _base()
    d["loss"]["type"] = "hinge"
    with pytest.raises(ConfigError, match="loss.type"):
        load_config(_write(tmp_path, d))
    d = _base()
    d["head"]["in_dim"] = 64
    with pytest.raises(ConfigError, match="head.in_dim"):
        load_config(_write(tmp_path, d))
    d = _base()
    d["loss"]["feature_weight"] = -1.0
    with pytest.raises(ConfigError, match="loss.feature_weight"):
        load_config(_write(tmp_path, d))


@pytest.mark.parametrize("section,key", [("head", "sinkhorn_slack"), ("loss", "supervise_slack"),
                                         ("loss", "ignore_radius"), ("matching", "min_score"),
                                         ("matching", "refine"), ("matching", "icp_distance_voxels"),
                                         ("matching", "icp_max_iteration"), ("backbone", "neighbor_backend"),
                                         ("backbone", "local_frames"), ("backbone", "frame_context_sigma"),
                                         ("backbone", "frame_axes")])
def test_new_keys_are_required_in_yaml(tmp_path, section, key):
    # The legacy values fill in only for stored checkpoint configs, never for a YAML file.
    d = _base()
    del d[section][key]
    with pytest.raises(ConfigError, match=f"{section}.{key}"):
        load_config(_write(tmp_path, d))


@pytest.mark.parametrize("section,key,value", [("head", "sinkhorn_slack", "dustbin"),
                                               ("backbone", "frame_axes", "cylinder"),
                                               ("loss", "ignore_radius", -0.1),
                                               ("loss", "supervise_slack", "yes"),
                                               ("matching", "min_score", 1.0),
                                               ("matching", "min_score", -0.01),
                                               ("matching", "refine", "gicp"),
                                               ("matching", "refine", True),
                                               ("matching", "icp_distance_voxels", []),
                                               ("matching", "icp_distance_voxels", [2, -1]),
                                               ("matching", "icp_distance_voxels", [1, 2]),
                                               ("matching", "icp_distance_voxels", 2),
                                               ("matching", "icp_distance_voxels", [2, float("nan")]),
                                               ("matching", "icp_max_iteration", 0),
                                               ("backbone", "neighbor_backend", "cuda"),
                                               ("backbone", "neighbor_backend", None)])
def test_new_keys_are_validated(tmp_path, section, key, value):
    d = _base()
    d[section][key] = value
    with pytest.raises(ConfigError, match=f"{section}.{key}") as err:
        load_config(_write(tmp_path, d))
    assert "\n" not in str(err.value)


def _stored(voxel: float) -> dict:
    from rgm_scene.config import Config, to_dict

    stored = to_dict(Config())
    stored["data"]["voxel_size"] = stored["backbone"]["first_subsampling_dl"] = voxel
    return stored


def test_stored_config_without_icp_keys_gets_distances_for_its_voxel():
    # Checkpoints predate refinement: their ICP distances follow their own voxel, not 0.025 m.
    from rgm_scene.checkpoint import config_from_checkpoint

    stored = _stored(0.05)
    for key in ("refine", "icp_distance_voxels", "icp_max_iteration"):
        del stored["matching"][key]
    cfg = config_from_checkpoint({"config": stored})
    assert cfg.matching.refine == "none" and cfg.icp_distances() == [0.1, 0.05, 0.025]


@pytest.mark.parametrize("voxel,metres", [(0.05, [0.1, 0.05, 0.025]), (0.025, [0.05, 0.025, 0.0125]),
                                          (0.05, [0.3, 0.15, 0.075]), (0.05, [0.2]), (0.04, [0.13, 0.07])])
def test_stored_icp_distances_in_metres_become_voxels_with_the_same_distances(voxel, metres):
    # Checkpoints written while the schedule was in metres (the shipped one: 0.1, 0.05, 0.025 m at
    # 0.05 m) read as voxels and give back exactly the metres they stored.
    from rgm_scene.checkpoint import config_from_checkpoint

    stored = _stored(voxel)
    del stored["matching"]["icp_distance_voxels"]
    stored["matching"]["icp_distances"] = list(metres)
    cfg = config_from_checkpoint({"config": stored})
    assert cfg.icp_distances() == metres
    assert cfg.matching.icp_distance_voxels == pytest.approx([d / voxel for d in metres], rel=1e-12)
    assert stored["matching"]["icp_distances"] == metres   # the caller's dict is left as it was


def test_stored_config_with_both_icp_keys_is_refused():
    from rgm_scene.checkpoint import CheckpointError, config_from_checkpoint

    stored = _stored(0.05)
    stored["matching"]["icp_distances"] = [0.1]
    with pytest.raises(CheckpointError, match="icp_distances.*icp_distance_voxels"):
        config_from_checkpoint({"config": stored})


def test_yaml_with_the_old_icp_key_is_refused_naming_the_new_one(tmp_path):
    d = _base()
    d["matching"]["icp_distances"] = d["matching"].pop("icp_distance_voxels")
    with pytest.raises(ConfigError, match="icp_distances .*icp_distance_voxels") as err:
        load_config(_write(tmp_path, d))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("key,value", [("data.voxel_size", 0.025), ("backbone.first_subsampling_dl", 0.025)])
def test_a_config_that_splits_the_voxel_is_refused_naming_both_keys(tmp_path, key, value):
    d = _base()   # configs/synthmatch.yaml: 0.05 m for both
    section, name = key.split(".")
    d[section][name] = value
    with pytest.raises(ConfigError) as err:
        load_config(_write(tmp_path, d))
    assert "data.voxel_size" in str(err.value) and "backbone.first_subsampling_dl" in str(err.value)
    # FPFH keeps its own voxel: the same file drives an FPFH benchmark
    assert load_config(_write(tmp_path, d), rgm=False).data.voxel_size == d["data"]["voxel_size"]


def test_the_benchmark_refuses_a_config_whose_voxel_differs_from_the_checkpoints():
    # configs/3dmatch.yaml is consistent on its own (0.025 m) but the shipped model's pyramid starts at 0.05 m
    from rgm_scene.checkpoint import config_from_checkpoint, load_checkpoint
    from rgm_scene.benchmark.run import with_settings_of
    from rgm_scene.paths import default_checkpoint

    ckpt_cfg = config_from_checkpoint(load_checkpoint(default_checkpoint()))
    with pytest.raises(ConfigError, match="data.voxel_size .*backbone.first_subsampling_dl.*checkpoint"):
        with_settings_of(ckpt_cfg, load_config(CONFIGS / "3dmatch.yaml"))
    same = with_settings_of(ckpt_cfg, load_config(CONFIGS / "synthmatch.yaml"))
    assert same.data.voxel_size == same.backbone.first_subsampling_dl == 0.05


def test_rgm_benchmark_refuses_the_split_voxel_in_one_line_before_touching_the_out_folder(tmp_path, capsys):
    from rgm_scene.cli import benchmark_main

    import numpy as np

    from rgm_scene.data.gt_files import write_gt_info, write_gt_log

    data = tmp_path / "data"
    scene = data / "Synth3DMatch" / "s"
    scene.mkdir(parents=True)
    write_gt_log(scene / "gt.log", [(0, 2, 3, np.eye(4))])
    write_gt_info(scene / "gt.info", [(0, 2, 3, np.eye(6))])
    with pytest.raises(SystemExit) as stop:
        benchmark_main(["--split", "Synth3DMatch", "--data-root", str(data), "--config", str(CONFIGS / "3dmatch.yaml"),
                        "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert stop.value.code == 1 and len(err.splitlines()) == 1
    assert "data.voxel_size (0.025 m)" in err and "backbone.first_subsampling_dl (0.05 m)" in err
    assert not (tmp_path / "out").exists()


def test_shipped_and_legacy_checkpoints_keep_their_icp_distances():
    from rgm_scene.checkpoint import config_from_checkpoint, load_checkpoint
    from rgm_scene.paths import default_checkpoint

    REPO = CONFIGS.parent
    for path in (default_checkpoint(), REPO / "tests" / "data" / "legacy_synthmatch_v1.pt"):
        ckpt = load_checkpoint(path)
        stored = ckpt["config"]["matching"].get("icp_distances")
        cfg = config_from_checkpoint(ckpt, path)
        # the shipped one stored metres; the legacy one predates ICP (its voxel's default rule)
        assert cfg.icp_distances() == (stored if stored is not None else [0.1, 0.05, 0.025]), path


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")


def test_overrides_from_section_key_value(tmp_path):
    from rgm_scene.config import parse_overrides

    path = _write(tmp_path, _base())
    sets = parse_overrides(["loss.ignore_radius=0", "head.sinkhorn_slack=ot", "data.augment.noise_std=0.01",
                            "matching.num_corr=[100, 200]", "train.grad_clip=null"])
    assert sets == {"loss": {"ignore_radius": 0}, "head": {"sinkhorn_slack": "ot"},
                    "data": {"augment": {"noise_std": 0.01}}, "matching": {"num_corr": [100, 200]},
                    "train": {"grad_clip": None}}
    cfg = load_config(path, sets)
    assert cfg.loss.ignore_radius == 0.0 and isinstance(cfg.loss.ignore_radius, float)
    assert cfg.head.sinkhorn_slack == "ot" and cfg.matching.num_corr == [100, 200] and cfg.train.grad_clip is None
    # a nested override keeps the section's other keys
    assert cfg.data.augment.noise_std == 0.01 and cfg.data.augment.rotation_deg == _base()["data"]["augment"]["rotation_deg"]
    for bad, message in (("loss.ignore_radiu=0", "loss.ignore_radiu"), ("loss.ignore_radius=far", "must be a number"),
                         ("ignore_radius=0", "section.key=value"), ("loss.gamma", "section.key=value")):
        with pytest.raises(ConfigError, match=message):
            load_config(path, parse_overrides([bad]))


# --- base: a config file that names the file it changes ---------------------------------------------

def test_base_chain_is_the_base_with_the_variants_keys(tmp_path):
    """A two-level chain gives exactly what load_config's overrides give on the root file: nested
    keys merge (data.augment keeps its other keys), a list replaces a list."""
    from rgm_scene.config import to_dict

    (tmp_path / "root.yaml").write_text((CONFIGS / "synthmatch.yaml").read_text())
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "mid.yaml").write_text(
        "base: ../root.yaml\nmatching:\n  tau: 0.5\ndata:\n  augment:\n    noise_std: 0.0\n")
    (tmp_path / "sub" / "leaf.yaml").write_text("base: mid.yaml\ntrain:\n  milestones: [3]\n")
    got = load_config(tmp_path / "sub" / "leaf.yaml")
    want = load_config(CONFIGS / "synthmatch.yaml", overrides={
        "matching": {"tau": 0.5}, "data": {"augment": {"noise_std": 0.0}}, "train": {"milestones": [3]}})
    assert to_dict(got) == to_dict(want)
    assert got.data.augment.rotation_deg == 15.0 and got.matching.tau == 0.5


def test_base_variant_keys_are_still_checked(tmp_path):
    (tmp_path / "root.yaml").write_text((CONFIGS / "synthmatch.yaml").read_text())
    (tmp_path / "v.yaml").write_text("base: root.yaml\nloss:\n  tpye: ce\n")
    with pytest.raises(ConfigError, match=r"v\.yaml: unknown config key 'loss\.tpye'"):
        load_config(tmp_path / "v.yaml")


@pytest.mark.parametrize("text, words", [
    ("base: nowhere.yaml\n", r"v\.yaml: base config file not found: .*nowhere\.yaml"),
    ("base: 3\n", r"v\.yaml: base must be the path of another config file .*got 3"),
    ("base: ''\n", r"v\.yaml: base must be the path of another config file"),
    ("base: [a.yaml]\n", r"v\.yaml: base must be the path of another config file"),
    ("base: v.yaml\n", r"v\.yaml: base v\.yaml leads back to v\.yaml \(a cycle\)"),
    ("base: w.yaml\n", r"w\.yaml: base v\.yaml leads back to v\.yaml \(a cycle\)"),
])
def test_bad_base_is_a_one_line_error(tmp_path, text, words):
    (tmp_path / "v.yaml").write_text(text)
    (tmp_path / "w.yaml").write_text("base: v.yaml\n")
    with pytest.raises(ConfigError, match=words) as err:
        load_config(tmp_path / "v.yaml")
    assert "\n" not in str(err.value)


def test_shipped_variants_state_only_what_they_change():
    """Each shipped config with a base sets only keys whose value differs from its base's, so the
    file reads as the list of its differences (a copied key that matches the base is noise)."""
    from rgm_scene.config import flat_keys, read_config_dict

    files = {p: yaml.safe_load(p.read_text()) or {} for p in sorted(CONFIGS.glob("*.yaml"))}
    variants = {p: own for p, own in files.items() if "base" in own}
    assert len(variants) >= 10
    for path, own in variants.items():
        base = flat_keys(read_config_dict(path.parent / own.pop("base")))
        for key, value in flat_keys(own).items():
            assert key in base, f"{path.name}: {key} is not a key of its base"
            assert value != base[key], f"{path.name}: {key} = {value!r} is its base's value already"
        load_config(path)


def test_checkpoints_before_local_frames_load_without_them():
    """The shipped checkpoints predate backbone.local_frames: they load as the plain KPConv they were
    trained with (a network in local frames would read their weights wrongly)."""
    from rgm_scene.checkpoint import config_from_checkpoint, load_checkpoint
    from rgm_scene.paths import default_checkpoint

    path = default_checkpoint()
    ckpt = load_checkpoint(path)
    assert "local_frames" not in ckpt["config"]["backbone"]
    assert config_from_checkpoint(ckpt, path).backbone.local_frames is False
