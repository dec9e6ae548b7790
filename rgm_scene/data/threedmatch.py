"""The official 3DMatch / 3DLoMatch benchmark layout: pair lists, fragment loaders and the Dataset.

Layout: ``<root>/<split>/<scene>/{gt.log, gt.info, gt_overlap.log}`` and fragments
``<fragment_root>/<scene>/cloud_bin_<k>.{ply,pcd,npy,pth}``.

Convention (checked numerically on the real data, see shared/data/3dmatch/README.md): a gt.log
block ``i j N`` followed by a 4x4 T maps fragment j into fragment i's frame. In this project
src = fragment j, tgt = fragment i, and T maps src into tgt. The gt files themselves are read and
written by rgm_scene.data.gt_files.
"""
from __future__ import annotations

import logging
import pickle
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch.utils.data

from rgm_scene.atomic import atomic_write
from rgm_scene.data.gt_files import read_gt_info, read_gt_log, read_gt_overlap
from rgm_scene.geometry import (apply_transform, inverse_transform, random_rotation, to_float32,
                                uniform_rotation, voxelize, yaw_rotation)

_log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# Pair records: benchmark folders and pkl pair lists
# --------------------------------------------------------------------------------------------

@dataclass
class PairRecord:
    """One registration pair: src = fragment j, tgt = fragment i, ``transform`` maps src into tgt.

    ``information`` is the (6, 6) gt.info matrix (None when unknown), ``overlap`` the stored
    overlap (nan when unknown; note that each source defines it slightly differently),
    ``n_fragments`` the scene's fragment count (-1 when unknown) and ``src_path`` / ``tgt_path``
    fragment files relative to the fragment root (None: ``<scene>/cloud_bin_<k>.<ext>``).
    """
    scene: str
    i: int
    j: int
    transform: np.ndarray
    information: Optional[np.ndarray] = None
    overlap: float = float("nan")
    n_fragments: int = -1
    src_path: Optional[str] = None
    tgt_path: Optional[str] = None


def list_scenes(root, split: str) -> List[str]:
    """Scene folders of ``<root>/<split>`` holding a gt.log, sorted by name (for the 8 official
    test scenes this is also the order of the benchmark tables and of the Predator pkl files)."""
    base = Path(root) / split
    if not base.is_dir():
        raise FileNotFoundError(f"benchmark split folder not found: {base}")
    scenes = sorted(p.name for p in base.iterdir() if (p / "gt.log").is_file())
    if not scenes:
        raise ValueError(f"no <scene>/gt.log found under {base}")
    return scenes


def every_nth(records: List[PairRecord], every: int) -> List[PairRecord]:
    """Every ``every``-th record of each scene, in their order, each scene's first included (1: all):
    a subset that keeps every scene, where ``max_pairs`` would keep the first scenes only."""
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a positive integer, got {every!r}")
    rank: Dict[str, int] = {}
    kept = []
    for r in records:
        k = rank[r.scene] = rank.get(r.scene, -1) + 1
        if k % every == 0:
            kept.append(r)
    return kept


