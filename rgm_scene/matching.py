"""Soft2Hard: turn the soft matching matrix C~ into hard one-to-one node correspondences.

Rows and columns whose sums exceed a confidence threshold tau are kept, the assignment maximising
the total C~ value is solved on that sub-matrix with the Hungarian algorithm
(scipy.optimize.linear_sum_assignment) and the pairs are mapped back to full indices.
"""
import sys
from typing import Optional, Tuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from rgm_scene.config import check_tau


def _as_numpy_matrix(C) -> np.ndarray:
    # A torch tensor implies torch is already imported; importing it here for numpy input costs ~2 s.
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(C, torch.Tensor):
        C = C.detach().to("cpu", torch.float64).numpy()
    C = np.asarray(C)
    if C.dtype == object or not (np.issubdtype(C.dtype, np.floating) or np.issubdtype(C.dtype, np.integer)):
        raise ValueError(f"soft2hard: C must be a real-valued matrix, got dtype {C.dtype}")
    if C.ndim != 2:
        raise ValueError(f"soft2hard: C must be 2-D (n, m) without the slack row/column, got shape {C.shape}")
    if C.size == 0:
        raise ValueError(f"soft2hard: C is empty (shape {C.shape}); an empty cloud has no nodes to match")
    if not np.all(np.isfinite(C)):
        raise ValueError("soft2hard: C contains NaN or infinite values")
    return C.astype(np.float64, copy=False)


def soft2hard(C, tau: float, top_k: Optional[int] = None,
              min_score: float = 0.0) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hard one-to-one correspondences from a soft matching matrix.

    C: (n, m) numpy array or torch tensor, C~ with the slack row and column removed (values in [0, 1]).
    tau: confidence threshold in [0, 1); a row is a candidate when its sum over all m columns
        exceeds tau, a column when its sum over all n rows exceeds tau (both sums on the full C).
    top_k: if given, keep only the k pairs with the largest C values.
    min_score: in [0, 1); assigned pairs whose C value is below it are dropped (config
        matching.min_score). The Hungarian solver pairs every kept row (or column) with something,
        so a row whose best free partner is weak still gets one.
    Returns (src_idx, tgt_idx, scores): int64, int64, float64 arrays of equal length, sorted by score
    descending (ties keep row order). scores are the C values of the pairs. Assigned pairs whose C
    value is exactly 0 are always dropped: the solver must pair every row of a rectangular
    sub-matrix with some column, and a zero-valued pair carries no evidence of a match. So the
    default min_score 0 drops exactly those.
    A matrix with no row or no column above tau gives three empty arrays.
    """
    check_tau(tau, "soft2hard: tau")
    if top_k is not None and (int(top_k) != top_k or top_k < 0):
        raise ValueError(f"soft2hard: top_k must be a non-negative integer or None, got {top_k!r}")
    if isinstance(min_score, bool) or not isinstance(min_score, (int, float, np.integer, np.floating)) \
            or not 0.0 <= float(min_score) < 1.0:
        raise ValueError(f"soft2hard: min_score must be a number in [0, 1), got {min_score!r}")
    C = _as_numpy_matrix(C)

    rows = np.flatnonzero(C.sum(axis=1) > tau)
    cols = np.flatnonzero(C.sum(axis=0) > tau)
    empty = (np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.float64))
    if rows.size == 0 or cols.size == 0:
        return empty

    sub = C[np.ix_(rows, cols)]
    r, c = linear_sum_assignment(sub, maximize=True)
    src_idx, tgt_idx = rows[r].astype(np.int64), cols[c].astype(np.int64)
    scores = sub[r, c]

    keep = scores != 0.0
    if min_score > 0:   # at 0 nothing else is dropped, negative entries included, as before min_score
        keep &= scores >= min_score
    src_idx, tgt_idx, scores = src_idx[keep], tgt_idx[keep], scores[keep]
    order = np.argsort(-scores, kind="stable")
    if top_k is not None:
        order = order[: int(top_k)]
    return src_idx[order], tgt_idx[order], scores[order].astype(np.float64)
