"""configs/3dmatch.yaml, the paper's settings, end to end on a tiny input: one training step at full
width (528-d superpoints, rpm slack, focal loss over the real entries) and one benchmark pair."""
import math
from pathlib import Path

import yaml

from rgm_scene.checkpoint import load_checkpoint
from rgm_scene.config import load_config
from rgm_scene.benchmark import BenchmarkRequest, run_benchmark
from rgm_scene.train import train

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_paper_config_trains_a_step_and_benchmarks_a_pair(tiny_setup, tmp_path):
    root, _, _ = tiny_setup
    d = yaml.safe_load((CONFIGS / "3dmatch.yaml").read_text())
    d["data"]["root"] = str(root)
    d["train"].update(epochs=1, max_steps_per_epoch=1, val_max_pairs=1, out_dir=str(tmp_path / "train"),
                      device="cpu")
    d["matching"].update(ransac_max_iteration=500)  # only the run time: the pair need not register
    path = tmp_path / "paper.yaml"
    path.write_text(yaml.safe_dump(d))
    cfg = load_config(path)
    assert (cfg.head.sinkhorn_slack, cfg.loss.type, cfg.loss.supervise_slack) == ("rpm", "focal", False)
    assert cfg.backbone.final_feats_dim == 528 and cfg.head.num_blocks == 2
    res = train(cfg, progress=False, log=lambda *_: None)
    assert res["step"] == 1
    loss = res["history"][-1]["loss"]
    assert math.isfinite(loss) and loss > 0  # a finite, positive focal loss
    ckpt = tmp_path / "train" / "last.pt"
    stored = load_checkpoint(ckpt)
    assert stored["config"]["head"]["sinkhorn_slack"] == "rpm"
    out = run_benchmark(BenchmarkRequest("Synth3DMatch", root, tmp_path / "bench", checkpoint=ckpt, device="cpu",
                                         cfg=cfg, max_pairs=1, progress=False, num_corr=[250]))
    assert out["n_pairs_all"] == 1 and out["per_num_corr"]["250"]["n_pairs_all"] == 1
    rows = [line for line in (tmp_path / "bench" / "pairs.jsonl").read_text().splitlines() if line]
    assert len(rows) == 1 and '"method": "rgm"' in rows[0]
    assert out["per_num_corr"]["250"]["mean_n_corr"] > 0  # Soft2Hard kept matches at tau 0.7
