"""The real 3DMatch / 3DLoMatch benchmark, every row of docs/real_benchmark.md from one command.

Reads the official test set in place from the public repositories' checkouts (nothing is copied):

    # Predator's layout: configs/benchmarks/<split>/<scene>/gt.*, data/indoor/test/<scene>/cloud_bin_k.pth
    python -m benchmarks.real_3dmatch --predator OverlapPredator --out out/real
    # GeoTransformer's: data/3DMatch/metadata/benchmarks, data/3DMatch/data/test
    python -m benchmarks.real_3dmatch --geotransformer GeoTransformer --out out/real
    # or any two folders
    python -m benchmarks.real_3dmatch --benchmark-root B --fragments-root F --out out/real

Before any work it checks the set is complete (8 scenes, 433 fragments, 1623 3DMatch and 1781
3DLoMatch pairs, gt.info beside every gt.log) and stops with one line naming what is missing. Then
it runs, per split, each method on the original pairs and on the rotated ones (``rgm-benchmark
--rotate SEED``: every target fragment turned by its own random rotation, uniform over SO(3); with
``--orientations heading`` also turned about its y axis only, ``--rotate-about heading``):
RGM (``--checkpoint``, default the shipped one, at ``--num-corr``) and FPFH at each
``--fpfh-voxels`` (0.025 m: the literature's setting and ``--method fpfh``'s default, the
dataclass's data.voxel_size; 0.05 m: the shipped config's data.voxel_size), each with every final
estimator of ``--estimators`` (RANSAC, SC2-PCR); RGM also with each ``--rotation-hypotheses`` count
(pass 1 once per element of that rotation group, beyond the paper; ``--rotation-frame manhattan``:
the 24-hypothesis rows take theirs from the scans' Manhattan frames; ``--moved-cloud tgt``: the
rows with hypotheses move tgt, src seen as given). ``--every N`` keeps
every Nth pair of each scene (gt.log order), written as a benchmark-list folder under
``<out>/lists``; ``--max-pairs`` cuts each split further (smoke runs). Each row is an ordinary
rgm-benchmark out folder ``<out>/<split>/<row>/`` (its cache, pairs.jsonl, results.*, est_traj/),
so a rerun resumes and reuses them. Writes ``<out>/real_3dmatch.md``: the headline table (official
RR scene- and pair-averaged with the scene-bootstrap intervals, FMR, IR, RRE / RTE, seconds per
pair) and the per-scene RR table of each split.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shlex
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from rgm_scene.config import ESTIMATORS, Config
from rgm_scene.data.gt_files import read_gt_log
from rgm_scene.data.threedmatch import FRAGMENT_EXTENSIONS, every_nth, list_scenes, load_benchmark
from rgm_scene.paths import default_checkpoint
from rgm_scene.report import _cm, _deg, _pct, interval_note, pct_ci
from rgm_scene.rotation_groups import GROUP_ORDERS, MOVED_CLOUDS, ROTATION_FRAMES

SPLITS = ("3DMatch", "3DLoMatch")
# scene: (fragments, 3DMatch pairs, 3DLoMatch pairs) of the official test set (gt.log files of
# Predator's configs/benchmarks, byte-identical in GeoTransformer's metadata/benchmarks)
OFFICIAL: Dict[str, Tuple[int, int, int]] = {
    "7-scenes-redkitchen": (60, 506, 525),
    "sun3d-home_at-home_at_scan1_2013_jan_1": (60, 156, 289),
    "sun3d-home_md-home_md_scan9_2012_sep_30": (60, 208, 230),
    "sun3d-hotel_uc-scan3": (55, 226, 218),
    "sun3d-hotel_umd-maryland_hotel1": (57, 104, 158),
    "sun3d-hotel_umd-maryland_hotel3": (37, 54, 49),
    "sun3d-mit_76_studyroom-76-1studyroom2": (66, 292, 240),
    "sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika": (38, 77, 72),
}
LAYOUTS = {  # checkout -> (benchmark lists, test fragments) inside it
    "predator": ("configs/benchmarks", "data/indoor/test"),
    "geotransformer": ("data/3DMatch/metadata/benchmarks", "data/3DMatch/data/test"),
}
FPFH_VOXELS = (0.025, 0.05)
RGM_NUM_CORR = 5000   # Soft2Hard keeps fewer hard matches than this: every one of them


class IncompleteData(ValueError):
    """The test set on disk is not the official one; the message names what is missing."""


def _few(items: Sequence[str], n: int = 4) -> str:
    items = list(items)
    return ", ".join(items[:n]) + (f" and {len(items) - n} more" if len(items) > n else "")


def check_complete(benchmark_root: Path, fragments_root: Path, splits: Sequence[str],
                   expected: Optional[Dict[str, Tuple[int, int, int]]] = None) -> None:
    """IncompleteData (one line) unless every scene of ``expected`` (default OFFICIAL) has its
    gt.log / gt.info with the expected pair count in each split and all its fragment files
    cloud_bin_0 ... cloud_bin_<n-1>; extra scenes are refused too (they would change the averages)."""
    expected = OFFICIAL if expected is None else expected
    problems = []
    for split in splits:
        base = benchmark_root / split
        if not base.is_dir():
            problems.append(f"{base} (the {split} lists) not found")
            continue
        have = set(list_scenes(benchmark_root, split)) if any(base.glob("*/gt.log")) else set()
        missing = sorted(set(expected) - have)
        if missing:
            problems.append(f"{split}: no gt.log for {len(missing)} scene(s): {_few(missing)}")
        extra = sorted(have - set(expected))
        if extra:
            problems.append(f"{split}: scene(s) beyond the official {len(expected)}: {_few(extra)}")
        col = 1 + SPLITS.index(split)
        for scene in sorted(set(expected) & have):
            if not (base / scene / "gt.info").is_file():
                problems.append(f"{split}/{scene}: gt.info missing")
            n = len(read_gt_log(base / scene / "gt.log"))
            if n != expected[scene][col]:
                problems.append(f"{split}/{scene}: {n} pairs in gt.log, the official list has {expected[scene][col]}")
    absent = []
    for scene, (n_frag, *_) in expected.items():
        for k in range(n_frag):
            if not any((fragments_root / scene / f"cloud_bin_{k}{e}").is_file() for e in FRAGMENT_EXTENSIONS):
                absent.append(f"{scene}/cloud_bin_{k}")
    if absent:
        n_all = sum(v[0] for v in expected.values())
        problems.append(f"{len(absent)} of the {n_all} fragments missing under {fragments_root}: {_few(absent, 3)}")
    if problems:
        raise IncompleteData("incomplete 3DMatch test set: " + "; ".join(problems))


def subset_lists(benchmark_root: Path, split: str, every: int, out: Path) -> Path:
    """The benchmark-list root to run: ``benchmark_root`` itself for every == 1, else
    ``<out>/lists/every<N>`` holding every Nth pair (gt.log order, the first included) of each
    scene, its gt.log / gt.info blocks copied byte for byte and gt_overlap.log whole."""
    if every == 1:
        return benchmark_root
    root = out / "lists" / f"every{every}"
    for scene in list_scenes(benchmark_root, split):
        src, dst = benchmark_root / split / scene, root / split / scene
        dst.mkdir(parents=True, exist_ok=True)
        for name, size in (("gt.log", 5), ("gt.info", 7)):
            lines = (src / name).read_bytes().splitlines(keepends=True)
            blocks = [lines[k:k + size] for k in range(0, len(lines), size) if lines[k].strip()]
            keep = b"".join(b"".join(b) for b in blocks[::every])
            if not (dst / name).is_file() or (dst / name).read_bytes() != keep:  # unchanged files keep their mtime
                (dst / name).write_bytes(keep)
        if (src / "gt_overlap.log").is_file():
            data = (src / "gt_overlap.log").read_bytes()
            if not (dst / "gt_overlap.log").is_file() or (dst / "gt_overlap.log").read_bytes() != data:
                (dst / "gt_overlap.log").write_bytes(data)
    # the copied blocks must read back as the official pairs: same order, every Nth
    full, part = load_benchmark(benchmark_root, split), load_benchmark(root, split)
    want = [(r.scene, r.i, r.j) for r in every_nth(full, every)]
    if [(r.scene, r.i, r.j) for r in part] != want:
        raise RuntimeError(f"{root / split}: the subset lists do not read back as every {every}th official pair")
    return root


@dataclasses.dataclass
class Row:
    """One table row: a method (rgm or fpfh at a voxel) on a split, original or rotated."""
    split: str
    method: str                  # rgm | fpfh
    voxel: Optional[float]       # fpfh's data.voxel_size (RGM: its checkpoint's)
    rotate: Optional[int]        # --rotate seed, None = original pairs
    estimator: str = "ransac"    # the final estimate's: ransac | sc2 (shares the ransac row's folder and cache)
    hypotheses: int = 1          # RGM's matching.rotation_hypotheses (1: none, the paper's pipeline)
    frame: str = "none"          # RGM's matching.rotation_frame (manhattan: with 24 hypotheses only)
    moved: str = "src"           # RGM's matching.moved_cloud (tgt: with hypotheses only, here)
    about: str = "so3"           # --rotate-about of a turned row: so3 | heading (about tgt's y axis)

    @property
    def label(self) -> str:
        """The row's rgm-benchmark out folder (an sc2 row writes into its <method>-sc2/ inside it)."""
        name = self.method if self.voxel is None else f"{self.method}_voxel{self.voxel:g}"
        name += "" if self.hypotheses == 1 else f"_hyp{self.hypotheses}"
        name += "" if self.frame == "none" else f"_{self.frame}"
        name += "" if self.moved == "src" else f"_move{self.moved}"
        if self.rotate is None:
            return name
        return f"{name}_rotate{self.rotate}" if self.about == "so3" else f"{name}_heading{self.rotate}"

    @property
    def title(self) -> str:
        est = ESTIMATOR_TITLES[self.estimator]
        name = (("RGM" if self.estimator == "ransac" else f"RGM + {est}") if self.method == "rgm"
                else f"FPFH + {est}, voxel {self.voxel:g} m")
        name += "" if self.hypotheses == 1 else f", {self.hypotheses} rotation hypotheses"
        how = ([] if self.frame == "none" else [f"{self.frame.capitalize()} frames"]) + (
            [] if self.moved == "src" else [f"moving {self.moved}"])
        name += f" ({', '.join(how)})" if how else ""
        if self.rotate is None:
            return name
        return name + (f", rotated (--rotate {self.rotate})" if self.about == "so3"
                       else f", heading-turned (--rotate {self.rotate} --rotate-about heading)")