def load_benchmark(root, split: str) -> List[PairRecord]:
    """All pairs of ``<root>/<split>/<scene>/gt.log`` (scenes sorted by name, gt.log order within a
    scene), with information from gt.info (required, pairs must match gt.log) and overlap from
    gt_overlap.log when present."""
    records: List[PairRecord] = []
    for scene in list_scenes(root, split):
        folder = Path(root) / split / scene
        log = read_gt_log(folder / "gt.log")
        info_path = folder / "gt.info"
        info = read_gt_info(info_path)
        for idx, ((i, j, n, _), (ii, jj, nn, _)) in enumerate(zip(log, info)):
            if (i, j, n) != (ii, jj, nn):
                raise ValueError(f"{info_path}:{idx * 7 + 1}: pair ({ii}, {jj}, {nn}) does not match "
                                 f"block {idx + 1} of {folder / 'gt.log'} (line {idx * 5 + 1}: "
                                 f"({i}, {j}, {n}))")
        if len(log) != len(info):
            short, k = ("gt.info", len(info)) if len(info) < len(log) else ("gt.log", len(log))
            raise ValueError(f"{info_path}:{len(info) * 7 + 1 if len(info) < len(log) else len(log) * 7 + 1}: "
                             f"gt.info has {len(info)} blocks but {folder / 'gt.log'} has {len(log)} "
                             f"({short} ends after block {k})")
        overlaps = {}
        ov_path = folder / "gt_overlap.log"
        if ov_path.is_file():
            overlaps = {(a, b): o for a, b, o in read_gt_overlap(ov_path)}
        for (i, j, n, T), (_, _, _, lam) in zip(log, info):
            records.append(PairRecord(scene=scene, i=i, j=j, transform=T, information=lam,
                                      overlap=float(overlaps.get((i, j), float("nan"))), n_fragments=n))
    return records


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Unpickler that refuses every global except numpy's array/scalar reconstruction, so a pair
    list cannot run arbitrary code while it is read."""
    _ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"), ("numpy", "dtype"),
    }

    def find_class(self, module, name):
        if (module, name) in self._ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"global {module}.{name} is not allowed in a pair list")


_FRAG_RE = re.compile(r"cloud_bin_(\d+)\.[A-Za-z0-9]+$")


def _scene_and_index(path: str, where: str):
    m = _FRAG_RE.search(path)
    if not m:
        raise ValueError(f"{where}: fragment path {path!r} is not '<scene>/cloud_bin_<k>.<ext>'")
    scene = PurePosixPath(path.replace("\\", "/")).parent.name
    if not scene:
        raise ValueError(f"{where}: fragment path {path!r} has no scene folder")
    return scene, int(m.group(1))


def _rigid(R, t, where: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"{where}: rotation must be (3, 3) and translation 3 values, "
                         f"got {R.shape} and {t.shape}")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{where}: transform holds NaN or inf")
    return T


def load_pair_list(path, fmt: str = "auto") -> List[PairRecord]:
    """Read a pkl pair list into records in file order, converted to src = j, tgt = i.

    ``fmt``: ``"predator"`` (dict of lists src/tgt/rot/trans/overlap, tgt = rot @ src + trans),
    ``"geotransformer"`` (list of dicts pcd0/pcd1/rotation/translation/overlap, pcd0 = ref = our
    tgt, pcd0 = rotation @ pcd1 + translation) or ``"auto"``. Only numpy arrays and scalars are
    accepted inside the pickle. Paths are kept as stored (relative to the fragment root).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pair list not found: {path}")
    if fmt not in ("auto", "predator", "geotransformer"):
        raise ValueError(f"fmt must be 'auto', 'predator' or 'geotransformer', got {fmt!r}")
    try:
        with open(path, "rb") as f:
            data = _NumpyOnlyUnpickler(f).load()
    except Exception as exc:  # a damaged pickle raises many types (UnicodeDecodeError, KeyError, ...)
        raise ValueError(f"{path}: not a readable pair list ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:200]})") from None
    if fmt == "auto":
        if isinstance(data, dict) and {"src", "tgt", "rot", "trans"} <= set(data):
            fmt = "predator"
        elif isinstance(data, list) and data and isinstance(data[0], dict) and {"pcd0", "pcd1"} <= set(data[0]):
            fmt = "geotransformer"
        else:
            raise ValueError(f"{path}: neither a Predator dict (src/tgt/rot/trans) nor a GeoTransformer "
                             f"list of dicts (pcd0/pcd1/rotation/translation)")
    records = []
    if fmt == "predator":
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a Predator pair list is a dict, got {type(data).__name__}")
        missing = {"src", "tgt", "rot", "trans"} - set(data)
        if missing:
            raise ValueError(f"{path}: Predator pair list lacks keys {sorted(missing)}")
        n = len(data["src"])
        for key in ("tgt", "rot", "trans"):
            if len(data[key]) != n:
                raise ValueError(f"{path}: '{key}' has {len(data[key])} entries, 'src' has {n}")
        ov = data.get("overlap")
        for k in range(n):
            where = f"{path} entry {k}"
            src, tgt = str(data["src"][k]), str(data["tgt"][k])
            scene, j = _scene_and_index(src, where)
            scene_t, i = _scene_and_index(tgt, where)
            if scene != scene_t:
                raise ValueError(f"{where}: src and tgt come from different scenes ({src}, {tgt})")
            records.append(PairRecord(scene=scene, i=i, j=j,
                                      transform=_rigid(data["rot"][k], data["trans"][k], where),
                                      overlap=float(ov[k]) if ov is not None else float("nan"),
                                      src_path=src, tgt_path=tgt))
    else:
        if not isinstance(data, list):
            raise ValueError(f"{path}: a GeoTransformer pair list is a list, got {type(data).__name__}")
        for k, d in enumerate(data):
            where = f"{path} entry {k}"
            if not isinstance(d, dict) or not {"pcd0", "pcd1", "rotation", "translation"} <= set(d):
                raise ValueError(f"{where}: needs keys pcd0, pcd1, rotation, translation")
            tgt, src = str(d["pcd0"]), str(d["pcd1"])
            scene, i = _scene_and_index(tgt, where)
            _, j = _scene_and_index(src, where)
            scene = str(d.get("scene_name", scene))
            i, j = int(d.get("frag_id0", i)), int(d.get("frag_id1", j))
            records.append(PairRecord(scene=scene, i=i, j=j,
                                      transform=_rigid(d["rotation"], d["translation"], where),
                                      overlap=float(d.get("overlap", float("nan"))),
                                      src_path=src, tgt_path=tgt))
    return records


