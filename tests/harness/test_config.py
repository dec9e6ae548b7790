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
    assert cfg.matching.icp_distances == default_icp_distances(cfg.data.voxel_size)
    assert cfg.matching.icp_distances[-1] == pytest.approx(0.5 * cfg.data.voxel_size)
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
                                         ("matching", "refine"), ("matching", "icp_distances"),
                                         ("matching", "icp_max_iteration"), ("backbone", "neighbor_backend")])
def test_new_keys_are_required_in_yaml(tmp_path, section, key):
    # The legacy values fill in only for stored checkpoint configs, never for a YAML file.
    d = _base()
    del d[section][key]
    with pytest.raises(ConfigError, match=f"{section}.{key}"):
        load_config(_write(tmp_path, d))


@pytest.mark.parametrize("section,key,value", [("head", "sinkhorn_slack", "dustbin"),
                                               ("loss", "ignore_radius", -0.1),
                                               ("loss", "supervise_slack", "yes"),
                                               ("matching", "min_score", 1.0),
                                               ("matching", "min_score", -0.01),
                                               ("matching", "refine", "gicp"),
                                               ("matching", "refine", True),
                                               ("matching", "icp_distances", []),
                                               ("matching", "icp_distances", [0.1, -0.05]),
                                               ("matching", "icp_distances", [0.05, 0.1]),
                                               ("matching", "icp_distances", 0.1),
                                               ("matching", "icp_max_iteration", 0),
                                               ("backbone", "neighbor_backend", "cuda"),
                                               ("backbone", "neighbor_backend", None)])
def test_new_keys_are_validated(tmp_path, section, key, value):
    d = _base()
    d[section][key] = value
    with pytest.raises(ConfigError, match=f"{section}.{key}") as err:
        load_config(_write(tmp_path, d))
    assert "\n" not in str(err.value)


def test_stored_config_without_icp_keys_gets_distances_for_its_voxel():
    # Checkpoints predate refinement: their ICP distances follow their own voxel, not 0.025 m.
    from rgm_scene.checkpoint import config_from_checkpoint
    from rgm_scene.config import Config, to_dict

    stored = to_dict(Config())
    stored["data"]["voxel_size"] = 0.05
    for key in ("refine", "icp_distances", "icp_max_iteration"):
        del stored["matching"][key]
    cfg = config_from_checkpoint({"config": stored})
    assert cfg.matching.refine == "none" and cfg.matching.icp_distances == [0.1, 0.05, 0.025]
    stored["matching"]["icp_distances"] = [0.2]
    assert config_from_checkpoint({"config": stored}).matching.icp_distances == [0.2]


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
