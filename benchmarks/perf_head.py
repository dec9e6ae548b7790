"""Speed of the RGM head on CPU: forward time of the head and of Soft2Hard for n = m = 500, 1000,
2000 nodes, and Sinkhorn iterations per second at the same sizes. References measured in the same run: scipy's
Hungarian on the whole matrix (for Soft2Hard) and a plain exp-domain Sinkhorn (for ours).

The head uses the paper's scene-level width (in_dim = hidden_dim = 528, 4 heads, ff 1024, L = 2,
20 Sinkhorn iterations: HeadConfig's defaults). Soft2Hard runs on the head's own C~ (slack removed)
with tau = 0.7, as at test time, and also on a peaked synthetic C~ where every row passes tau
(the worst case for the Hungarian step). Timings are medians of --repeats runs after one warm-up.

    python -m benchmarks.perf_head [--sizes 500 1000 2000] [--repeats 3] [--threads N] [--json PATH]

On a CPU shared with other jobs pass --threads 1: torch's intra-op threads then spin against the
other load and logsumexp slows down up to 100x (measured: 11 vs 990 Sinkhorn it/s at n = 500).
"""
from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment


from benchmarks._common import write_json
from rgm_scene.config import HeadConfig
from rgm_scene.matching import soft2hard
from rgm_scene.model.graph_matching import append_slack, sinkhorn
from rgm_scene.model.rgm import RGMHead


def _median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _peaked_assignment(n: int, seed: int) -> np.ndarray:
    """(n, n) doubly-stochastic-like matrix: 0.9 on a random permutation, the rest spread thinly."""
    rng = np.random.default_rng(seed)
    C = rng.random((n, n)) * (0.1 / n)
    C[np.arange(n), rng.permutation(n)] += 0.9
    return C


def _exp_domain_sinkhorn(log_alpha: torch.Tensor, iterations: int) -> torch.Tensor:
    """Reference for speed only: the plain (non-log) Sinkhorn with the same dustbin marginals.
    Not usable in the head: it overflows and divides by zero for large-magnitude logits."""
    K = log_alpha.exp()
    n, m = K.shape[1] - 1, K.shape[2] - 1
    mu = torch.ones(K.shape[:2], dtype=K.dtype)
    mu[:, n] = m
    nu = torch.ones((K.shape[0], K.shape[2]), dtype=K.dtype)
    nu[:, m] = n
    v = torch.ones_like(nu)
    for _ in range(iterations):
        u = mu / (K @ v[..., None])[..., 0]
        v = nu / (K.transpose(1, 2) @ u[..., None])[..., 0]
    return K * u[:, :, None] * v[:, None, :]


def run(sizes, repeats: int, seed: int = 0) -> dict:
    cfg = HeadConfig()
    torch.manual_seed(seed)
    head = RGMHead(cfg).eval()
    rows = []
    for n in sizes:
        g = torch.Generator().manual_seed(seed + n)
        fx = torch.randn(1, n, cfg.in_dim, generator=g)
        fy = torch.randn(1, n, cfg.in_dim, generator=g)
        with torch.no_grad():
            head_s = _median_time(lambda: head(fx, fy), repeats)
            C = head(fx, fy)["C"][0, :n, :n].numpy().astype(np.float64)
        s2h_head_s = _median_time(lambda: soft2hard(C, tau=0.7), repeats)
        kept = int(len(soft2hard(C, tau=0.7)[0]))
        peaked = _peaked_assignment(n, seed)
        s2h_peaked_s = _median_time(lambda: soft2hard(peaked, tau=0.7), repeats)
        # Reference: scipy's Hungarian on the whole matrix, no tau filtering.
        lsa_s = _median_time(lambda: linear_sum_assignment(peaked, maximize=True), repeats)
        logits = append_slack(torch.randn(1, n, n, generator=g))
        iters = 20
        with torch.no_grad():
            sk_s = _median_time(lambda: sinkhorn(logits, iters), repeats)
            sk_exp_s = _median_time(lambda: _exp_domain_sinkhorn(logits, iters), repeats)
        row = dict(n=n, m=n, head_forward_s=head_s, soft2hard_head_C_s=s2h_head_s,
                   soft2hard_head_C_pairs=kept, soft2hard_peaked_s=s2h_peaked_s,
                   scipy_lsa_full_peaked_s=lsa_s, soft2hard_peaked_vs_scipy_lsa=s2h_peaked_s / lsa_s,
                   sinkhorn_iterations_per_s=iters / sk_s, sinkhorn_20_iterations_s=sk_s,
                   exp_domain_sinkhorn_iterations_per_s=iters / sk_exp_s,
                   log_vs_exp_domain_time_ratio=sk_s / sk_exp_s)
        rows.append(row)
        print(f"n=m={n:5d}  head {head_s:7.3f} s  soft2hard(head C~) {s2h_head_s:6.3f} s ({kept} pairs)  "
              f"soft2hard(peaked) {s2h_peaked_s:6.3f} s (scipy full {lsa_s:6.3f} s)  "
              f"sinkhorn {iters / sk_s:7.1f} it/s (exp-domain reference {iters / sk_exp_s:7.1f} it/s)", flush=True)
    return dict(benchmark="perf_head", head_config=cfg.__dict__, device="cpu",
                torch_threads=torch.get_num_threads(), torch_version=torch.__version__,
                machine=platform.processor() or platform.machine(), repeats=repeats, results=rows,
                soft2hard_2000_under_0_5_s=all(r["soft2hard_peaked_s"] < 0.5 and r["soft2hard_head_C_s"] < 0.5
                                               for r in rows if r["n"] >= 2000) if any(r["n"] >= 2000 for r in rows) else None)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--json", type=str, default=None, help="write the results to this JSON file")
    args = p.parse_args(argv)
    if any(s < 1 for s in args.sizes) or args.repeats < 1:
        raise ValueError("--sizes and --repeats must be positive")
    if args.threads:
        torch.set_num_threads(args.threads)
    result = run(args.sizes, args.repeats)
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
