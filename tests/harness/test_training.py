"""Training: the loss goes down, resume replays the same steps, DDP keeps replicas equal."""
import json
import os
from pathlib import Path
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from harness_utils import make_tiny_data, tiny_config_file
from rgm_scene.checkpoint import load_checkpoint
from rgm_scene.config import load_config
from rgm_scene.train import train


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return make_tiny_data(tmp_path_factory.mktemp("synth"))


def _mean_loss(model, cfg):
    """Mean matching loss over every training pair (no augmentation), in eval mode."""
    from rgm_scene.network import collate_pairs
    from rgm_scene.loss import batch_targets
    from rgm_scene.train import _datasets
    from rgm_scene.loss import matching_loss

    dataset, _ = _datasets(cfg)
    model.eval()
    losses = []
    with torch.no_grad():
        for i in range(len(dataset)):
            batch = collate_pairs([dataset[i]], cfg)
            out = model(batch)
            gt, valid, _ = batch_targets(out, batch.transforms, cfg.loss.gt_match_radius, cfg.loss.ignore_radius)
            losses.append(float(matching_loss(out["log_C"][-1], gt, cfg.loss, valid_mask=valid)))
    return sum(losses) / len(losses)


def test_loss_decreases(tiny_root, tmp_path):
    from rgm_scene.network import RGMNetwork

    cfg = load_config(tiny_config_file(tmp_path, tiny_root, train={"epochs": 5, "max_steps_per_epoch": 3}))
    torch.manual_seed(cfg.train.seed)  # the initial weights train() starts from
    before = _mean_loss(RGMNetwork(cfg), cfg)
    res = train(cfg, progress=False, log=lambda *_: None)
    trained = RGMNetwork(cfg)
    trained.load_state_dict(load_checkpoint(tmp_path / "train" / "last.pt")["model"])
    after = _mean_loss(trained, cfg)
    # The paper's loss covers the real entries only, so the first steps cannot lower it by moving
    # mass into the slack, as the old slack-supervised loss did (that gave > 10 % here); these 15
    # steps of a tiny model lower it by about 1.5 % (measured 0.3879 -> 0.3821), a run without
    # a working gradient would give 0 %.
    assert after < 0.99 * before, (before, after)
    assert len(res["history"]) == 5 and res["step"] == 15
    assert (tmp_path / "train" / "train_log.jsonl").read_text().count("\n") == 5
    assert "val_RR" in res["history"][-1]
    assert cfg.loss.feature_weight > 0 and res["history"][-1]["feature_loss"] > 0
    assert 0.0 <= res["history"][-1]["val_feature_top1"] <= 1.0
    # best.pt: the resumable state saved at the epoch of the lowest val_loss
    losses = [r["val_loss"] for r in res["history"]]
    k = losses.index(min(losses))
    best = load_checkpoint(tmp_path / "train" / "best.pt")
    assert best["epoch"] == k + 1 and "optimizer" in best
    assert [r["val_loss"] for r in best["history"]] == losses[:k + 1]   # (rows hold NaN: compare the losses)
    if k == len(losses) - 1:
        assert all(torch.equal(v, trained.state_dict()[n]) for n, v in best["model"].items())


def test_best_epoch_is_the_strictly_lowest_finite_val_loss(tmp_path):
    from rgm_scene.train import is_best_epoch, prepare_out_dir

    rows = lambda *v: [{"val_loss": x} for x in v]
    assert is_best_epoch(rows(0.5)) and is_best_epoch(rows(0.5, 0.4)) and is_best_epoch(rows(0.5, float("nan"), 0.4))
    assert not is_best_epoch(rows(0.4, 0.5)) and not is_best_epoch(rows(0.4, 0.4))
    assert not is_best_epoch(rows(0.4, float("nan"))) and not is_best_epoch([{"loss": 0.1}]) and not is_best_epoch([])
    # a best.pt alone is an earlier run too: refused without --resume / --overwrite, removed by --overwrite
    (tmp_path / "best.pt").write_bytes(b"x")
    with pytest.raises(ValueError, match=r"holds an earlier run \(best.pt\)"):
        prepare_out_dir(tmp_path, resume=False, overwrite=False)
    prepare_out_dir(tmp_path, resume=False, overwrite=True)
    assert not (tmp_path / "best.pt").exists()


def _weights(path):
    return load_checkpoint(path)["model"]


