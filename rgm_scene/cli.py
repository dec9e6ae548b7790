"""Command-line entry points: rgm-train, rgm-benchmark, rgm-register, rgm-synthmatch.

Every argument is checked before any work starts. A usage error is one line and exit status 2; a
problem found later (a corrupt file, a bad config) is one line and exit status 1, never a traceback.
Progress and warnings are the library's log records, shown on stderr while a command runs
(``--quiet``: warnings and errors only, ``--verbose``: debug too); the result a user asked for (a
table, the path written) is printed on stdout.
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable, NoReturn

from rgm_scene.logs import command_logging, level_of
from rgm_scene.paths import default_checkpoint, default_synth_root
from rgm_scene.protocol import ESTIMATOR_SUFFIX, METHODS, ROTATE_ABOUT, SPLITS, uses_checkpoint
from rgm_scene.rotation_groups import GROUP_ORDERS, MOVED_CLOUDS, ROTATION_FRAMES

DEFAULT_CHECKPOINT = str(default_checkpoint())
DEFAULT_SYNTH_ROOT = str(default_synth_root())
DEFAULT_FRAGMENT_CACHE_MB = 256   # rgm_scene.fragment_cache.DEFAULT_MB (that module imports numpy)


class Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors, --version and --quiet / --verbose."""

    def __init__(self, *args, **kwargs):
        from rgm_scene import __version__

        super().__init__(*args, **kwargs)
        self.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
        noise = self.add_mutually_exclusive_group()
        noise.add_argument("-q", "--quiet", action="store_true",
                           help="only warnings and errors on stderr (no progress bars either)")
        noise.add_argument("-v", "--verbose", action="store_true", help="debug messages too")

    def logging_for(self, args: argparse.Namespace):
        """The command's logging (a context manager) at the level its --quiet / --verbose ask for."""
        return command_logging(self.prog, level_of(args.quiet, args.verbose))

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        sys.exit(2)


def _run(prog: str, fn: Callable, *args, **kwargs):
    """Call fn; the errors a user can cause become one line on stderr and exit status 1."""
    try:
        return fn(*args, **kwargs)
    except KeyboardInterrupt:  # Ctrl-C: outputs are renamed into place only after all are written
        sys.stderr.write(f"{prog}: interrupted (Ctrl-C)\n")
        sys.exit(130)
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        sys.stderr.write(f"{prog}: error: {msg}\n")
        sys.exit(1)


def _int_at_least(text: str, lo: int, what: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"must be {what}, got {v}")
    return v


def positive_int(text: str) -> int:
    return _int_at_least(text, 1, "a positive integer")


def correspondence_count(text: str) -> int:
    """--num-corr of rgm-register: RANSAC needs 3 correspondences."""
    return _int_at_least(text, 3, "an integer >= 3 (RANSAC needs 3 correspondences)")


def non_negative_int(text: str) -> int:
    return _int_at_least(text, 0, "an integer >= 0")


def non_negative_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not v >= 0.0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return v


def unit_interval(text: str) -> float:
    """tau: a number in [0, 1) (config.check_tau's rule)."""
    from rgm_scene.config import check_tau

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}") from None
    try:
        return check_tau(v)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _device(p: Parser, name: str):
    from rgm_scene.runtime import resolve_device
    try:
        return resolve_device(name)
    except ValueError as exc:
        p.error(f"argument --device: {exc}")


# ---------------------------------------------------------------------------------------------
# rgm-train
# ---------------------------------------------------------------------------------------------

def train_parser() -> Parser:
    p = Parser(prog="rgm-train", description="Train RGM (one process, or torchrun -m rgm_scene.cli train for DDP).")
    p.add_argument("--config", required=True, help="YAML config (configs/synthmatch.yaml, configs/3dmatch.yaml)")
    p.add_argument("--resume", action="store_true", help="continue from <out_dir>/last.pt")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in an out dir that holds an earlier run (its last.pt and log are removed)")
    p.add_argument("--max-steps", type=positive_int, default=None, help="stop after this many optimiser steps")
    p.add_argument("--out-dir", default=None, help="override train.out_dir")
    p.add_argument("--data-root", default=None, help="override data.root")
    p.add_argument("--device", default=None, help="override train.device (auto | cpu | cuda | cuda:N)")
    p.add_argument("--init-from", default=None,
                   help="override train.init_from: start from this checkpoint's weights (same architecture)")
    return p