def write_pair_list(records: Sequence[PairRecord], path, ext: str = ".pth") -> None:
    """Write ``records`` as a Predator-style pkl pair list that load_pair_list reads back into the
    same pairs: src = ``<scene>/cloud_bin_<j><ext>`` (or the record's src_path), tgt likewise for
    i, rot / trans of the record's transform (tgt = rot @ src + trans), overlap."""
    data = {"src": [], "tgt": [], "rot": [], "trans": [], "overlap": []}
    for r in records:
        T = np.asarray(r.transform, dtype=np.float64)
        data["src"].append(r.src_path or f"{r.scene}/cloud_bin_{r.j}{ext}")
        data["tgt"].append(r.tgt_path or f"{r.scene}/cloud_bin_{r.i}{ext}")
        data["rot"].append(T[:3, :3].copy())
        data["trans"].append(T[:3, 3:4].copy())
        data["overlap"].append(float(r.overlap))
    with atomic_write(path, "wb") as fh:
        pickle.dump(data, fh, protocol=4)


# --------------------------------------------------------------------------------------------
# Fragments
# --------------------------------------------------------------------------------------------

FRAGMENT_EXTENSIONS = (".npy", ".ply", ".pcd", ".pth")


def load_fragment(path, dtype=np.float32) -> np.ndarray:
    """Read a fragment as (N, 3) metres from .ply/.pcd (Open3D), .npy or .pth: float32 (refused when
    the coordinates are too far from the origin for float32), or float64 with ``dtype=np.float64``.

    A .pth (Predator's and GeoTransformer's fragments: torch.save of an array) is read with
    ``weights_only=True`` and only numpy's array reconstruction allowed, so it cannot run code.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"fragment file not found: {path}")
    ext = path.suffix.lower()
    if ext in FRAGMENT_EXTENSIONS and path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file (0 bytes), not a {ext} point cloud")
    if ext in (".ply", ".pcd"):
        import open3d as o3d
        pts = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    elif ext == ".npy":
        try:
            pts = np.load(path, allow_pickle=False)
        except (ValueError, EOFError, OSError) as exc:  # truncated: EOFError or a short-read ValueError
            msg = " ".join(str(exc).split()) or type(exc).__name__
            raise ValueError(f"{path}: cannot read as a plain .npy array ({msg[:200]})") from None
    elif ext == ".pth":
        pts = _load_pth(path)
    else:
        raise ValueError(f"{path}: unsupported fragment extension {ext!r} (use one of {FRAGMENT_EXTENSIONS})")
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{path}: expected an (N, 3) point array, got shape {pts.shape}")
    if pts.shape[0] == 0:
        raise ValueError(f"{path}: empty point cloud")
    if np.iscomplexobj(pts):  # the real part alone would be registered
        raise ValueError(f"{path}: points must be real numbers, got complex dtype {pts.dtype}")
    if not np.issubdtype(pts.dtype, np.number):
        raise ValueError(f"{path}: points must be numeric, got dtype {pts.dtype}")
    if np.issubdtype(pts.dtype, np.integer):
        _log.warning(f"{path}: integer coordinates ({pts.dtype}) are taken as metres; if they are "
                     f"millimetres or centimetres, convert them to metres (float) first")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{path}: point cloud holds NaN or inf coordinates")
    if np.dtype(dtype) == np.float64:
        return pts.astype(np.float64)
    return to_float32(pts, str(path))


def _load_pth(path: Path) -> np.ndarray:
    import torch
    from torch.serialization import safe_globals

    core = getattr(np, "_core", None) or np.core  # numpy 2 / numpy 1
    rebuild = core.multiarray._reconstruct
    # files pickled under numpy 1 name it numpy.core.multiarray._reconstruct
    allowed = [rebuild, (rebuild, "numpy.core.multiarray._reconstruct"), np.ndarray, np.dtype,
               type(np.dtype(np.float32)), type(np.dtype(np.float64))]
    try:
        with safe_globals(allowed):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
        if "weights_only" in first or "Unsupported global" in str(exc):
            first = "it holds pickled objects other than a float array, which a safe load refuses"
        raise ValueError(f"{path}: not a readable .pth point array ({first[:200]})") from None
    if isinstance(obj, torch.Tensor):
        obj = obj.numpy()
    if not isinstance(obj, np.ndarray):
        raise ValueError(f"{path}: a .pth fragment must hold one (N, 3) array, got a {type(obj).__name__}")
    return obj


def fragment_path(fragment_root, scene: str, k: int, stored: Optional[str] = None) -> Path:
    """Path of fragment k of a scene: ``stored`` (relative to the root) when given, else the first
    ``<root>/<scene>/cloud_bin_<k>.<ext>`` that exists, with ext in FRAGMENT_EXTENSIONS order."""
    root = Path(fragment_root)
    if stored is not None:
        return root / stored
    for ext in FRAGMENT_EXTENSIONS:
        p = root / scene / f"cloud_bin_{k}{ext}"
        if p.is_file():
            return p
    raise FileNotFoundError(f"fragment not found: {root / scene / f'cloud_bin_{k}'}"
                            f".{{{','.join(e[1:] for e in FRAGMENT_EXTENSIONS)}}}")


# --------------------------------------------------------------------------------------------
# torch Dataset
# --------------------------------------------------------------------------------------------

class PairDataset(torch.utils.data.Dataset):
    """Fragment pairs as dicts: src (N, 3) float32, tgt (M, 3) float32, T (4, 4) float64 mapping
    src into tgt, scene, i, j, overlap.

    Fragments are voxelised at ``voxel_size`` on load, then (if ``max_points``) randomly subsampled
    to at most that many points, then augmented when ``augment`` (an AugmentConfig) is given:
    independent random rotations of src and tgt (T updated so it still maps src onto tgt) and
    Gaussian jitter. Every random choice is drawn from (seed, epoch, index), so an epoch is
    reproducible; call ``set_epoch`` once per epoch.
    """

    def __init__(self, records: Sequence[PairRecord], fragment_root, voxel_size: float = 0.025,
                 augment=None, seed: int = 0, max_points: Optional[int] = None):
        if len(records) == 0:
            raise ValueError("PairDataset needs at least one PairRecord")
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0 metres, got {voxel_size}")
        if max_points is not None and max_points < 1:
            raise ValueError(f"max_points must be >= 1 or None, got {max_points}")
        if augment is not None:
            if augment.rotation_deg < 0 or augment.noise_std < 0:
                raise ValueError(f"augment.rotation_deg and augment.noise_std must be >= 0, got "
                                 f"{augment.rotation_deg}, {augment.noise_std}")
            if getattr(augment, "scale_range", 0.0) != 0.0:
                raise ValueError("augment.scale_range is reserved and must be 0 (scaling would break rigid T)")
        self.records = list(records)
        self.fragment_root = Path(fragment_root)
        self.voxel_size = float(voxel_size)
        self.augment = augment
        self.seed = int(seed)
        self.max_points = max_points
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.records)

    def _load(self, scene: str, k: int, stored: Optional[str], rng: np.random.Generator) -> np.ndarray:
        pts = voxelize(load_fragment(fragment_path(self.fragment_root, scene, k, stored)), self.voxel_size)
        if self.max_points is not None and len(pts) > self.max_points:
            pts = pts[np.sort(rng.choice(len(pts), self.max_points, replace=False))]
        return pts

    def __getitem__(self, index: int) -> dict:
        return self.item(index, self.epoch)

    def _rotation(self, rng: np.random.Generator) -> np.ndarray:
        sampling = getattr(self.augment, "rotation_sampling", "axis_angle")
        if sampling == "so3":
            return uniform_rotation(rng)
        if sampling == "yaw":
            return yaw_rotation(rng, self.augment.rotation_deg)
        return random_rotation(rng, self.augment.rotation_deg)

    def item(self, index: int, epoch: int) -> dict:
        """Pair ``index`` as epoch ``epoch`` draws it (what __getitem__ gives after set_epoch)."""
        if not 0 <= index < len(self.records):
            raise IndexError(f"index {index} out of range for {len(self.records)} pairs")
        rec = self.records[index]
        rng = np.random.default_rng([self.seed, epoch, index])
        src = self._load(rec.scene, rec.j, rec.src_path, rng)
        tgt = self._load(rec.scene, rec.i, rec.tgt_path, rng)
        T = np.asarray(rec.transform, dtype=np.float64).copy()
        if self.augment is not None:
            A_src, A_tgt = np.eye(4), np.eye(4)
            A_src[:3, :3] = self._rotation(rng)
            A_tgt[:3, :3] = self._rotation(rng)
            src = apply_transform(src, A_src)
            tgt = apply_transform(tgt, A_tgt)
            # new src = A_src src, new tgt = A_tgt tgt, so tgt' = A_tgt T A_src^-1 src'.
            T = A_tgt @ T @ inverse_transform(A_src)
            if self.augment.noise_std > 0:
                src = (src + rng.normal(0.0, self.augment.noise_std, src.shape)).astype(np.float32)
                tgt = (tgt + rng.normal(0.0, self.augment.noise_std, tgt.shape)).astype(np.float32)
        return dict(src=src, tgt=tgt, T=T, scene=rec.scene, i=rec.i, j=rec.j, overlap=rec.overlap)