def test_resume_matches_uninterrupted(tiny_root, tmp_path):
    full_dir, cut_dir = tmp_path / "full", tmp_path / "cut"
    full_dir.mkdir()
    cut_dir.mkdir()
    cfg_full = load_config(tiny_config_file(full_dir, tiny_root))
    train(cfg_full, progress=False, log=lambda *_: None)
    cfg_cut = load_config(tiny_config_file(cut_dir, tiny_root))
    # Stop after 3 of the 4 steps: inside the second epoch.
    train(cfg_cut, max_steps=3, progress=False, log=lambda *_: None)
    ckpt = load_checkpoint(cut_dir / "train" / "last.pt")
    assert (ckpt["epoch"], ckpt["batch_in_epoch"], ckpt["step"]) == (1, 1, 3)
    train(cfg_cut, resume=True, progress=False, log=lambda *_: None)
    a, b = _weights(full_dir / "train" / "last.pt"), _weights(cut_dir / "train" / "last.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_cpu_processes_keep_equal_weights(tiny_root, tmp_path):
    cfg = tiny_config_file(tmp_path, tiny_root, train={"epochs": 1, "max_steps_per_epoch": 2})
    dump = tmp_path / "ranks"
    # One thread per process: two ranks on a 2-core machine must not oversubscribe it.
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
           str(Path(__file__).with_name("ddp_train.py")), str(cfg), str(dump)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    w0 = torch.load(dump / "rank0.pt", weights_only=True)
    w1 = torch.load(dump / "rank1.pt", weights_only=True)
    assert w0.keys() == w1.keys()
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k
    # The two ranks trained on different pairs, so equality comes from the gradient all-reduce:
    # check that training moved the weights at all.
    from rgm_scene.network import RGMNetwork
    torch.manual_seed(load_config(cfg).train.seed)
    fresh = RGMNetwork(load_config(cfg)).state_dict()
    assert any(not torch.equal(fresh[k], w0[k]) for k in w0 if w0[k].is_floating_point())


def test_worker_count_does_not_change_training(tiny_root, tmp_path):
    """Pyramids built in spawned DataLoader workers give the weights of in-process building."""
    weights = {}
    for n in (0, 1):
        (tmp_path / str(n)).mkdir()
        cfg = load_config(tiny_config_file(tmp_path / str(n), tiny_root,
                                           train={"num_workers": n, "hard_match_every": 2}))
        res = train(cfg, max_steps=3, progress=False, log=lambda *_: None)
        weights[n] = res["state"].model.state_dict()
    for k in weights[0]:
        assert torch.equal(weights[0][k], weights[1][k]), k


def test_resume_continues_a_finished_run_and_refuses_another_config(tiny_root, tmp_path):
    quiet = dict(progress=False, log=lambda *_: None)
    cfg = load_config(tiny_config_file(tmp_path, tiny_root, train={"epochs": 1, "max_steps_per_epoch": 1}))
    train(cfg, **quiet)
    ckpt = tmp_path / "train" / "last.pt"
    before = ckpt.read_bytes()
    # a finished run resumed with the same config trains nothing and keeps its history
    res = train(cfg, resume=True, **quiet)
    assert res["step"] == 1 and len(res["history"]) == 1 and ckpt.read_bytes() == before
    # another loss is another run: refused, the checkpoint untouched
    ce = load_config(tiny_config_file(tmp_path, tiny_root, loss={"type": "ce", "alpha": 0.5, "gamma": 0.0},
                                      train={"epochs": 1, "max_steps_per_epoch": 1}))
    with pytest.raises(ValueError, match=r"another config \(loss.alpha: 0.25 -> 0.5; loss.gamma: 2.0 -> 0.0; "
                                         r"loss.type: 'focal' -> 'ce'\)"):
        train(ce, resume=True, **quiet)
    assert ckpt.read_bytes() == before
    # more epochs (or another device / worker count) continue the same run
    longer = load_config(tiny_config_file(tmp_path, tiny_root, train={"epochs": 2, "max_steps_per_epoch": 1}))
    res = train(longer, resume=True, **quiet)
    assert res["step"] == 2 and [r["epoch"] for r in res["history"]] == [0, 1]
    assert (tmp_path / "train" / "train_log.jsonl").read_text().count("\n") == 2


def test_a_mixed_in_training_set_joins_the_pairs_and_the_trained_scenes(tiny_root, tmp_path):
    """data.mix_root: the val pairs of the tiny root stand in for a second set (other scenes)."""
    from rgm_scene.config import ConfigError
    from rgm_scene.data.mixed import MixedPairs, mix_subset
    from rgm_scene.data.threedmatch import PairDataset, load_pair_list
    from rgm_scene.train import _datasets

    first, mix = (load_pair_list(tiny_root / f"{s}.pkl") for s in ("train", "val"))
    mixing = {"mix_root": str(tiny_root), "mix_list": str(tiny_root / "val.pkl")}
    cfg = load_config(tiny_config_file(tmp_path, tiny_root, data=mixing, train={"epochs": 1, "max_steps_per_epoch": 2}))
    train_set, val_set = _datasets(cfg)
    n = len(first)
    assert isinstance(train_set, MixedPairs) and len(train_set) == n + len(mix)
    assert len(val_set) == 1 and val_set.records[0].scene == mix[0].scene   # val: the first set's own val pairs
    alone = PairDataset(mix, tiny_root, voxel_size=cfg.data.voxel_size, augment=cfg.data.augment,
                        seed=cfg.train.seed + 1, max_points=cfg.data.max_points)
    got, want = train_set.item(n, 3), alone.item(0, 3)
    assert got["scene"] == mix[0].scene != first[0].scene and np.array_equal(got["src"], want["src"])
    assert train_set.item(0, 3)["scene"] == first[0].scene
    with pytest.raises(IndexError):
        train_set.item(len(train_set), 0)
    # the checkpoint records the scenes of both sets
    train(cfg, progress=False, log=lambda *_: None)
    assert load_checkpoint(tmp_path / "train" / "last.pt")["trained_scenes"] == sorted({first[0].scene, mix[0].scene})
    # a seeded subset sets the mix's share: the same pairs every time, in their own order
    sub = mix_subset(first + mix, 3, seed=0)
    assert sub == mix_subset(first + mix, 3, seed=0) and len(sub) == 3 and mix_subset(mix, None, 0) == mix
    order = [(r.scene, r.i, r.j) for r in first + mix]
    assert [order.index((r.scene, r.i, r.j)) for r in sub] == sorted(order.index((r.scene, r.i, r.j)) for r in sub)
    capped = load_config(tiny_config_file(tmp_path, tiny_root, data={**mixing, "mix_max_pairs": 1}))
    assert len(_datasets(capped)[0]) == n + 1
    # refused before any work: a mix list without its root, a bad size, a missing folder
    for bad, key in (({"mix_list": "x.pkl"}, "data.mix_list"), ({**mixing, "mix_max_pairs": 0}, "data.mix_max_pairs")):
        with pytest.raises(ConfigError, match=key):
            load_config(tiny_config_file(tmp_path, tiny_root, data=bad))
    gone = load_config(tiny_config_file(tmp_path, tiny_root, data={"mix_root": str(tmp_path / "none")}))
    with pytest.raises(FileNotFoundError, match="data root not found: .*none"):
        _datasets(gone)


def test_keep_epoch_weights_writes_each_validated_epoch_for_inference(tiny_root, tmp_path):
    from rgm_scene.checkpoint import model_from_checkpoint

    quiet = dict(progress=False, log=lambda *_: None)
    spec = dict(train={"epochs": 2, "max_steps_per_epoch": 2, "keep_epoch_weights": True})
    cfg = load_config(tiny_config_file(tmp_path, tiny_root, **spec))
    res = train(cfg, **quiet)
    epochs = tmp_path / "train" / "epochs"
    assert sorted(p.name for p in epochs.iterdir()) == ["step_2.pt", "step_4.pt"]
    last = load_checkpoint(tmp_path / "train" / "last.pt")
    for name, step in (("step_2.pt", 2), ("step_4.pt", 4)):
        kept = load_checkpoint(epochs / name)
        assert "optimizer" not in kept and "scheduler" not in kept and kept["step"] == step
        assert [r["step"] for r in kept["history"]] == [r["step"] for r in res["history"]][:step // 2]
    for key, tensor in load_checkpoint(epochs / "step_4.pt")["model"].items():
        torch.testing.assert_close(tensor, last["model"][key], rtol=0, atol=0)
    model_from_checkpoint(load_checkpoint(epochs / "step_2.pt"), device="cpu")   # an inference checkpoint
    # a new run in the folder is refused while the epochs are there; --overwrite clears them too
    for name in ("last.pt", "best.pt", "train_log.jsonl"):
        (tmp_path / "train" / name).unlink(missing_ok=True)
    with pytest.raises(ValueError, match=r"holds an earlier run \(epochs\)"):
        train(cfg, **quiet)
    fresh = load_config(tiny_config_file(tmp_path, tiny_root, train={"epochs": 1, "max_steps_per_epoch": 1}))
    train(fresh, overwrite=True, **quiet)
    assert not list(epochs.glob("*.pt"))


def test_resume_drops_what_a_stop_between_the_epoch_files_left_behind(tiny_root, tmp_path):
    """The log line and kept weights of an epoch land before its last.pt: a run stopped between them
    (last.pt still at the epoch before) must not log that epoch twice or keep its stale weights."""
    import shutil

    messages = []
    quiet = dict(progress=False, log=messages.append)
    spec = dict(train={"epochs": 2, "max_steps_per_epoch": 2, "keep_epoch_weights": True})
    cfg = load_config(tiny_config_file(tmp_path, tiny_root, **spec))
    run = tmp_path / "train"
    train(cfg, max_steps=2, **quiet)
    shutil.copy(run / "last.pt", tmp_path / "after_epoch_1.pt")
    train(cfg, resume=True, **quiet)
    whole = (run / "train_log.jsonl").read_text().splitlines()
    assert len(whole) == 2 and (run / "epochs" / "step_4.pt").is_file()
    # the stop: epoch 2's log line and step_4.pt written, last.pt still at step 2
    shutil.copy(tmp_path / "after_epoch_1.pt", run / "last.pt")
    (run / "epochs" / "step_6.pt").write_bytes(b"stale")
    messages.clear()
    res = train(cfg, resume=True, **quiet)
    again = (run / "train_log.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in again] == [2, 4] == [r["step"] for r in res["history"]]
    assert json.loads(again[0]) == json.loads(whole[0])
    assert sorted(p.name for p in (run / "epochs").iterdir()) == ["step_2.pt", "step_4.pt"]
    assert any("dropped 1 line(s)" in m for m in messages)
    assert any("step_4.pt, step_6.pt" in m for m in messages)