def train_main(argv=None):
    from rgm_scene.config import load_config
    from rgm_scene.runtime import flush_denormals
    from rgm_scene.train import train

    flush_denormals()
    p = train_parser()
    a = p.parse_args(argv)
    if a.resume and a.overwrite:
        p.error("--resume and --overwrite exclude each other")
    overrides = {"train": {}, "data": {}}
    if a.out_dir:
        overrides["train"]["out_dir"] = a.out_dir
    if a.device:
        _device(p, a.device)
        overrides["train"]["device"] = a.device
    if a.data_root:
        overrides["data"]["root"] = a.data_root
    if a.init_from:
        overrides["train"]["init_from"] = a.init_from
    with p.logging_for(a):
        cfg = _run(p.prog, load_config, a.config, overrides)
        result = _run(p.prog, train, cfg, resume=a.resume, max_steps=a.max_steps, overwrite=a.overwrite,
                      progress=not a.quiet)
    if result["state"].rank == 0:
        print(f"checkpoint: {result['checkpoint']}")


# ---------------------------------------------------------------------------------------------
# rgm-benchmark
# ---------------------------------------------------------------------------------------------

def add_rotation_search(p: argparse.ArgumentParser) -> None:
    """rgm-benchmark's and rgm-register's --rotation-hypotheses, --rotation-frame and --moved-cloud
    (matching.rotation_hypotheses, rotation_frame and moved_cloud)."""
    p.add_argument("--rotation-hypotheses", type=int, choices=GROUP_ORDERS, default=None, metavar="K",
                   help="beyond the paper, for scans turned beyond the model's training augmentation: run "
                        "pass 1 once per element of the rotation group of order K "
                        f"({', '.join(map(str, GROUP_ORDERS))}; 1 = off), pass 2 from the best, src as given "
                        "kept unless clearly beaten (docs/rotation_search.md; default: the checkpoint config's, 1)")
    p.add_argument("--rotation-frame", choices=ROTATION_FRAMES, default=None,
                   help="beyond the paper: manhattan = take the 24 hypotheses from the two scans' Manhattan frames "
                        "(dominant orthogonal surface directions), so that one is near the truth at any turn; "
                        "brings --rotation-hypotheses 24 (docs/rotation_search.md; default: the checkpoint config's, none)")
    p.add_argument("--moved-cloud", choices=MOVED_CLOUDS, default=None,
                   help="beyond the paper: tgt = the hypotheses and pass 2 move tgt, so the network sees src in the "
                        "orientation it was scanned in (docs/rotation_search.md; default: the checkpoint config's, "
                        "src, the paper's)")


