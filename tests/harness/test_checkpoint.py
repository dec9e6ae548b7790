"""Checkpoints: atomic writes, weights_only loading, clear errors for corrupt or mismatched files."""

import hashlib
from pathlib import Path

import pytest
import torch

from rgm_scene.checkpoint import (CheckpointError, load_checkpoint, load_model_weights,
                                  save_checkpoint)

# The checkpoint shipped until SynthMatch 2 (trained before the rpm slack and the newer config keys):
# what a user's old file looks like, so the legacy loading stays tested after the shipped one changed.
LEGACY_CHECKPOINT = Path(__file__).resolve().parents[1] / "data" / "legacy_synthmatch_v1.pt"


def test_round_trip_and_no_temp_left(tmp_path):
    model = torch.nn.Linear(3, 2)
    save_checkpoint(tmp_path / "a.pt", {"model": model.state_dict(), "config": {"x": 1}, "step": 5})
    ckpt = load_checkpoint(tmp_path / "a.pt")
    assert ckpt["step"] == 5
    other = torch.nn.Linear(3, 2)
    load_model_weights(other, ckpt)
    assert torch.equal(other.weight, model.weight)
    assert [p.name for p in tmp_path.iterdir()] == ["a.pt"]


def test_corrupt_file(tmp_path):
    model = torch.nn.Linear(3, 2)
    save_checkpoint(tmp_path / "a.pt", {"model": model.state_dict(), "config": {}})
    data = (tmp_path / "a.pt").read_bytes()
    (tmp_path / "b.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(tmp_path / "b.pt")


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "none.pt")


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_pickled_code_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": "rgm-scene-checkpoint-v1", "model": {}, "config": {}, "x": _Evil()}, path)
    with pytest.raises(CheckpointError, match="corrupt or not a safe"):
        load_checkpoint(path)


def test_foreign_and_mismatched(tmp_path):
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not an rgm-scene checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    save_checkpoint(tmp_path / "a.pt", {"model": torch.nn.Linear(3, 2).state_dict(), "config": {}})
    ckpt = load_checkpoint(tmp_path / "a.pt")
    with pytest.raises(CheckpointError, match="weight"):
        load_model_weights(torch.nn.Linear(4, 2), ckpt, "a.pt")
    with pytest.raises(CheckpointError, match="missing"):
        load_model_weights(torch.nn.Sequential(torch.nn.Linear(3, 2)), ckpt, "a.pt")


def test_upgrade_legacy_fills_only_missing_keys():
    from rgm_scene.config import LEGACY_DEFAULTS, upgrade_legacy

    old = {"head": {"in_dim": 16}, "loss": {"type": "ce", "ignore_radius": 0.2}}
    new = upgrade_legacy(old)
    assert new["head"] == {"in_dim": 16, "sinkhorn_slack": "ot"}
    assert new["loss"] == {"type": "ce", "ignore_radius": 0.2, "supervise_slack": True}
    assert new["matching"] == {"min_score": 0.0}
    assert new["backbone"] == {"local_frames": False, "frame_context_sigma": 0.5, "frame_axes": "xyz"}
    assert new["train"] == {"keep_epoch_weights": False}
    assert old == {"head": {"in_dim": 16}, "loss": {"type": "ce", "ignore_radius": 0.2}}, "input changed"
    assert set(LEGACY_DEFAULTS) == {"head", "loss", "matching", "backbone", "train"}


def test_stored_config_without_new_keys_loads_with_legacy_behaviour():
    from rgm_scene.checkpoint import config_from_checkpoint
    from rgm_scene.config import Config, to_dict

    stored = to_dict(Config())
    del stored["head"]["sinkhorn_slack"], stored["loss"]["supervise_slack"]
    del stored["loss"]["ignore_radius"], stored["matching"]["min_score"]
    del stored["backbone"]["local_frames"], stored["train"]["keep_epoch_weights"]
    cfg = config_from_checkpoint({"config": stored})
    assert (cfg.head.sinkhorn_slack, cfg.loss.supervise_slack, cfg.loss.ignore_radius,
            cfg.matching.min_score) == ("ot", True, 0.0, 0.0)
    assert (cfg.backbone.local_frames, cfg.train.keep_epoch_weights) == (False, False)
    # A config that has the keys (every checkpoint written from now on) keeps its values.
    cfg = config_from_checkpoint({"config": to_dict(Config())})
    assert (cfg.head.sinkhorn_slack, cfg.loss.supervise_slack) == ("rpm", False)


def test_stored_config_without_neighbor_backend_loads_as_auto():
    # Before the key, pyramids were always searched with Numba on CPU; "auto" does exactly that for
    # a CPU model and gives the same tables elsewhere, so the default needs no LEGACY_DEFAULTS entry.
    from rgm_scene.checkpoint import config_from_checkpoint
    from rgm_scene.config import Config, to_dict

    stored = to_dict(Config())
    del stored["backbone"]["neighbor_backend"]
    assert config_from_checkpoint({"config": stored}).backbone.neighbor_backend == "auto"
    from rgm_scene.checkpoint import load_checkpoint
    assert "neighbor_backend" not in load_checkpoint(LEGACY_CHECKPOINT)["config"]["backbone"]


def test_legacy_checkpoint_head_output_unchanged():
    # Frozen at commit 08b8a94 (before the rpm slack existed) with this exact input: the checkpoint
    # shipped until SynthMatch 2 (kept as a test fixture) must still load as the 'ot' head and give
    # the same C~ and Soft2Hard pairs.
    from rgm_scene.checkpoint import load_model
    from rgm_scene.matching import soft2hard

    path = LEGACY_CHECKPOINT
    model, cfg, _, sha256 = load_model(path, "cpu")
    assert sha256 == hashlib.sha256(Path(path).read_bytes()).hexdigest()
    assert cfg.head.sinkhorn_slack == "ot" and cfg.loss.supervise_slack and cfg.matching.min_score == 0.0
    g = torch.Generator().manual_seed(0)
    fx = torch.randn(1, 40, 128, generator=g)
    fy = torch.randn(1, 35, 128, generator=g)
    fy[0, :30] = fx[0, 5:35] + 0.1 * torch.randn(30, 128, generator=g)
    with torch.no_grad():
        C = model.eval().head(fx, fy)["C"][0].double()
    close = dict(rtol=1e-4, atol=1e-7)
    assert torch.allclose(C[:4, 35], torch.tensor([0.8137320876, 0.6676397920, 0.8648771048, 0.5202510357],
                                                  dtype=torch.float64), **close)
    assert torch.allclose(C[40, :4], torch.tensor([0.3629258871, 0.1014290079, 0.7316814661, 0.0607787557],
                                                  dtype=torch.float64), **close)
    assert torch.allclose(C[3, :4], torch.tensor([7.0302009583e-02, 5.2457569836e-05, 2.6397001420e-05,
                                                  2.6698026340e-03], dtype=torch.float64), **close)
    assert abs(C[:40, :35].sum().item() - 20.147463256973452) < 1e-3
    src, tgt, scores = soft2hard(C[:40, :35], 0.7)
    assert src.tolist() == [16, 13, 6, 33, 28, 26, 8, 17, 9]
    assert tgt.tolist() == [11, 8, 1, 28, 23, 21, 3, 12, 4]
    assert abs(scores[0] - 0.8960694074630737) < 1e-5


def test_saved_file_has_the_umask_mode_not_mkstemps_0600(tmp_path):
    import os
    import stat

    old = os.umask(0o022)
    try:
        save_checkpoint(tmp_path / "a.pt", {"model": {}, "config": {}})
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.pt").stat().st_mode) == 0o644
