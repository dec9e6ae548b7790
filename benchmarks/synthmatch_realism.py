"""How real does SynthMatch look? The SynthMatch test split next to the real 3DMatch fragment pairs.

Usage:
    python -m benchmarks.synthmatch_realism --root data/synthmatch --out out/realism \\
        [--real ../shared/data/3dmatch] [--max-pairs N] [--seed 0]

Side by side, on the Synth3DMatch / Synth3DLoMatch test pairs and the real pairs in
``<real>/pairs`` (each fragment voxelised at 2.5 cm first, as the benchmarks use them):
- points per fragment;
- local geometry per point, from the PCA of its neighbours within 10 cm (eigenvalues l1 >= l2 >= l3):
  curvature (surface variation) l3 / (l1 + l2 + l3), "planar" when below 0.01 (flat to a few mm
  over the 10 cm disc); normal variation: the mean angle between a point's normal and its
  neighbours' normals (normals from 5 cm, as FPFH uses them);
- overlap histograms (the synthetic gt_overlap of every benchmark pair; the real official
  gt_overlap.log of 3DMatch / 3DLoMatch when present; the 7 real pairs);
- FPFH + RANSAC at identical settings (rgm_scene.fpfh.register_fpfh, 2.5 cm, 50k iterations):
  inlier ratio (IR, < 10 cm) and FMR (IR > 5 %) of its mutual matches, and registration recall
  (official gt.info RMSE < 0.2 m; the synthetic splits count j - i > 1 only, as the official RR).

The acceptance figure is the ratio of FPFH's mean IR on Synth3DMatch to its mean IR on the real
pairs that belong to 3DMatch (overlap > 30 %), measured in this same run; since IR grows with
overlap, the ratio is also given with the synthetic pairs weighed to the official 3DMatch overlap
histogram. Writes realism.json,
realism.md and realism.png to --out. Without the real data (no ``<real>/pairs``) the real side is
skipped with a message and only the synthetic figures are reported.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from rgm_scene.spatial import kdtree

from rgm_scene.data.gt_files import read_gt_log, read_gt_overlap
from rgm_scene.data.threedmatch import load_benchmark, load_fragment
from rgm_scene.geometry import voxelize
from rgm_scene.fpfh import register_fpfh
from rgm_scene.metrics import inlier_ratio, official_rmse
from rgm_scene.paths import default_synth_root, shared_3dmatch

REPO = Path(__file__).resolve().parents[1]

RADIUS = 0.10             # neighbourhood of the local PCA
NORMAL_RADIUS = 0.05      # as rgm_scene.fpfh estimates normals (2 x voxel)
PLANAR = 0.01             # curvature below this counts as planar
VOXEL = 0.025
CURV_BINS = np.linspace(0.0, 0.33, 34)
NVAR_BINS = np.linspace(0.0, 90.0, 31)
OV_BINS = np.linspace(0.0, 1.0, 21)


def local_geometry(points: np.ndarray, max_points: int = 6000, seed: int = 0) -> dict:
    """Per-point curvature (surface variation, dimensionless) and normal variation (degrees) of
    a fragment (N, 3) metres, on at most ``max_points`` seeded random query points (all points
    serve as neighbours). Points with fewer than 5 neighbours are skipped."""
    p = np.asarray(points, np.float64)
    tree = kdtree(p)
    rng = np.random.default_rng(seed)
    q = np.arange(len(p)) if len(p) <= max_points else np.sort(rng.choice(len(p), max_points, replace=False))

    def pca(idx_lists, centres):
        evals, evecs, keep = [], [], []
        for k, nb in enumerate(idx_lists):
            if len(nb) < 5:
                continue
            x = p[nb] - p[nb].mean(axis=0)
            w, v = np.linalg.eigh(x.T @ x / len(nb))
            evals.append(w)
            evecs.append(v[:, 0])
            keep.append(k)
        return np.array(evals), np.array(evecs), np.array(keep, dtype=np.int64)

    ev, _, keep = pca(tree.query_ball_point(p[q], RADIUS), q)
    curv = ev[:, 0] / np.maximum(ev.sum(axis=1), 1e-12)
    # Normals of the query points and of all their neighbours (5 cm), then the mean angle.
    nb10 = tree.query_ball_point(p[q[keep]], RADIUS)
    need = np.unique(np.concatenate([q[keep]] + [np.asarray(n, np.int64) for n in nb10]))
    _, nrm, ok = pca(tree.query_ball_point(p[need], NORMAL_RADIUS), need)
    normal = np.full((len(p), 3), np.nan)
    normal[need[ok]] = nrm
    nvar = []
    for qi, nb in zip(q[keep], nb10):
        n0 = normal[qi]
        m = normal[nb]
        m = m[np.isfinite(m[:, 0])]
        if not np.isfinite(n0[0]) or len(m) < 2:
            nvar.append(np.nan)
            continue
        nvar.append(np.degrees(np.arccos(np.clip(np.abs(m @ n0), 0, 1))).mean())
    nvar = np.array(nvar)
    return {"curvature": curv, "normal_variation": nvar[np.isfinite(nvar)],
            "planar_share": float(np.mean(curv < PLANAR))}


def _hist(x, bins) -> list:
    h, _ = np.histogram(np.clip(x, bins[0], bins[-1]), bins=bins)
    return (h / max(len(x), 1)).round(5).tolist()


def fpfh_pair(src, tgt, T_gt, seed: int, max_iteration: int) -> dict:
    """FPFH + RANSAC on one pair (src, tgt (N, 3) metres; T_gt (4, 4) src -> tgt): IR of its
    mutual matches, their number, the estimate (4, 4) and seconds."""
    res = register_fpfh(src, tgt, voxel_size=VOXEL, seed=seed, max_iteration=max_iteration)
    return {"ir": float(inlier_ratio(res["src_corr"], res["tgt_corr"], T_gt)),
            "n_matches": int(len(res["src_corr"])), "transform": res["transform"],
            "seconds": float(res["seconds"])}


# ---------------------------------------------------------------------------------------------
# The two sides


def real_pairs(real: Path):
    """The real pairs: name, benchmark, src and tgt voxelised at 2.5 cm, gt (src -> tgt), gt.info
    of the official benchmark (mapped into the pair's frames), overlap, j - i."""
    records = {}
    for split in ("3DMatch", "3DLoMatch"):
        if (real / "benchmarks" / split).is_dir():
            for r in load_benchmark(real / "benchmarks", split):
                records[(split, r.scene, r.i, r.j)] = r
    out = []
    for d in sorted(p for p in (real / "pairs").iterdir() if (p / "info.json").is_file()):
        info = json.loads((d / "info.json").read_text())
        T = np.loadtxt(d / "gt.txt")
        i, j = info["gt_log_entry"]
        rec = records.get((info["benchmark"], info["scene"], i, j))
        # The official RMSE works in the gt.log frames; the 3DSmoothNet pair's tgt was moved after
        # publication (gt.txt = D @ gt.log), so its estimates are mapped back with inv(D) there.
        disp = np.loadtxt(d / "T_displacement.txt") if (d / "T_displacement.txt").is_file() else np.eye(4)
        out.append(dict(name=d.name, bench=info["benchmark"], src=voxelize(np.load(d / "src.npy"), VOXEL),
                        tgt=voxelize(np.load(d / "tgt.npy"), VOXEL), T=T, rec=rec, disp=disp,
                        overlap=float(info["overlap_src_in_tgt_3.75cm"]), gap=j - i, fragments=[(info["scene"], info["src_fragment"]),
                                                            (info["scene"], info["tgt_fragment"])]))
    return out


def synth_pairs(root: Path, bench: str, max_pairs, rng):
    recs = load_benchmark(root, bench)
    if max_pairs is not None and len(recs) > max_pairs:
        recs = [recs[k] for k in np.sort(rng.choice(len(recs), max_pairs, replace=False))]
    return recs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=default_synth_root())
    ap.add_argument("--real", type=Path, default=shared_3dmatch())
    ap.add_argument("--out", type=Path, default=REPO / "out" / "realism")
    ap.add_argument("--max-pairs", type=int, default=None,
                    help="FPFH on at most this many pairs per synthetic split (seeded sample)")
    ap.add_argument("--max-fragments", type=int, default=40,
                    help="local geometry on at most this many synthetic fragments (seeded sample)")
    ap.add_argument("--max-iteration", type=int, default=50000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.max_pairs is not None and args.max_pairs < 1:
        ap.error("--max-pairs must be >= 1")
    for b in ("Synth3DMatch", "Synth3DLoMatch"):
        if not (args.root / b).is_dir():
            print(f"synthmatch_realism: error: {args.root / b} not found (generate the test split: "
                  f"python -m rgm_scene.synthmatch --root {args.root} --split test)", file=sys.stderr)
            return 2
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    result = {"settings": {"voxel": VOXEL, "pca_radius": RADIUS, "normal_radius": NORMAL_RADIUS,
                           "planar_below": PLANAR, "fpfh_max_iteration": args.max_iteration,
                           "max_pairs": args.max_pairs, "seed": args.seed, "root": str(args.root)}}
    manifest = args.root / "manifest.json"
    if manifest.is_file():
        m = json.loads(manifest.read_text())
        result["settings"]["generator_version"] = m.get("version")

    # --- the real side -------------------------------------------------------------------------
    have_real = (args.real / "pairs").is_dir()
    real = real_pairs(args.real) if have_real else []
    if not have_real:
        print(f"[realism] real 3DMatch pairs not found at {args.real / 'pairs'}: the real side is skipped "
              f"(pass --real <shared/data/3dmatch>)", flush=True)

    # --- fragments: counts and local geometry ---------------------------------------------------
    frag_files = sorted(args.root.glob("synth-test-*/cloud_bin_*.npy"))
    counts = [int(np.load(f, mmap_mode="r").shape[0]) for f in frag_files]
    sample = [frag_files[k] for k in np.sort(rng.choice(len(frag_files), min(args.max_fragments, len(frag_files)),
                                                        replace=False))]
    sides = {"synth": {"points": counts, "geometry": [local_geometry(load_fragment(f), seed=args.seed) for f in sample]}}
    if real:
        uniq = {}
        for r in real:
            for key, pts in zip(r["fragments"], (r["src"], r["tgt"])):
                uniq.setdefault(key, pts)
        sides["real"] = {"points": [len(v) for v in uniq.values()],
                         "geometry": [local_geometry(v, seed=args.seed) for v in uniq.values()]}
    for name, s in sides.items():
        g = s.pop("geometry")
        curv = np.concatenate([x["curvature"] for x in g])
        nvar = np.concatenate([x["normal_variation"] for x in g])
        s.update(fragments=len(s["points"]), points_median=float(np.median(s["points"])),
                 points_range=[int(min(s["points"])), int(max(s["points"]))],
                 planar_share=float(np.mean([x["planar_share"] for x in g])),
                 curvature_median=float(np.median(curv)), normal_variation_median=float(np.median(nvar)),
                 curvature_hist=_hist(curv, CURV_BINS), normal_variation_hist=_hist(nvar, NVAR_BINS))
        print(f"[realism] {name}: {s['fragments']} fragments, points median {s['points_median']:.0f} "
              f"{s['points_range']}, planar {100 * s['planar_share']:.1f} %, curvature median "
              f"{s['curvature_median']:.4f}, normal variation median {s['normal_variation_median']:.1f} deg", flush=True)
    result["fragments"] = sides

    # --- overlaps ----------------------------------------------------------------------------
    ov = {}
    for b in ("Synth3DMatch", "Synth3DLoMatch"):
        vals = []
        for scene in sorted(d for d in (args.root / b).iterdir() if d.is_dir()):
            o = {(i, j): v for i, j, v in read_gt_overlap(scene / "gt_overlap.log")}
            vals += [o[(i, j)] for i, j, _, _ in read_gt_log(scene / "gt.log")]
        ov[b] = vals
    for b in ("3DMatch", "3DLoMatch"):
        bdir = args.real / "benchmarks" / b
        if bdir.is_dir():
            vals = []
            for scene in sorted(d for d in bdir.iterdir() if d.is_dir()):
                o = {(i, j): v for i, j, v in read_gt_overlap(scene / "gt_overlap.log")}
                vals += [o[(i, j)] for i, j, _, _ in read_gt_log(scene / "gt.log")]
            ov[b] = vals
    result["overlaps"] = {k: {"pairs": len(v), "median": float(np.median(v)), "hist": _hist(np.array(v), OV_BINS)}
                          for k, v in ov.items()}

    # --- FPFH + RANSAC -----------------------------------------------------------------------
    rows = []
    for b in ("Synth3DMatch", "Synth3DLoMatch"):
        recs = synth_pairs(args.root, b, args.max_pairs, rng)
        cache = {}

        def frag(scene, k):
            if (scene, k) not in cache:
                cache[(scene, k)] = load_fragment(args.root / scene / f"cloud_bin_{k}.npy")
            return cache[(scene, k)]
        t0 = time.perf_counter()
        for r in recs:
            row = fpfh_pair(frag(r.scene, r.j), frag(r.scene, r.i), r.transform, args.seed, args.max_iteration)
            rmse = official_rmse(row.pop("transform"), r.transform, r.information)
            rows.append(dict(side="synth", bench=b, pair=f"{r.scene}/{r.i}-{r.j}", overlap=float(r.overlap),
                             rr_counted=r.j - r.i > 1, rmse=float(rmse), success=bool(rmse < 0.2), **row))
        print(f"[realism] FPFH on {len(recs)} {b} pairs: {time.perf_counter() - t0:.0f} s", flush=True)
    for r in real:
        row = fpfh_pair(r["src"], r["tgt"], r["T"], args.seed, args.max_iteration)
        T_est = row.pop("transform")
        rec = r["rec"]
        # The official RMSE works in the gt.log frames; the 3DSmoothNet pair's tgt was moved after
        # publication (gt.txt = D @ gt.log), so its estimate maps back through inv(D).
        rmse = official_rmse(np.linalg.inv(r["disp"]) @ T_est, rec.transform, rec.information) \
            if rec is not None else float("nan")
        rows.append(dict(side="real", bench=r["bench"], pair=r["name"], overlap=r["overlap"],
                         rr_counted=r["gap"] > 1, rmse=float(rmse), success=bool(rmse < 0.2), **row))
        print(f"[realism] real {r['name']}: IR {100 * row['ir']:.1f} %, RMSE {rmse:.3f} m", flush=True)
    result["pairs"] = rows
    result["summary"] = summary = summarize(rows)
    if "3DMatch" in ov and "Synth3DMatch" in summary:
        # Overlap control: IR grows with overlap, so also weigh the synthetic pairs to the official
        # 3DMatch overlap histogram (0.1 bins from 0.3) and report that mean and its ratio too.
        edges = np.r_[np.arange(0.3, 0.85, 0.1), 1.01]
        real_h, _ = np.histogram(ov["3DMatch"], bins=edges)
        syn = [r for r in rows if r["side"] == "synth" and r["bench"] == "Synth3DMatch"]
        so = np.array([r["overlap"] for r in syn])
        sir = np.array([r["ir"] for r in syn])
        k = np.clip(np.digitize(so, edges) - 1, 0, len(edges) - 2)
        means = [(real_h[b], sir[k == b].mean()) for b in range(len(edges) - 1) if (k == b).any()]
        w_ir = sum(h * m for h, m in means) / max(sum(h for h, _ in means), 1)
        summary["Synth3DMatch"]["ir_mean_overlap_weighted"] = float(w_ir)
        if "real_3DMatch" in summary:
            summary["ir_ratio_overlap_weighted"] = float(w_ir / max(summary["real_3DMatch"]["ir_mean"], 1e-12))
    if summary.get("ir_ratio") is not None:
        print(f"[realism] FPFH mean IR: Synth3DMatch {100 * summary['Synth3DMatch']['ir_mean']:.2f} % vs real 3DMatch "
              f"pairs {100 * summary['real_3DMatch']['ir_mean']:.2f} %: ratio {summary['ir_ratio']:.2f} "
              f"(target within a factor of 1.5: {'met' if summary['ir_ratio_ok'] else 'NOT met'})", flush=True)
    result["seconds"] = time.perf_counter() - t_start
    (args.out / "realism.json").write_text(json.dumps(result, indent=1))
    (args.out / "realism.md").write_text(markdown(result))
    plot(result, args.out / "realism.png")
    if "ir_ratio_overlap_weighted" in summary:
        print(f"[realism] overlap-weighted to official 3DMatch: IR {100 * summary['Synth3DMatch']['ir_mean_overlap_weighted']:.2f} %, "
              f"ratio {summary['ir_ratio_overlap_weighted']:.2f}", flush=True)
    print(f"[realism] {time.perf_counter() - t_start:.0f} s; wrote {args.out}/realism.json, realism.md, realism.png",
          flush=True)
    return 0


def summarize(rows) -> dict:
    """Mean IR, FMR (IR > 5 %) and RR (official RMSE < 0.2 m, pairs with j - i > 1) per group."""
    groups = {"Synth3DMatch": [r for r in rows if r["side"] == "synth" and r["bench"] == "Synth3DMatch"],
              "Synth3DLoMatch": [r for r in rows if r["side"] == "synth" and r["bench"] == "Synth3DLoMatch"],
              "real_3DMatch": [r for r in rows if r["side"] == "real" and r["bench"] == "3DMatch"],
              "real_3DLoMatch": [r for r in rows if r["side"] == "real" and r["bench"] == "3DLoMatch"],
              "real_all": [r for r in rows if r["side"] == "real"]}
    out = {}
    for name, g in groups.items():
        if not g:
            continue
        rr = [r["success"] for r in g if r["rr_counted"] and np.isfinite(r["rmse"])]
        out[name] = {"pairs": len(g), "ir_mean": float(np.mean([r["ir"] for r in g])),
                     "ir_median": float(np.median([r["ir"] for r in g])),
                     "fmr": float(np.mean([r["ir"] > 0.05 for r in g])),
                     "rr": float(np.mean(rr)) if rr else None, "rr_pairs": len(rr),
                     "registered": int(sum(r["success"] for r in g)),
                     "overlap_mean": float(np.mean([r["overlap"] for r in g]))}
    if "Synth3DMatch" in out and "real_3DMatch" in out:
        ratio = out["Synth3DMatch"]["ir_mean"] / max(out["real_3DMatch"]["ir_mean"], 1e-12)
        out["ir_ratio"] = ratio
        out["ir_ratio_ok"] = bool(1 / 1.5 <= ratio <= 1.5)
    return out


def markdown(result) -> str:
    s, f = result["summary"], result["fragments"]
    lines = ["# SynthMatch realism", "",
             f"Generator version {result['settings'].get('generator_version')}, root `{result['settings']['root']}`; "
             f"FPFH + RANSAC (rgm_scene.fpfh.register_fpfh, voxel {VOXEL} m, "
             f"{result['settings']['fpfh_max_iteration']} iterations), max pairs per synthetic split "
             f"{result['settings']['max_pairs']}.", "",
             "| fragments | count | points (median, range) | planar share | curvature median | normal variation median |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, x in f.items():
        lines.append(f"| {name} | {x['fragments']} | {x['points_median']:.0f} ({x['points_range'][0]}-"
                     f"{x['points_range'][1]}) | {100 * x['planar_share']:.1f} % | {x['curvature_median']:.4f} | "
                     f"{x['normal_variation_median']:.1f} deg |")
    lines += ["", "| FPFH + RANSAC | pairs | mean overlap | IR mean | IR median | FMR | RR (j - i > 1) | registered |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, x in s.items():
        if isinstance(x, dict):
            rr = "n/a" if x["rr"] is None else f"{100 * x['rr']:.1f} % of {x['rr_pairs']}"
            lines.append(f"| {name} | {x['pairs']} | {x['overlap_mean']:.2f} | {100 * x['ir_mean']:.2f} % | "
                         f"{100 * x['ir_median']:.2f} % | {100 * x['fmr']:.1f} % | {rr} | {x['registered']} |")
    if "ir_ratio" in s:
        lines += ["", f"Mean IR ratio Synth3DMatch / real 3DMatch pairs: **{s['ir_ratio']:.2f}** "
                      f"(target: within a factor of 1.5, i.e. 0.67-1.5: {'met' if s['ir_ratio_ok'] else 'not met'})."]
    if "ir_ratio_overlap_weighted" in s:
        lines += [f"With the synthetic pairs weighed to the official 3DMatch overlap histogram: IR "
                  f"{100 * s['Synth3DMatch']['ir_mean_overlap_weighted']:.2f} %, ratio {s['ir_ratio_overlap_weighted']:.2f}."]
    real = [r for r in result["pairs"] if r["side"] == "real"]
    if real:
        lines += ["", "| real pair | benchmark | overlap | IR | official RMSE | success |", "| --- | --- | --- | --- | --- | --- |"]
        for r in real:
            lines.append(f"| {r['pair']} | {r['bench']} | {r['overlap']:.3f} | {100 * r['ir']:.2f} % | "
                         f"{r['rmse']:.3f} m | {'yes' if r['success'] else 'no'} |")
    return "\n".join(lines) + "\n"


def plot(result, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    f = result["fragments"]
    fig, ax = plt.subplots(2, 3, figsize=(16, 9))
    colours = {"synth": "tab:blue", "real": "tab:red"}
    for name, x in f.items():
        ax[0, 0].hist(x["points"], bins=20, alpha=0.5, density=True, label=f"{name} ({x['fragments']})",
                      color=colours.get(name))
        c = 0.5 * (CURV_BINS[1:] + CURV_BINS[:-1])
        ax[0, 1].plot(c, x["curvature_hist"], label=f"{name}: planar {100 * x['planar_share']:.0f} %",
                      color=colours.get(name))
        n = 0.5 * (NVAR_BINS[1:] + NVAR_BINS[:-1])
        ax[0, 2].plot(n, x["normal_variation_hist"], label=name, color=colours.get(name))
    ax[0, 0].set(title="points per fragment (2.5 cm)", xlabel="points")
    ax[0, 1].axvline(PLANAR, color="grey", ls=":")
    ax[0, 1].set(title="curvature l3 / (l1 + l2 + l3), 10 cm", xlabel="curvature", ylabel="share of points")
    ax[0, 2].set(title="normal variation within 10 cm", xlabel="degrees", ylabel="share of points")
    o = 0.5 * (OV_BINS[1:] + OV_BINS[:-1])
    for name, x in result["overlaps"].items():
        ax[1, 0].plot(o, x["hist"], label=f"{name} ({x['pairs']})", ls="-" if name.startswith("Synth") else "--")
    ax[1, 0].set(title="overlap of the benchmark pairs", xlabel="overlap", ylabel="share of pairs")
    rows = result["pairs"]
    for side, bench, colour in (("synth", "Synth3DMatch", "tab:blue"), ("synth", "Synth3DLoMatch", "tab:cyan"),
                                ("real", "3DMatch", "tab:red"), ("real", "3DLoMatch", "tab:orange")):
        g = [r for r in rows if r["side"] == side and r["bench"] == bench]
        if g:
            ax[1, 1].scatter([r["overlap"] for r in g], [100 * r["ir"] for r in g], s=18, color=colour,
                             label=f"{side} {bench} ({len(g)})")
    ax[1, 1].set(title="FPFH inlier ratio of mutual matches", xlabel="overlap", ylabel="IR %")
    s = result["summary"]
    names = [k for k, v in s.items() if isinstance(v, dict)]
    ax[1, 2].bar(np.arange(len(names)) - 0.2, [100 * s[k]["ir_mean"] for k in names], 0.4, label="IR mean %")
    ax[1, 2].bar(np.arange(len(names)) + 0.2, [100 * s[k]["fmr"] for k in names], 0.4, label="FMR %")
    ax[1, 2].set_xticks(np.arange(len(names)), names, rotation=20)
    ax[1, 2].set(title="FPFH + RANSAC" + (f": IR ratio {s['ir_ratio']:.2f}" if "ir_ratio" in s else ""))
    for a in ax.ravel():
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