def benchmark_parser() -> Parser:
    p = Parser(prog="rgm-benchmark",
               description="Run a registration benchmark split and write results.{json,csv,md}.")
    p.add_argument("--split", required=True, choices=SPLITS)
    p.add_argument("--data-root", default=None,
                   help=f"folder with <split>/<scene>/gt.log and <scene>/cloud_bin_<k>.*; "
                        f"default {DEFAULT_SYNTH_ROOT} for the Synth splits")
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT, help="model checkpoint (method rgm)")
    p.add_argument("--method", default="rgm", choices=METHODS,
                   help="rgm / fpfh: the paper's protocol; rgm+icp / fpfh+icp: the same refined by "
                        "point-to-plane ICP (matching.icp_distance_voxels), results under <out>/<method>/")
    p.add_argument("--estimator", default=None, choices=tuple(ESTIMATOR_SUFFIX),
                   help="the final estimate's estimator (default: the config's matching.estimator, ransac); "
                        "sc2 (SC2-PCR) labels the rows <method> with -sc2 (rgm-sc2, rgm-sc2+icp) and writes "
                        "results under <out>/<label>/, sharing the inference cache")
    p.add_argument("--config", default=None,
                   help="YAML whose matching/data sections override the checkpoint's (RANSAC settings)")
    p.add_argument("--tau", type=unit_interval, default=None, help="Soft2Hard threshold (default: config, 0.7)")
    p.add_argument("--num-corr", type=positive_int, nargs="+", default=None, help="top-k correspondence counts")
    p.add_argument("--device", default="auto")
    p.add_argument("--out", required=True, help="output folder (cache, pairs.jsonl, results.*)")
    p.add_argument("--max-pairs", type=positive_int, default=None, help="only the first N pairs (smoke runs)")
    p.add_argument("--every", type=positive_int, default=1, metavar="N",
                   help="every Nth pair of each scene (gt.log order, the first included), before --max-pairs: "
                        "a subset that keeps every scene (default 1: all)")
    p.add_argument("--benchmark-root", default=None,
                   help="folder holding <split>/<scene>/gt.log, gt.info (default: --data-root), e.g. "
                        "GeoTransformer's metadata/benchmarks or Predator's configs/benchmarks")
    p.add_argument("--fragments-root", default=None,
                   help="folder holding <scene>/cloud_bin_<k>.{npy,ply,pcd,pth} (default: --data-root), "
                        "e.g. GeoTransformer's data/test or Predator's data/indoor/test")
    p.add_argument("--num-workers", type=non_negative_int, default=None,
                   help="loader workers that load, voxelise and build the pyramids of the pairs beside the "
                        "network (default: the config's train.num_workers); results are the same for any count")
    p.add_argument("--fragment-cache-mb", type=non_negative_float, default=DEFAULT_FRAGMENT_CACHE_MB,
                   help="MB of voxelised fragments each loading process keeps (an LRU keyed by file content "
                        "and voxel size; a fragment recurs in ~8 pairs); 0: off; results are the same for any size")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--export-corr", action="store_true",
                   help="write <out>/correspondences/<num_corr>/<scene>/<i>_<j>.npz per pair (src, tgt, scores, transform)")
    p.add_argument("--rotate", type=non_negative_int, default=None, metavar="SEED",
                   help="turn each pair's target fragment (fragment i) by a random rotation, uniform over "
                        "SO(3) and seeded by SEED and the pair, about its centroid, the ground truth with it "
                        "(the official RMSE of every estimate error unchanged): rotation robustness; use "
                        "another --out than the runs of another orientation (--rotate-about heading: a turn "
                        "about y only)")
    p.add_argument("--rotate-about", choices=ROTATE_ABOUT, default=None,
                   help="with --rotate: so3 (default) or heading, a turn about the target fragment's y axis (the "
                        "first camera's down axis, tilted by its pitch) by an angle uniform over the circle: "
                        "mostly a new heading (beyond the paper)")
    p.add_argument("--checkpoint-per-scene", nargs="+", default=None, metavar="CKPT",
                   help="score each scene with the one of these checkpoints whose recorded training scenes "
                        "exclude it (the scene-held-out folds, docs/real_training.md): one run per checkpoint "
                        "under <out>/per_checkpoint/, the merged results in <out>; replaces --checkpoint")
    p.add_argument("--allow-seen-scenes", action="store_true",
                   help="score a checkpoint on scenes it was trained on (refused otherwise; results.json "
                        "lists them under scored_on_trained_scenes)")
    add_rotation_search(p)
    p.add_argument("--replace-stale-cache", action="store_true",
                   help="remove a cache in --out made by another checkpoint or network setting "
                        "(and its per-pair results) instead of stopping with an error")
    p.add_argument("--strict", action="store_true",
                   help="exit with status 1 when any pair's confidence is low, in any --num-corr setting "
                        "(the files are written first)")
    return p


