"""Register one pair of scans with a checkpoint: ``rgm-register SRC TGT --out DIR``."""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from rgm_scene.checkpoint import load_model
from rgm_scene.config import check_rotation_args, with_rotation_search
from rgm_scene.confidence import RULE, evidence
from rgm_scene.data.threedmatch import load_fragment
from rgm_scene.geometry import apply_transform
from rgm_scene.outputs import OutputSet, out_dir_problem, output_lock
from rgm_scene.pipeline import register, scan_warnings

log = logging.getLogger(__name__)


# in the order they are renamed into place: summary.json last marks a finished run
OUTPUTS = ("transform.txt", "aligned_src.ply", "correspondences.csv", "alignment.png", "summary.json")


def register_files(src_path, tgt_path, checkpoint, out_dir, device="auto", tau=None, num_corr=None,
                   seed=0, refine: bool = True, show: bool = False, max_superpoints: Optional[int] = None,
                   estimator: Optional[str] = None, rotation_hypotheses: Optional[int] = None,
                   rotation_frame: Optional[str] = None, moved_cloud: Optional[str] = None) -> dict:
    """Estimate T mapping SRC into TGT; write transform.txt, aligned_src.ply, correspondences.csv,
    alignment.png and summary.json into ``out_dir``. Inputs: .ply / .pcd / .npy, metres.
    ``refine``: point-to-plane ICP from the RANSAC estimate (the checkpoint config's icp_distance_voxels),
    on by default here because one pair wants the best transform, not the paper's protocol.
    ``show``: then open an Open3D window on the result (:func:`show_alignment`).
    ``max_superpoints``: overrides the config's data.max_superpoints (the cap per cloud).
    ``estimator``: 'ransac' | 'sc2' (default: the checkpoint config's matching.estimator).
    ``rotation_hypotheses``: overrides matching.rotation_hypotheses (1 | 12 | 24 | 60, pass 1 once
    per element of that rotation group, for scans whose orientations differ by more than the
    model's training augmentation); ``rotation_frame`` overrides matching.rotation_frame
    ('manhattan': the 24 hypotheses come from the scans' Manhattan frames; it brings 24 when
    ``rotation_hypotheses`` is None); ``moved_cloud`` overrides matching.moved_cloud ('tgt': the
    hypotheses and pass 2 move tgt, the network sees src as given).

    ``out_dir`` is checked before any work and locked for the run; the previous run's outputs are
    removed first and the new ones appear together (rgm_scene.outputs), summary.json (with
    ``status`` "complete") only for a finished run; an input is never written over."""
    if num_corr is not None and not (isinstance(num_corr, int) and num_corr >= 3):
        raise ValueError(f"--num-corr must be an integer >= 3 (RANSAC needs 3 correspondences), got {num_corr!r}")
    check_rotation_args(rotation_hypotheses, rotation_frame, moved_cloud)
    problem = out_dir_problem(str(out_dir))
    if problem:
        raise ValueError(f"--out: {problem}")
    out = Path(out_dir)
    outputs = OutputSet(out, OUTPUTS)
    problem = outputs.problem([src_path, tgt_path, checkpoint])
    if problem:
        raise ValueError(problem)
    created = not out.exists()
    try:
        summary, shown = _register_locked(outputs, src_path, tgt_path, checkpoint, device, tau, num_corr, seed,
                                          refine, max_superpoints, estimator, rotation_hypotheses, rotation_frame,
                                          moved_cloud)
    except BaseException:
        if created:  # a failed run leaves no folder it made (only its lock would be in it)
            remove_if_only_lock(out)
        raise
    if show:
        log.info(f"results written to {out}; showing the aligned pair (close the window to finish)")
        show_alignment(*shown)
    return summary


def remove_if_only_lock(folder: Path) -> None:
    if folder.is_dir() and {p.name for p in folder.iterdir()} <= {".lock"}:
        (folder / ".lock").unlink(missing_ok=True)
        folder.rmdir()