ESTIMATOR_TITLES = {"ransac": "RANSAC", "sc2": "SC2-PCR"}   # a title for each of config.ESTIMATORS
# --orientations: the pairs as given, tgt turned over SO(3), tgt given a new heading (its --rotate-about)
ORIENTATIONS = {"original": "so3", "rotated": "so3", "heading": "heading"}


def plan_rows(splits, methods, voxels, orientations, seed, estimators=("ransac",), hypotheses=(1,),
              frame: str = "none", moved: str = "src") -> List[Row]:
    """Every row to run; ``frame`` applies to the RGM rows with 24 hypotheses, ``moved`` to those
    with more than one."""
    rows = []
    for split in splits:
        for method in methods:
            for voxel in ([None] if method == "rgm" else voxels):
                for k in (hypotheses if method == "rgm" else (1,)):
                    for o in orientations:
                        for est in estimators:
                            rows.append(Row(split, method, voxel, None if o == "original" else seed, est, k,
                                            frame if k == 24 else "none", moved if k > 1 else "src",
                                            ORIENTATIONS[o]))
    return rows


def run_row(row: Row, bench: Path, frags: Path, out: Path, a) -> dict:
    """rgm-benchmark's run_benchmark for one row, in ``<out>/<split>/<label>``; results.json's content."""
    from rgm_scene.benchmark import BenchmarkRequest, run_benchmark

    cfg = None
    if row.method == "fpfh":
        base = Config()
        cfg = dataclasses.replace(base, data=dataclasses.replace(base.data, voxel_size=row.voxel))
    return run_benchmark(BenchmarkRequest(
        row.split, None, out / row.split / row.label, method=row.method, checkpoint=a.checkpoint,
        num_corr=[a.num_corr] if row.method == "rgm" else None, device=a.device, cfg=cfg,
        max_pairs=a.max_pairs, progress=not a.no_progress, benchmark_root=bench,
        fragments_root=frags, num_workers=a.num_workers, rotate=row.rotate, rotate_about=row.about,
        estimator=row.estimator,
        rotation_hypotheses=row.hypotheses if row.method == "rgm" else None,
        rotation_frame=row.frame if row.method == "rgm" else None,
        moved_cloud=row.moved if row.method == "rgm" else None))