def benchmark_main(argv=None):
    from pathlib import Path

    from rgm_scene.config import load_config
    from rgm_scene.benchmark import BenchmarkRequest, run_benchmark
    from rgm_scene.report import format_table
    from rgm_scene.runtime import flush_denormals

    flush_denormals()
    p = benchmark_parser()
    a = p.parse_args(argv)
    root = a.data_root
    if root is None:
        if not a.split.startswith("Synth") and (a.benchmark_root is None or a.fragments_root is None):
            p.error(f"--data-root (or both --benchmark-root and --fragments-root) is required for the "
                    f"real split {a.split}")
        root = DEFAULT_SYNTH_ROOT
    for flag, folder in (("--data-root", root if a.benchmark_root is None or a.fragments_root is None else None),
                         ("--benchmark-root", a.benchmark_root), ("--fragments-root", a.fragments_root)):
        if folder is not None and not Path(folder).is_dir():
            p.error(f"argument {flag}: folder not found: {folder}")
    if a.rotate_about is not None and a.rotate is None:
        p.error("argument --rotate-about: only with --rotate SEED")
    if a.checkpoint_per_scene is not None:
        if a.checkpoint != DEFAULT_CHECKPOINT:
            p.error("argument --checkpoint-per-scene: not with --checkpoint (it names the checkpoints)")
        if not uses_checkpoint(a.method):
            p.error(f"argument --checkpoint-per-scene: method {a.method} runs no network")
        if a.allow_seen_scenes:
            p.error("argument --checkpoint-per-scene: not with --allow-seen-scenes (it scores held-out scenes only)")
        for ck in a.checkpoint_per_scene:
            if not Path(ck).is_file():
                p.error(f"argument --checkpoint-per-scene: file not found: {ck}")
    elif uses_checkpoint(a.method) and not Path(a.checkpoint).is_file():
        p.error(f"argument --checkpoint: file not found: {a.checkpoint}")
    _device(p, a.device)
    with p.logging_for(a):
        cfg = _run(p.prog, load_config, a.config, rgm=uses_checkpoint(a.method)) if a.config else None
        request = BenchmarkRequest(a.split, root, a.out, method=a.method, checkpoint=a.checkpoint, tau=a.tau,
                                   num_corr=a.num_corr, device=a.device, cfg=cfg, max_pairs=a.max_pairs,
                                   every=a.every,
                                   progress=not (a.no_progress or a.quiet), replace_stale=a.replace_stale_cache,
                                   export_corr=a.export_corr, benchmark_root=a.benchmark_root,
                                   fragments_root=a.fragments_root, num_workers=a.num_workers, rotate=a.rotate,
                                   rotate_about=a.rotate_about or "so3",
                                   estimator=a.estimator, fragment_cache_mb=a.fragment_cache_mb,
                                   allow_seen_scenes=a.allow_seen_scenes,
                                   rotation_hypotheses=a.rotation_hypotheses, rotation_frame=a.rotation_frame,
                                   moved_cloud=a.moved_cloud)
        if a.checkpoint_per_scene is not None:
            from rgm_scene.benchmark import run_per_scene_checkpoints

            results = _run(p.prog, run_per_scene_checkpoints, request, a.checkpoint_per_scene)
        else:
            results = _run(p.prog, run_benchmark, request)
    if results is not None:  # None on torchrun ranks other than 0
        print(format_table(results))
        low = {k: s["low_confidence"] for k, s in results["per_num_corr"].items() if s["low_confidence"]}
        if a.strict and low:
            sys.stderr.write(f"{p.prog}: error: low confidence (--strict): " + ", ".join(
                f"{n} of {results['per_num_corr'][k]['n_pairs_all']} pairs at {k}" for k, n in low.items())
                + f"; the files are in {a.out}\n")
            sys.exit(1)


# ---------------------------------------------------------------------------------------------
# rgm-register, rgm-synthmatch
# ---------------------------------------------------------------------------------------------

