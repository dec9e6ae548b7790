"""Per-pair rows and their summary: hand-worked cases, and the official RR of the real benchmark
recomputed from rows equals metrics.registration_recall."""
import json

import numpy as np
import pytest

from rgm_scene import metrics as M
from rgm_scene.data.threedmatch import PairRecord, load_benchmark
from rgm_scene.report import (PairRow, bootstrap_indices, format_scene_table, format_table, resampled_means,
                              scene_bootstrap, score_pair, summarise, write_outputs)

INFO = np.diag([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])  # RMSE = |translation offset|


def _rec(scene, i, j, info=INFO):
    return PairRecord(scene, i, j, np.eye(4), information=info)


def _shift(d):
    T = np.eye(4)
    T[0, 3] = d
    return T


def _pts(n, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, 3))


def test_score_pair_by_hand():
    src = _pts(10)
    tgt = src.copy()
    tgt[:4] += 0.5                               # 6 of 10 within 0.10 m
    row = score_pair(_rec("A", 0, 2), "rgm", 0.7, 250, _shift(0.15), src, tgt)
    assert row.IR == pytest.approx(0.6) and row.n_corr == 10
    assert row.rr == "counted" and row.rmse == pytest.approx(0.15) and row.success
    assert row.RTE == pytest.approx(0.15) and row.RRE == pytest.approx(0.0, abs=1e-6)
    assert not score_pair(_rec("A", 0, 2), "rgm", 0.7, 250, _shift(0.25), src, tgt).success
    assert score_pair(_rec("A", 0, 2), "rgm", 0.7, 250, _shift(0.2), src, tgt).success  # RMSE <= 0.2
    adjacent = score_pair(_rec("A", 0, 1), "rgm", 0.7, 250, np.eye(4), src, tgt)
    assert adjacent.rr == "adjacent" and not adjacent.success
    zero = score_pair(_rec("A", 0, 5, np.zeros((6, 6))), "rgm", 0.7, 250, np.eye(4), src, tgt)
    assert zero.rr == "zero_information" and zero.rmse is None and not zero.success
    failed = score_pair(_rec("A", 0, 2), "rgm", 0.7, 250, None, src[:0], tgt[:0])
    assert failed.IR == 0.0 and failed.transform is None and not failed.success
    assert PairRow.from_json(row.to_json()) == row
    with pytest.raises(ValueError):
        PairRow.from_json(row.to_json()[:-5])
    with pytest.raises(ValueError):
        PairRow.from_json(json.dumps({"scene": "A"}))


def test_summarise_by_hand():
    src = _pts(10)
    def row(scene, i, j, ir_bad, d, info=INFO):
        tgt = src.copy()
        tgt[:ir_bad] += 1.0
        return score_pair(_rec(scene, i, j, info), "rgm", 0.7, 5, None if d is None else _shift(d), src, tgt)
    rows = [row("A", 0, 2, 0, 0.1),                    # IR 1.0, success
            row("A", 0, 3, 10, 0.5),                   # IR 0.0, failure
            row("A", 0, 1, 5, 0.0),                    # IR 0.5, adjacent: not in RR
            row("B", 0, 2, 8, None),                   # IR 0.2, failed estimate
            row("B", 1, 4, 0, 0.0, np.zeros((6, 6)))]  # IR 1.0, zero information
    s = summarise(rows)
    assert s["per_scene"]["A"] == {"n_pairs_all": 3, "IR": pytest.approx(0.5), "FMR": pytest.approx(2 / 3),
                                   "RR": 0.5}
    assert s["per_scene"]["B"]["RR"] == 0.0 and s["per_scene"]["B"]["FMR"] == 1.0
    assert s["IR"] == pytest.approx((0.5 + 0.6) / 2) and s["IR_pair_averaged"] == pytest.approx(2.7 / 5)
    assert s["FMR"] == pytest.approx((2 / 3 + 1) / 2) and s["FMR_pair_averaged"] == pytest.approx(0.8)
    assert s["RR"] == 0.25 and s["RR_pair_averaged"] == pytest.approx(1 / 3) and s["n_pairs"] == 3
    assert s["RTE"] == pytest.approx(0.1) and s["zero_information_pairs"] == [["B", 1, 4]]
    assert s["RR_corr_pair_averaged"] is None
    table = format_scene_table(s, "t")
    # Two scenes: a resample is AA, AB, BA or BB, so the 2.5 / 97.5 % quantiles of 1000 resamples
    # are the all-A and all-B means (each drawn about 250 times).
    assert "| scene-averaged (2 scenes) | 5 |  83.3 [66.7, 100.0] |  55.0 [50.0, 60.0] |  25.0 [0.0, 50.0] |" in table
    assert "| pair-averaged | 5 |  80.0 |  54.0 |  33.3 |" in table
    # a setting where no pair counts for RR reports it as n/a, not as an error
    assert summarise(rows[2:3])["RR"] is None


