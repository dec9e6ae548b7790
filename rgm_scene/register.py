"""Register one pair of scans with a checkpoint: ``rgm-register SRC TGT --out DIR``."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from rgm_scene.checkpoint import load_model
from rgm_scene.data.threedmatch import load_fragment
from rgm_scene.data.transforms import apply_transform
from rgm_scene.pipeline import register, scan_warnings

log = logging.getLogger("rgm_scene.register")


def register_files(src_path, tgt_path, checkpoint, out_dir, device="auto", tau=None, num_corr=None,
                   seed=0, refine: bool = True) -> dict:
    """Estimate T mapping SRC into TGT; write transform.txt, aligned_src.ply, correspondences.csv,
    alignment.png and summary.json into ``out_dir``. Inputs: .ply / .pcd / .npy, metres.
    ``refine``: point-to-plane ICP from the RANSAC estimate (the checkpoint config's icp_distances),
    on by default here because one pair wants the best transform, not the paper's protocol."""
    model, cfg, dev = load_model(checkpoint, device)
    # float64: the pipeline centres each cloud before the float32 network sees it
    src_full = load_fragment(src_path, dtype=np.float64)
    tgt_full = load_fragment(tgt_path, dtype=np.float64)
    for cloud, name in ((src_full, "src"), (tgt_full, "tgt")):
        for warning in scan_warnings(cloud, cfg, name):
            log.warning(warning)
    reg = register(model, src_full, tgt_full, cfg, dev, seed=seed, tau=tau, num_corr=num_corr,
                   refine="icp" if refine else "none")
    corr = reg.correspondences
    tau = cfg.matching.tau if tau is None else float(tau)
    if reg.transform is None:
        raise RuntimeError(f"only {len(corr)} confident correspondences at tau={tau} (at least 3 needed): "
                           f"registration failed; a lower --tau keeps more")
    T = reg.transform

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.savetxt(out / "transform.txt", T, fmt="%.10f")
    write_ply(out / "aligned_src.ply", apply_transform(src_full, T))
    with open(out / "correspondences.csv", "w") as fh:
        fh.write("src_x,src_y,src_z,tgt_x,tgt_y,tgt_z,score\n")
        for a, b, s in zip(corr.src, corr.tgt, corr.scores):
            fh.write(",".join(f"{v:.5f}" for v in (*a, *b)) + f",{s:.6f}\n")
    plot_alignment(out / "alignment.png", reg.src, reg.tgt, apply_transform(reg.src, T))
    summary = {"transform": T.tolist(), "n_correspondences": int(len(corr)), "tau": tau,
               "n_src_points": int(len(reg.src)), "n_tgt_points": int(len(reg.tgt)),
               "refine": reg.refine, "transform_ransac": reg.ransac_transform.tolist(),
               "icp_distances": list(cfg.matching.icp_distances) if reg.refine == "icp" else None,
               "test_time_passes": reg.pair.passes, "test_time_pass_kept": reg.pair.pass_kept}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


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