def register_main(argv=None):
    from pathlib import Path

    from rgm_scene.outputs import out_dir_problem
    from rgm_scene.register import display_problem, register_files
    from rgm_scene.runtime import flush_denormals

    flush_denormals()
    p = Parser(prog="rgm-register", description="Register SRC onto TGT (.ply/.pcd/.npy, metres).")
    p.add_argument("src")
    p.add_argument("tgt")
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
    p.add_argument("--out", required=True)
    p.add_argument("--device", default="auto")
    p.add_argument("--tau", type=unit_interval, default=None)
    p.add_argument("--num-corr", type=correspondence_count, default=None,
                   help="correspondences kept for RANSAC (>= 3; default: the config's largest top-k)")
    p.add_argument("--show", action="store_true",
                   help="also open an Open3D window with the aligned pair and the correspondences as lines "
                        "(needs a display; the files, alignment.png included, are written either way)")
    p.add_argument("--no-refine", action="store_true",
                   help="RANSAC estimate only, without the point-to-plane ICP refinement")
    p.add_argument("--estimator", default=None, choices=tuple(ESTIMATOR_SUFFIX),
                   help="ransac | sc2 (SC2-PCR); default: the checkpoint config's matching.estimator (ransac)")
    add_rotation_search(p)
    p.add_argument("--max-superpoints", type=positive_int, default=None,
                   help="stop before the network above this many superpoints per cloud (default: the "
                        "config's data.max_superpoints, 3000; a real 3DMatch fragment gives 90-455)")
    p.add_argument("--strict", action="store_true",
                   help="exit with status 1 when the result's confidence is low (the files are written "
                        "either way; see summary.json's confidence figures)")
    a = p.parse_args(argv)
    # before anything else: a window that cannot open must not cost a registration first
    problem = display_problem() if a.show else None
    if problem:
        p.error(f"argument --show: {problem}")
    for name in ("src", "tgt", "checkpoint"):
        if not Path(getattr(a, name)).is_file():
            p.error(f"argument {name if name != 'checkpoint' else '--checkpoint'}: file not found: {getattr(a, name)}")
    problem = out_dir_problem(a.out)
    if problem:
        p.error(f"argument --out: {problem}")
    _device(p, a.device)
    with p.logging_for(a):
        s = _run(p.prog, register_files, a.src, a.tgt, a.checkpoint, a.out, a.device, a.tau, a.num_corr,
                 show=a.show, refine=not a.no_refine, estimator=a.estimator,
                 max_superpoints=a.max_superpoints, rotation_hypotheses=a.rotation_hypotheses,
                 rotation_frame=a.rotation_frame, moved_cloud=a.moved_cloud)
    name = {"ransac": "RANSAC", "sc2": "SC2-PCR"}[s["estimator"]]
    how = (name + " + point-to-plane ICP at " + ", ".join(f"{d:g}" for d in s["icp_distances"]) + " m"
           if s["refine"] == "icp" else name + " only, not refined (--no-refine)")
    print(f"{s['n_correspondences']} correspondences; transform (src -> tgt, {how}) written to "
          f"{a.out}/transform.txt; confidence {s['confidence']}")
    if a.strict and s["confidence"] != "ok":
        sys.stderr.write(f"{p.prog}: error: confidence {s['confidence']} (--strict): {s['inlier_count']} "
                         f"inliers, fitness {s['fitness']:.3f}\n")
        sys.exit(1)


def synthmatch_main(argv=None):
    from rgm_scene.synthmatch.cli import main
    return _run("rgm-synthmatch", main, argv)


COMMANDS = {"train": train_main, "benchmark": benchmark_main, "register": register_main,
            "synthmatch": synthmatch_main}

if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] not in COMMANDS:
        sys.exit(f"usage: python -m rgm_scene.cli {{{'|'.join(COMMANDS)}}} ...")
    COMMANDS[sys.argv[1]](sys.argv[2:])
