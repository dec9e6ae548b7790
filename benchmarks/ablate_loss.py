"""Train CE and focal with otherwise equal configs, benchmark both, print them side by side.

Example (SynthMatch): python benchmarks/ablate_loss.py --out out/ablate_loss --max-steps 2000
With 3DMatch: add --config configs/3dmatch.yaml --data-root /path/to/3dmatch --split 3DLoMatch
"""
import argparse
import json
from pathlib import Path

from rgm_scene.config import load_config
from rgm_scene.evaluate import run_benchmark
from rgm_scene.logs import command_logging
from rgm_scene.protocol import SPLITS
from rgm_scene.train import train

LOSSES = {"ce": {"type": "ce", "alpha": 0.5, "gamma": 0.0},
          "focal": {"type": "focal", "alpha": 0.25, "gamma": 2.0}}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/synthmatch.yaml")
    p.add_argument("--data-root", default=None, help="training data root (default: the config's)")
    p.add_argument("--bench-root", default=None, help="benchmark data root (default: the training root)")
    p.add_argument("--split", default="Synth3DLoMatch", choices=SPLITS)
    p.add_argument("--out", default="out/ablate_loss")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--max-pairs", type=int, default=None)
    p.add_argument("--num-corr", type=int, nargs="+", default=None)
    a = p.parse_args(argv)

    out = Path(a.out)
    summary = {}
    with command_logging("ablate_loss"):   # the epochs and the inference summary of both runs on stderr
        for name, loss in LOSSES.items():
            overrides = {"loss": dict(loss), "train": {"out_dir": str(out / f"train_{name}")}, "data": {}}
            if a.epochs is not None:
                overrides["train"]["epochs"] = a.epochs
            if a.data_root:
                overrides["data"]["root"] = a.data_root
            cfg = load_config(a.config, overrides)
            print(f"== training with the {name} loss ({loss})")
            train(cfg, resume=True, max_steps=a.max_steps)
            res = run_benchmark(a.split, a.bench_root or cfg.data.root, out / f"bench_{name}",
                                checkpoint=Path(cfg.train.out_dir) / "last.pt", num_corr=a.num_corr,
                                device=cfg.train.device, max_pairs=a.max_pairs, progress=False)
            summary[name] = res["per_num_corr"]
    (out / "ablate_loss.json").write_text(json.dumps(summary, indent=2))
    lines = [f"loss ablation on {a.split} (official RR scene-averaged; FMR/IR scene-averaged)",
             "| #corr | CE FMR | CE IR | CE RR | focal FMR | focal IR | focal RR |", "|---|---|---|---|---|---|---|"]
    for k in summary["ce"]:
        c, f = summary["ce"][k], summary["focal"][k]
        lines.append(f"| {k} | {100 * c['FMR']:.1f} | {100 * c['IR']:.1f} | {100 * c['RR']:.1f} | "
                     f"{100 * f['FMR']:.1f} | {100 * f['IR']:.1f} | {100 * f['RR']:.1f} |")
    table = "\n".join(lines) + "\n"
    (out / "ablate_loss.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