def _summary(results: dict) -> dict:
    return next(iter(results["per_num_corr"].values()))


def seconds_per_pair(results: dict) -> Optional[float]:
    """RGM: data + network + test-time passes + Soft2Hard + RANSAC for one num-corr; FPFH: loading
    + features + RANSAC."""
    t = results.get("timing_s_per_pair") or {}
    if "total_one_num_corr" in t:
        return t["total_one_num_corr"]
    return sum(t.values()) if t else None


def format_report(done: List[Tuple[Row, dict]], header: List[str]) -> str:
    """The Markdown page: header lines, the headline table, one per-scene RR table per split."""
    lines = list(header) + [""]
    head = ["split", "pairs (RR / all)", "method", "RR % scene-avg [95 % CI]", "RR % pair-avg",
            "FMR % [95 % CI]", "IR % [95 % CI]", "RRE deg", "RTE cm", "s / pair"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row, res in done:
        s = _summary(res)
        t = seconds_per_pair(res)
        lines.append("| " + " | ".join([
            row.split, f"{s['n_pairs']} / {s['n_pairs_all']}", row.title, pct_ci(s, "RR").strip(),
            _pct(s["RR_pair_averaged"]).strip(), pct_ci(s, "FMR").strip(), pct_ci(s, "IR").strip(),
            _deg(s["RRE"]), _cm(s["RTE"]), "n/a" if t is None else f"{t:.2f}"]) + " |")
    if done:
        lines += ["", interval_note([_summary(r) for _, r in done]) + "; RRE / RTE over the successful pairs."]
        zero = sorted({f"{sc} {i}-{j}" for _, r in done for sc, i, j in _summary(r)["zero_information_pairs"]})
        if zero:
            lines.append(f"Excluded from RR (all-zero gt.info matrix): {', '.join(zero)}.")
    for split in SPLITS:
        rows = [(row, res) for row, res in done if row.split == split]
        if not rows:
            continue
        scenes = list(_summary(rows[0][1])["per_scene"])
        lines += ["", f"**{split}: official RR % per scene**", "",
                  "| scene | pairs (all) | " + " | ".join(r.title for r, _ in rows) + " |",
                  "|" + "---|" * (2 + len(rows))]
        for sc in scenes:
            per = [_summary(res)["per_scene"].get(sc, {}) for _, res in rows]
            lines.append(f"| {sc} | {per[0].get('n_pairs_all', 0)} | "
                         + " | ".join(_pct(p.get("RR")).strip() for p in per) + " |")
    return "\n".join(lines) + "\n"


def resolve_roots(a, ap) -> Tuple[Path, Path]:
    chosen = [k for k in ("predator", "geotransformer") if getattr(a, k)]
    explicit = a.benchmark_root is not None or a.fragments_root is not None
    if len(chosen) + explicit != 1:
        ap.error("give exactly one of --predator DIR, --geotransformer DIR, or --benchmark-root with --fragments-root")
    if explicit:
        if a.benchmark_root is None or a.fragments_root is None:
            ap.error("--benchmark-root and --fragments-root go together")
        bench, frags = Path(a.benchmark_root), Path(a.fragments_root)
    else:
        top = Path(getattr(a, chosen[0]))
        bench, frags = (top / p for p in LAYOUTS[chosen[0]])
    for flag, d in (("benchmark lists", bench), ("fragments", frags)):
        if not d.is_dir():
            ap.error(f"{flag} folder not found: {d}")
    return bench, frags


def positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {v}")
    return v


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--predator", default=None, help="a prs-eth/OverlapPredator checkout with the test data")
    ap.add_argument("--geotransformer", default=None, help="a qinzheng93/GeoTransformer checkout with the test data")
    ap.add_argument("--benchmark-root", default=None, help="folder holding <split>/<scene>/gt.log, gt.info")
    ap.add_argument("--fragments-root", default=None, help="folder holding <scene>/cloud_bin_<k>.{pth,npy,ply,pcd}")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--splits", nargs="+", choices=SPLITS, default=list(SPLITS))
    ap.add_argument("--methods", nargs="+", choices=("rgm", "fpfh"), default=["rgm", "fpfh"])
    ap.add_argument("--fpfh-voxels", nargs="+", type=float, default=list(FPFH_VOXELS),
                    help="FPFH voxel sizes in metres (default 0.025, the literature's and --method fpfh's "
                         "default, and 0.05, the shipped config's data.voxel_size)")
    ap.add_argument("--orientations", nargs="+", choices=tuple(ORIENTATIONS), default=["original", "rotated"],
                    help="original pairs; rotated: tgt turned over SO(3) (rgm-benchmark --rotate); heading: tgt "
                         "turned about its y axis (--rotate-about heading, beyond the paper)")
    ap.add_argument("--estimators", nargs="+", choices=ESTIMATORS, default=["ransac"],
                    help="final estimators per method (default ransac; sc2: SC2-PCR, docs/estimators.md). "
                         "An RGM sc2 row reuses the ransac row's inference cache")
    ap.add_argument("--rotate", type=int, default=0, metavar="SEED", help="the rotated and heading rows' --rotate seed")
    ap.add_argument("--rotation-hypotheses", nargs="+", type=int, choices=GROUP_ORDERS, default=[1], metavar="K",
                    help="RGM rows with each count of pass-1 rotation hypotheses (rgm-benchmark "
                         "--rotation-hypotheses; 1: none, the paper's pipeline)")
    ap.add_argument("--rotation-frame", choices=ROTATION_FRAMES, default="none",
                    help="the 24-hypothesis rows' rgm-benchmark --rotation-frame (manhattan: hypotheses from "
                         "the scans' Manhattan frames; needs 24 among --rotation-hypotheses)")
    ap.add_argument("--moved-cloud", choices=MOVED_CLOUDS, default="src",
                    help="the rows with rotation hypotheses: rgm-benchmark --moved-cloud (tgt: src seen as given)")
    ap.add_argument("--checkpoint", default=str(default_checkpoint()))
    ap.add_argument("--num-corr", type=positive_int, default=RGM_NUM_CORR, help="RGM's top-k")
    ap.add_argument("--every", type=positive_int, default=1, help="every Nth pair of each scene (1: all)")
    ap.add_argument("--max-pairs", type=positive_int, default=None, help="only the first N pairs of a split (smoke runs)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--num-workers", type=int, default=None)
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    if a.rotate < 0:
        ap.error(f"--rotate must be a seed >= 0, got {a.rotate}")
    if a.rotation_frame != "none" and 24 not in a.rotation_hypotheses:
        ap.error(f"--rotation-frame {a.rotation_frame} applies to 24 hypotheses: add 24 to --rotation-hypotheses")
    if a.moved_cloud != "src" and max(a.rotation_hypotheses) == 1:
        ap.error(f"--moved-cloud {a.moved_cloud} applies to the rows with rotation hypotheses: add a count above 1 "
                 f"({', '.join(str(k) for k in GROUP_ORDERS if k > 1)}) to --rotation-hypotheses")
    if any(not v > 0 for v in a.fpfh_voxels):
        ap.error("--fpfh-voxels must be positive metres")
    if "rgm" in a.methods and not Path(a.checkpoint).is_file():
        ap.error(f"--checkpoint: file not found: {a.checkpoint}")
    bench, frags = resolve_roots(a, ap)
    try:
        check_complete(bench, frags, a.splits)
    except IncompleteData as exc:
        print(f"real_3dmatch: error: {exc}", file=sys.stderr)
        return 1
    a.out.mkdir(parents=True, exist_ok=True)
    done = []
    for row in plan_rows(a.splits, a.methods, a.fpfh_voxels, a.orientations, a.rotate, a.estimators,
                         a.rotation_hypotheses, a.rotation_frame, a.moved_cloud):
        lists = subset_lists(bench, row.split, a.every, a.out)
        print(f"[real_3dmatch] {row.split}: {row.title} -> {a.out / row.split / row.label}", file=sys.stderr)
        done.append((row, run_row(row, lists, frags, a.out, a)))
    which = "all pairs" if a.every == 1 else f"every {a.every}th pair of each scene (gt.log order)"
    if a.max_pairs:
        which += f", then the first {a.max_pairs} pairs of each split"
    header = [f"# Real 3DMatch / 3DLoMatch benchmark ({which})", "",
              f"`python -m benchmarks.real_3dmatch {shlex.join(argv if argv is not None else sys.argv[1:])}`, "
              f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC", "",
              f"- lists: {bench}; fragments: {frags}",
              "- RR: official (gt.info RMSE <= 0.2 m, pairs with j - i > 1), scene- and pair-averaged; "
              "FMR / IR on all pairs, scene-averaged"]
    if "rgm" in a.methods:
        sha = hashlib.sha256(Path(a.checkpoint).read_bytes()).hexdigest()[:12]
        header.append(f"- RGM: checkpoint {a.checkpoint} (sha256 {sha}...), top-{a.num_corr} correspondences, "
                      f"its config's tau, voxel and RANSAC")
    if "rotated" in a.orientations:
        header.append(f"- rotated: each pair's target fragment (fragment i) turned about its centroid by a "
                      f"rotation uniform over SO(3), seeded by {a.rotate} and the pair (rgm-benchmark --rotate "
                      f"{a.rotate})")
    if "heading" in a.orientations:
        header.append(f"- heading-turned: each pair's target fragment turned about its centroid and its own y axis "
                      f"(the first camera's down axis) by an angle uniform over the circle, seeded by {a.rotate} "
                      f"and the pair (rgm-benchmark --rotate {a.rotate} --rotate-about heading)")
    report = format_report(done, header)
    (a.out / "real_3dmatch.md").write_text(report)
    (a.out / "real_3dmatch.json").write_text(json.dumps(
        [{"row": dataclasses.asdict(r), "label": r.label, "results": res} for r, res in done], indent=1))
    print(report)
    print(f"wrote {a.out / 'real_3dmatch.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