@pytest.mark.parametrize("split", ["3DMatch", "3DLoMatch"])
def test_rows_reproduce_official_rr(shared_3dmatch, split):
    recs = load_benchmark(shared_3dmatch / "benchmarks", split)
    rng = np.random.default_rng(1)
    est = []
    for r in recs:  # a third exact, a third 0.15 m off, a third 0.3 m off
        T = r.transform.copy()
        u = rng.normal(size=3)
        T[:3, 3] += rng.choice([0.0, 0.15, 0.3]) * u / np.linalg.norm(u)
        est.append(T)
    ref = M.registration_recall(recs, est)
    empty = np.zeros((0, 3))
    s = summarise([score_pair(r, "x", None, "all", T, empty, empty) for r, T in zip(recs, est)])
    assert s["RR"] == pytest.approx(ref["scene_averaged"]) and s["RR_pair_averaged"] == pytest.approx(ref["pair_averaged"])
    assert s["n_pairs"] == ref["n_pairs"]
    assert [tuple(z) for z in s["zero_information_pairs"]] == ref["zero_information_pairs"]
    assert 0.2 < s["RR"] < 0.9


# ---------------------------------------------------------------------------------------------
# The scene bootstrap
# ---------------------------------------------------------------------------------------------

def _scene_rows(spec, seed=0):
    """Rows from {scene: [(ir, rmse offset or None, j - i), ...]}: IR as given (of 10 points),
    official RMSE = the offset (INFO), counted by RR when j - i > 1."""
    src = _pts(10, seed)
    rows = []
    for scene, pairs in spec.items():
        for k, (ir, d, gap) in enumerate(pairs):
            tgt = src.copy()
            tgt[: 10 - round(10 * ir)] += 1.0
            rows.append(score_pair(_rec(scene, k, k + gap), "rgm", 0.7, 5, None if d is None else _shift(d), src, tgt))
    return rows


def test_bootstrap_by_hand_one_failing_scene_of_four():
    # Scene means (0, 0, 0, 1): a resample's mean is K / 4 with K ~ Binomial(4, 1/4), so
    # P(K <= 2) = 243/256 = 0.949 < 0.975 <= P(K <= 3) = 255/256 and P(K = 0) = 81/256 > 0.025:
    # the exact percentile interval is [0, 0.75]. 1000 resamples land on those atoms.
    per_scene = {s: {"FMR": v, "IR": v, "RR": v} for s, v in zip("ABCD", (0.0, 0.0, 0.0, 1.0))}
    b = scene_bootstrap(per_scene)
    assert b["FMR_ci"] == b["IR_ci"] == b["RR_ci"] == [0.0, 0.75]
    assert b["bootstrap"] == {"method": "percentile", "unit": "scene", "level": 0.95, "resamples": 1000,
                              "seed": 0, "n_scenes": 4, "n_scenes_RR": 4, "resamples_RR": 1000}


def test_bootstrap_equals_scipy_percentile_on_a_mean():
    from scipy import stats

    v = np.random.default_rng(3).uniform(0, 1, 8)
    per_scene = {f"s{k}": {"FMR": float(x), "IR": float(x), "RR": float(x)} for k, x in enumerate(v)}
    ref = stats.bootstrap((v,), np.mean, n_resamples=1000, method="percentile", confidence_level=0.95,
                          rng=np.random.default_rng(0)).confidence_interval
    for key in ("FMR", "IR", "RR"):
        np.testing.assert_allclose(scene_bootstrap(per_scene)[f"{key}_ci"], [ref.low, ref.high], rtol=1e-12)


