"""Our batched torch RANSAC and Open3D's agree on success rate (rotation < 2 deg, translation < 5 cm).

Both are seeded but draw different samples, so agreement is asserted on rates over many problems.
The rates of two independent RANSACs only agree to within a few points when both are close to 0 or
100 %, so the settings give each backend enough hypotheses to succeed on nearly every problem.
"""
import pytest

from rgm_scene.estimators import ransac
from rgm_scene.synthetic import correspondence_problem, transform_errors


def success_rate(backend, K, outlier_ratio, n_problems, max_iteration, seed0):
    ok = 0
    for p in range(n_problems):
        X, Y, T = correspondence_problem(K, outlier_ratio, seed0 + p)
        rre, rte = transform_errors(ransac(X, Y, distance=0.05, max_iteration=max_iteration, seed=p,
                                           backend=backend, confidence=1.0), T)
        ok += (rre < 2.0) and (rte < 0.05)
    return 100.0 * ok / n_problems


@pytest.mark.parametrize("outlier_ratio,max_iteration", [(0.5, 300), (0.85, 2000)])
def test_agreement_quick(outlier_ratio, max_iteration):
    # 200 correspondences; 2000 hypotheses at 85 % outliers give ~7 all-inlier samples expected.
    rates = {b: success_rate(b, 200, outlier_ratio, 12, max_iteration, seed0=1000)
             for b in ("torch", "open3d")}
    assert rates["torch"] >= 90.0, rates
    assert abs(rates["torch"] - rates["open3d"]) <= 5.0, rates


@pytest.mark.slow
@pytest.mark.parametrize("outlier_ratio", [0.5, 0.9, 0.95])
def test_agreement_published_protocol(outlier_ratio):
    # 50 problems per level, 500 correspondences, the published 50k hypotheses for both backends
    # (Open3D takes ~4 s per problem here, so this is ~10 minutes in total on 2 cores).
    rates = {b: success_rate(b, 500, outlier_ratio, 50, 50000, seed0=2000) for b in ("torch", "open3d")}
    print(f"outliers {outlier_ratio:.0%}: success rates {rates}")
    assert rates["torch"] >= 90.0, rates
    assert abs(rates["torch"] - rates["open3d"]) <= 5.0, rates