def _register_locked(outputs: OutputSet, src_path, tgt_path, checkpoint, device, tau, num_corr, seed, refine,
                     max_superpoints, estimator=None, rotation_hypotheses=None, rotation_frame=None,
                     moved_cloud=None):
    """register_files' work under the lock of outputs.folder: (summary, show_alignment's arguments)."""
    with output_lock(outputs.folder, "rgm-register"):
        outputs.clear_previous()
        model, cfg, dev, _ = load_model(checkpoint, device)
        if max_superpoints is not None:
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, max_superpoints=int(max_superpoints)))
        cfg = with_rotation_search(cfg, rotation_hypotheses, rotation_frame, moved_cloud)
        # float64: the pipeline centres each cloud before the float32 network sees it
        src_full = load_fragment(src_path, dtype=np.float64)
        tgt_full = load_fragment(tgt_path, dtype=np.float64)
        for cloud, name in ((src_full, "src"), (tgt_full, "tgt")):
            for warning in scan_warnings(cloud, cfg, name):
                log.warning(warning)
        reg = register(model, src_full, tgt_full, cfg, dev, seed=seed, tau=tau, num_corr=num_corr,
                       refine="icp" if refine else "none", estimator=estimator)
        corr = reg.correspondences
        tau = reg.tau
        if reg.transform is None:
            raise RuntimeError(f"only {len(corr)} confident correspondences at tau={tau} (at least 3 needed): "
                               f"registration failed; a lower --tau keeps more")
        T = reg.transform
        ev = evidence(T, corr.src, corr.tgt, reg.src, reg.tgt, cfg.matching.ransac_distance)
        if ev["confidence"] == "low":
            log.warning(low_confidence_message(ev))
        summary = {"status": "complete", "transform": T.tolist(), "n_correspondences": int(len(corr)),
                   **ev, "inlier_distance": cfg.matching.ransac_distance, "confidence_rule": dict(RULE),
                   "tau": tau, "n_src_points": int(len(reg.src)), "n_tgt_points": int(len(reg.tgt)),
                   "refine": reg.refine, "transform_ransac": reg.ransac_transform.tolist(),
                   "icp_distances": cfg.icp_distances() if reg.refine == "icp" else None,
                   "test_time_passes": reg.pair.passes, "test_time_pass_kept": reg.pair.pass_kept,
                   "estimator": reg.estimator, "rotation_hypotheses": cfg.matching.rotation_hypotheses,
                   "rotation_frame": cfg.matching.rotation_frame, "moved_cloud": cfg.matching.moved_cloud}
        with outputs.writing():
            np.savetxt(outputs.temp("transform.txt"), T, fmt="%.10f")
            write_ply(outputs.temp("aligned_src.ply"), apply_transform(src_full, T))
            with open(outputs.temp("correspondences.csv"), "w") as fh:
                fh.write("src_x,src_y,src_z,tgt_x,tgt_y,tgt_z,score\n")
                for a, b, s in zip(corr.src, corr.tgt, corr.scores):
                    fh.write(",".join(f"{v:.5f}" for v in (*a, *b)) + f",{s:.6f}\n")
            plot_alignment(outputs.temp("alignment.png"), reg.src, reg.tgt, apply_transform(reg.src, T))
            outputs.temp("summary.json").write_text(json.dumps(summary, indent=2))
    return summary, (apply_transform(reg.src, T), reg.tgt, apply_transform(corr.src, T), corr.tgt,
                     cfg.matching.ransac_distance)


def low_confidence_message(ev: dict) -> str:
    return (f"low confidence: {ev['inlier_count']} inliers ({100 * ev['inlier_ratio']:.1f} % of the "
            f"correspondences), fitness {100 * ev['fitness']:.1f} %; the transform is likely wrong "
            f"(floors: {', '.join(f'{k} {v:g}' for k, v in RULE.items())})")


def display_problem() -> Optional[str]:
    """Why no window can open here, or None. On Linux and the BSDs a window needs an X11 or Wayland
    session (DISPLAY or WAYLAND_DISPLAY); macOS and Windows are assumed to have a desktop."""
    if sys.platform in ("darwin", "win32", "cygwin"):
        return None
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    return "no display to open a window on (neither DISPLAY nor WAYLAND_DISPLAY is set); alignment.png needs none"


# colours of the window, as in alignment.png (matplotlib's tab:orange / tab:blue)
SRC_COLOUR, TGT_COLOUR = (1.0, 0.498, 0.055), (0.122, 0.467, 0.706)
INLIER_COLOUR, OUTLIER_COLOUR = (0.173, 0.627, 0.173), (0.839, 0.153, 0.157)


def show_alignment(src_aligned: np.ndarray, tgt: np.ndarray, corr_src: np.ndarray, corr_tgt: np.ndarray,
                   inlier_distance: float, title: str = "rgm-register") -> list:
    """Open an Open3D window (blocks until it is closed) on the aligned source (orange), the target
    (blue) and one line per correspondence, green where its two ends lie within ``inlier_distance``
    metres after alignment (RANSAC's inliers), red elsewhere. src_aligned (N, 3), tgt (M, 3),
    corr_src / corr_tgt (K, 3): metres, all in the target's frame (src and corr_src already
    transformed). Returns the geometries drawn: [source cloud, target cloud, LineSet]."""
    import open3d as o3d

    def cloud(points, colour):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
        pcd.paint_uniform_color(colour)
        return pcd

    a = np.asarray(corr_src, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(corr_tgt, dtype=np.float64).reshape(-1, 3)
    k = len(a)
    lines = o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.concatenate([a, b])),
                                 o3d.utility.Vector2iVector(np.stack([np.arange(k), np.arange(k) + k], 1)
                                                            .astype(np.int32)))
    inlier = np.linalg.norm(a - b, axis=1) < inlier_distance
    lines.colors = o3d.utility.Vector3dVector(np.where(inlier[:, None], INLIER_COLOUR, OUTLIER_COLOUR))
    geometries = [cloud(src_aligned, SRC_COLOUR), cloud(tgt, TGT_COLOUR), lines]
    o3d.visualization.draw_geometries(geometries, window_name=title)
    return geometries


def write_ply(path, points: np.ndarray) -> None:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if not o3d.io.write_point_cloud(str(path), pcd):
        raise OSError(f"could not write {path}")


def plot_alignment(path, src: np.ndarray, tgt: np.ndarray, src_aligned: np.ndarray,
                   max_points: int = 20000) -> None:
    """Top-down (x-y) views of the pair before and after alignment, as a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    def sub(p):
        return p[rng.choice(len(p), size=min(len(p), max_points), replace=False)]
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    for ax, s, title in ((axes[0], src, "before"), (axes[1], src_aligned, "after")):
        t = sub(tgt)
        s = sub(s)
        ax.scatter(t[:, 0], t[:, 1], s=0.3, c="tab:blue", label="target")
        ax.scatter(s[:, 0], s[:, 1], s=0.3, c="tab:orange", label="source")
        ax.set_title(f"{title} alignment (top view)")
        ax.set_aspect("equal")
        ax.legend(loc="upper right", markerscale=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