def test_bootstrap_rr_recomputes_the_point_estimate_on_every_resample():
    # Scene E has no pair that RR counts (adjacent only), scene D no success: the RR of a resample
    # must be what summarise reports for the resampled rows themselves.
    spec = {"A": [(0.9, 0.1, 2), (0.0, 0.5, 3)], "B": [(0.3, 0.1, 2)], "C": [(0.6, 0.1, 2), (0.2, 0.1, 4)],
            "D": [(0.0, 0.6, 2)], "E": [(0.8, 0.0, 1)]}
    rows = _scene_rows(spec)
    B = 200
    s = summarise(rows, resamples=B, seed=5)
    names = sorted(spec)
    ref = {"FMR": [], "IR": [], "RR": []}
    for draw in bootstrap_indices(len(names), B, 5):
        copies = []
        for n, k in enumerate(draw):  # the n-th drawn scene as a scene of its own
            copies += [PairRow(**{**r.__dict__, "scene": f"{n}:{names[k]}"}) for r in rows if r.scene == names[k]]
        point = summarise(copies, resamples=1)
        for key in ref:
            if point[key] is not None:   # a draw of E alone has no RR: it does not enter RR's interval
                ref[key].append(point[key])
    for key in ref:
        np.testing.assert_allclose(s[f"{key}_ci"], np.quantile(ref[key], [0.025, 0.975]), rtol=1e-12)
    assert s["bootstrap"]["n_scenes_RR"] == 4 and s["bootstrap"]["resamples_RR"] == len(ref["RR"])
    # the same values by the vectorised route, NaN for the scene without RR
    rr = np.array([np.nan if s["per_scene"][n]["RR"] is None else s["per_scene"][n]["RR"] for n in names])
    means = resampled_means(rr, bootstrap_indices(len(names), B, 5))
    np.testing.assert_allclose(np.sort(means[~np.isnan(means)]), np.sort(ref["RR"]), rtol=1e-12)


def test_bootstrap_is_seeded_order_free_and_brackets_the_point():
    rng = np.random.default_rng(7)
    spec = {f"scene{k}": [(float(rng.integers(0, 11)) / 10, float(rng.choice([0.1, 0.5])), 2 + int(rng.integers(0, 2)))
                          for _ in range(int(rng.integers(2, 6)))] for k in range(8)}
    rows = _scene_rows(spec)
    a, b = summarise(rows), summarise(rows)
    shuffled = summarise([rows[i] for i in rng.permutation(len(rows))])
    other_seed = summarise(rows, seed=1)
    for key in ("FMR", "IR", "RR"):
        lo, hi = a[f"{key}_ci"]
        assert a[f"{key}_ci"] == b[f"{key}_ci"]
        assert shuffled[f"{key}_ci"] == pytest.approx(a[f"{key}_ci"], rel=1e-12)  # up to summation order
        assert lo <= a[key] <= hi
        assert other_seed[f"{key}_ci"] != a[f"{key}_ci"] or key == "FMR"  # FMR's atoms may coincide
    assert json.loads(json.dumps(a))["RR_ci"] == a["RR_ci"]


def test_bootstrap_with_one_scene_or_no_rr_scene(tmp_path):
    one = summarise(_scene_rows({"A": [(0.9, 0.1, 2), (0.0, 0.5, 3)]}))
    assert one["FMR_ci"] is None and one["IR_ci"] is None and one["RR_ci"] is None
    assert one["bootstrap"]["n_scenes"] == 1
    # three scenes, only one with a counted pair: FMR / IR get intervals, RR does not
    few = summarise(_scene_rows({"A": [(0.9, 0.1, 2)], "B": [(0.0, 0.1, 1)], "C": [(0.5, 0.0, 1)]}))
    assert few["RR"] == 1.0 and few["RR_ci"] is None and few["FMR_ci"] is not None
    assert few["bootstrap"]["n_scenes_RR"] == 1 and few["bootstrap"]["resamples_RR"] == 0
    none = summarise(_scene_rows({"A": [(0.9, 0.1, 1)], "B": [(0.1, 0.1, 1)]}))
    assert none["RR"] is None and none["RR_ci"] is None and none["IR_ci"] is not None
    results = {"method": "rgm", "split": "X", "tau": 0.7, "n_pairs_all": 3, "per_num_corr": {"5": few, "10": one}}
    table = format_table(results, markdown=True)
    assert "| 5 |  66.7 [0.0, 100.0] |" in table and "| 10 |  50.0 |" in table
    assert "95 % percentile bootstrap interval over each line's scenes (1/3) (1000 resamples, seed 0)" in table
    assert "interval over the 3 scenes (1000" in format_table({**results, "per_num_corr": {"5": few}})
    assert "none where fewer than 2 scenes have the figure" in table
    write_outputs(tmp_path, results)
    import csv
    with open(tmp_path / "results.csv") as fh:
        lines = list(csv.DictReader(fh))
    overall = [r for r in lines if r["scene"] == "overall"]
    assert float(overall[0]["FMR_ci_lo"]) == 0.0 and float(overall[0]["FMR_ci_hi"]) == 1.0
    assert overall[0]["RR_ci_lo"] == "" and overall[1]["IR_ci_hi"] == ""
    assert json.loads((tmp_path / "results.json").read_text())["per_num_corr"]["5"]["FMR_ci"] == [0.0, 1.0]
