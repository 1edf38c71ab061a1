"""Tests for torchrl_pcm.metrics: hand-computed cases, scipy/numpy cross-checks."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from scipy import stats

from torchrl_pcm.metrics import (
    DegenerateMetricError,
    absolute_error,
    bootstrap_metric,
    normalised_errors,
    pearson_correlation,
    rank_correlation,
    regret_at_k,
    summarize,
)

# ---------------------------------------------------------------- absolute error


def test_absolute_error_hand_computed():
    # V = [0, 10, 20, 40]: min 0, range 40 -> v = [0, .25, .5, 1]
    # W = [10, 10, 30, 20] -> w = [.25, .25, .75, .5]
    # |w - v| = [.25, 0, .25, .5] -> mean = 1.0 / 4 = 0.25
    assert absolute_error([0.0, 10.0, 20.0, 40.0], [10.0, 10.0, 30.0, 20.0]) == pytest.approx(0.25)


def test_absolute_error_uses_true_range_for_estimates():
    # W = 2 V with V = [0, 1, 2]: v = [0, .5, 1], w = (W - 0) / 2 = [0, 1, 2]
    # |w - v| = [0, .5, 1] -> mean 0.5 (normalising W by its own range would give 0)
    assert absolute_error([0.0, 1.0, 2.0], [0.0, 2.0, 4.0]) == pytest.approx(0.5)


def test_absolute_error_offset_true_min():
    # V = [100, 110, 120]: v = [0, .5, 1]; W = [100, 120, 120] -> w = [0, 1, 1]
    # |w - v| = [0, .5, 0] -> 0.5 / 3
    assert absolute_error([100.0, 110.0, 120.0], [100.0, 120.0, 120.0]) == pytest.approx(0.5 / 3)


def test_absolute_error_random_matches_numpy():
    rng = np.random.default_rng(1)
    for _ in range(20):
        n = int(rng.integers(2, 30))
        v, w = rng.normal(size=n) * 100, rng.normal(size=n) * 100
        expected = np.mean(np.abs(w - v)) / (v.max() - v.min())
        assert absolute_error(v, w) == pytest.approx(expected, rel=1e-12)


def test_normalised_errors_are_signed_and_in_units_of_the_true_range():
    # V = [100, 110, 140]: range 40; W = [90, 130, 140] -> (W - V) / 40 = [-.25, .5, 0]
    errors = normalised_errors([100.0, 110.0, 140.0], [90.0, 130.0, 140.0])
    np.testing.assert_allclose(errors, [-0.25, 0.5, 0.0])
    # a given range replaces the values' own: (W - V) / 20
    np.testing.assert_allclose(normalised_errors([100.0, 110.0, 140.0], [90.0, 130.0, 140.0], (100.0, 120.0)),
                               [-0.5, 1.0, 0.0])
    with pytest.raises(DegenerateMetricError):
        normalised_errors([1.0, 1.0], [0.0, 2.0])


# ---------------------------------------------------------------- correlations


def test_rank_correlation_hand_computed_no_ties():
    # ranks V = [1, 2, 3, 4], ranks W = [2, 1, 4, 3]: d = [-1, 1, -1, 1], sum d^2 = 4
    # rho = 1 - 6 * 4 / (4 * (16 - 1)) = 1 - 0.4 = 0.6
    assert rank_correlation([1.0, 2.0, 3.0, 4.0], [20.0, 10.0, 40.0, 30.0]) == pytest.approx(0.6)


def test_rank_correlation_hand_computed_with_ties():
    # W = [5, 6, 7, 8, 7] -> average ranks [1, 2, 3.5, 5, 3.5]; V ranks [1, 2, 3, 4, 5]
    # deviations from mean 3: V [-2, -1, 0, 1, 2], W [-2, -1, .5, 2, .5]
    # cov sum = 4 + 1 + 0 + 2 + 1 = 8; var sums 10 and 9.5 -> rho = 8 / sqrt(95)
    rho = rank_correlation([1.0, 2.0, 3.0, 4.0, 5.0], [5.0, 6.0, 7.0, 8.0, 7.0])
    assert rho == pytest.approx(8 / math.sqrt(95))


def test_rank_correlation_is_spearman_not_pearson():
    # monotone but non-linear: Spearman 1, Pearson < 1 (the reference code's defect)
    v, w = [1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 100.0]
    assert rank_correlation(v, w) == pytest.approx(1.0)
    assert pearson_correlation(v, w) < 0.8


def test_pearson_hand_computed():
    # V = [1, 2, 3] dev [-1, 0, 1]; W = [2, 4, 7] mean 13/3, dev [-7/3, -1/3, 8/3]
    # cov sum = 7/3 + 8/3 = 5; var sums 2 and (49 + 1 + 64) / 9 = 114 / 9
    # r = 5 / sqrt(2 * 114 / 9) = 15 / sqrt(228)
    assert pearson_correlation([1.0, 2.0, 3.0], [2.0, 4.0, 7.0]) == pytest.approx(
        15 / math.sqrt(228)
    )


def test_correlations_random_match_scipy_and_rank_formula():
    rng = np.random.default_rng(2)
    for _ in range(20):
        n = int(rng.integers(3, 40))
        v = rng.normal(size=n)
        w = np.round(v + rng.normal(size=n), 1)  # rounding creates ties
        if np.ptp(w) == 0:
            continue
        expected = stats.spearmanr(v, w)[0]
        by_ranks = np.corrcoef(stats.rankdata(v), stats.rankdata(w))[0, 1]
        assert rank_correlation(v, w) == pytest.approx(expected, abs=1e-12)
        assert rank_correlation(v, w) == pytest.approx(by_ranks, abs=1e-12)
        assert pearson_correlation(v, w) == pytest.approx(np.corrcoef(v, w)[0, 1], abs=1e-12)


def test_correlations_constant_estimates_raise():
    with pytest.raises(DegenerateMetricError, match="estimates are constant"):
        rank_correlation([1.0, 2.0, 3.0], [5.0, 5.0, 5.0])
    with pytest.raises(DegenerateMetricError, match="Pearson"):
        pearson_correlation([1.0, 2.0, 3.0], [5.0, 5.0, 5.0])
    # absolute error and regret stay defined for constant estimates
    # v = [0, .5, 1], w = (5 - 1) / 2 = 2 each -> |w - v| = [2, 1.5, 1] -> mean 1.5
    assert absolute_error([1.0, 2.0, 3.0], [5.0, 5.0, 5.0]) == pytest.approx(1.5)


# ---------------------------------------------------------------- regret


def test_regret_hand_computed():
    # V = [10, 30, 20, 40]: min 10, range 30 -> v = [0, 2/3, 1/3, 1]
    v, w = [10.0, 30.0, 20.0, 40.0], [4.0, 3.0, 2.0, 1.0]
    assert regret_at_k(v, w) == pytest.approx(1.0)  # top-1 = index 0 (v 0): 1 - 0
    assert regret_at_k(v, w, k=2) == pytest.approx(1 / 3)  # {0, 1}: 1 - 2/3
    assert regret_at_k(v, w, k=3) == pytest.approx(1 / 3)  # {0, 1, 2}: 1 - 2/3
    assert regret_at_k(v, w, k=4) == 0.0  # everything selected
    assert regret_at_k(v, [1.0, 2.0, 3.0, 4.0]) == 0.0  # best estimated = best true


def test_regret_ties_at_top():
    # V = [10, 0, 20] -> v = [.5, 0, 1]; W ties indices 0 and 1 at the top
    v, w = [10.0, 0.0, 20.0], [5.0, 5.0, 1.0]
    assert regret_at_k(v, w) == pytest.approx(1.0)  # pessimistic: index 1 (v 0)
    assert regret_at_k(v, w, ties="optimistic") == pytest.approx(0.5)  # index 0 (v .5)
    assert regret_at_k(v, w, ties="first") == pytest.approx(0.5)  # lower index: 0


def test_regret_ties_at_k_boundary():
    # V = [0, 10, 20, 30] -> v = [0, 1/3, 2/3, 1]; W: index 0 first, then 1, 2, 3 tied
    v, w = [0.0, 10.0, 20.0, 30.0], [9.0, 5.0, 5.0, 5.0]
    # k = 2: index 0 plus one tied policy
    assert regret_at_k(v, w, k=2) == pytest.approx(2 / 3)  # worst tied: index 1 (1/3)
    assert regret_at_k(v, w, k=2, ties="optimistic") == 0.0  # index 3 (v 1)
    assert regret_at_k(v, w, k=2, ties="first") == pytest.approx(2 / 3)  # index 1
    assert regret_at_k(v, w, k=3) == pytest.approx(1 / 3)  # indices 0, 1, 2 -> 1 - 2/3


def test_regret_random_matches_bruteforce():
    rng = np.random.default_rng(3)
    for _ in range(30):
        n = int(rng.integers(2, 25))
        v, w = rng.normal(size=n), rng.normal(size=n)  # continuous: no ties
        k = int(rng.integers(1, n + 1))
        vn = (v - v.min()) / (v.max() - v.min())
        chosen = sorted(range(n), key=lambda i: -w[i])[:k]
        assert regret_at_k(v, w, k=k) == pytest.approx(1.0 - max(vn[i] for i in chosen))


def test_regret_pessimistic_is_worst_over_tie_orders():
    rng = np.random.default_rng(4)
    for _ in range(30):
        n = int(rng.integers(2, 9))
        v = rng.normal(size=n)
        w = rng.integers(0, 3, size=n).astype(float)  # heavy ties
        k = int(rng.integers(1, n + 1))
        vn = (v - v.min()) / (v.max() - v.min())
        regrets = []
        for _ in range(200):  # random tie-breaking orders
            perm = rng.permutation(n)
            order = sorted(perm, key=lambda i: -w[i])  # stable: ties in perm order
            regrets.append(1.0 - vn[order[:k]].max())
        assert regret_at_k(v, w, k=k) == pytest.approx(max(regrets))
        assert regret_at_k(v, w, k=k, ties="optimistic") == pytest.approx(min(regrets))


@pytest.mark.parametrize("k", [0, 4, -1, 1.5, True])
def test_regret_bad_k(k):
    with pytest.raises(ValueError, match="k must be an integer in \\[1, 3\\]"):
        regret_at_k([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], k=k)


def test_regret_bad_ties():
    with pytest.raises(ValueError, match="ties must be one of"):
        regret_at_k([1.0, 2.0], [1.0, 2.0], ties="random")


# ---------------------------------------------------------------- inputs and errors


def test_input_types_agree():
    v = [0.0, 3.0, 1.0, 7.0, 2.0]
    w = [1.0, 2.5, 0.5, 6.0, 4.0]
    expected = (absolute_error(v, w), rank_correlation(v, w), regret_at_k(v, w, k=2))
    variants = [
        (np.array(v), np.array(w)),
        (np.array(v, dtype=np.float32), np.array(w, dtype=np.float32)),
        (torch.tensor(v), torch.tensor(w, requires_grad=True)),
        (torch.tensor(v, dtype=torch.float64), tuple(w)),
    ]
    for tv, est in variants:
        got = (absolute_error(tv, est), rank_correlation(tv, est), regret_at_k(tv, est, k=2))
        assert got == pytest.approx(expected, rel=1e-6)
        assert all(isinstance(x, float) for x in got)


@pytest.mark.parametrize("fn", [absolute_error, rank_correlation, pearson_correlation, regret_at_k])
def test_common_errors(fn):
    with pytest.raises(ValueError, match="same length, got 3 and 2"):
        fn([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="at least 2 policies, got 1"):
        fn([1.0], [1.0])
    with pytest.raises(ValueError, match="true_values must be finite.*index 1"):
        fn([1.0, float("nan"), 3.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="estimates must be finite.*inf at index 2"):
        fn([1.0, 2.0, 3.0], torch.tensor([1.0, 2.0, float("inf")]))
    with pytest.raises(DegenerateMetricError, match="true_values are constant"):
        fn([2.0, 2.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="must be 1-D.*shape \\(2, 2\\)"):
        fn(np.ones((2, 2)), np.ones((2, 2)))
    with pytest.raises(TypeError, match="sequence of numbers"):
        fn([1.0, 2.0], ["a", "b"])


# ---------------------------------------------------------------- bootstrap


def test_bootstrap_exact_estimates_have_zero_spread():
    v = np.arange(6.0) ** 2
    assert bootstrap_metric(absolute_error, v, v, n_resamples=200) == (0.0, 0.0)
    # monotone estimates: every non-degenerate resample has Spearman 1
    mean, std = bootstrap_metric(rank_correlation, v, np.sqrt(v) + 1, n_resamples=200)
    assert mean == pytest.approx(1.0) and std == pytest.approx(0.0, abs=1e-12)
    # k = n selects everything: regret 0 on every resample (kwargs reach the metric)
    assert bootstrap_metric(regret_at_k, v, -v, n_resamples=100, k=6) == (0.0, 0.0)


def test_bootstrap_two_policies_skips_degenerate_resamples():
    # n = 2: draws (0,0) and (1,1) have constant true values and are skipped (about half);
    # (0,1) and (1,0) both give |.5 - 0| / 2 = 0.25 for V = [0, 1], W = [.5, 1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean, std = bootstrap_metric(absolute_error, [0.0, 1.0], [0.5, 1.0], n_resamples=400)
    assert mean == pytest.approx(0.25) and std == pytest.approx(0.0, abs=1e-12)


def test_bootstrap_skip_fraction_matches_probability():
    # n = 3 distinct values: P(constant resample) = 3 / 27 = 1/9
    seen = []

    def recording(v, w):
        seen.append(np.asarray(v).copy())
        return absolute_error(v, w)

    bootstrap_metric(recording, [0.0, 1.0, 2.0], [0.0, 1.5, 1.0], n_resamples=2000, seed=5)
    valid = [s for s in seen if np.ptp(s) > 0]
    # sd of the count is sqrt(2000 * 1/9 * 8/9) ~ 14
    assert 1778 - 80 < len(valid) < 1778 + 80
    assert len(seen) == 2000  # every resample is offered to the metric, degenerate ones raise


def test_bootstrap_seeded_and_close_to_full_sample():
    rng = np.random.default_rng(6)
    v = rng.normal(size=40)
    w = v + rng.normal(scale=0.5, size=40)
    a = bootstrap_metric(rank_correlation, v, w, n_resamples=300, seed=1)
    b = bootstrap_metric(rank_correlation, v, w, n_resamples=300, seed=1)
    c = bootstrap_metric(rank_correlation, v, w, n_resamples=300, seed=2)
    assert a == b and a != c
    mean, std = a
    assert 0.0 < std < 0.3
    assert abs(mean - rank_correlation(v, w)) < 2 * std


def test_bootstrap_errors():
    with pytest.raises(ValueError, match="n_resamples must be an integer >= 2"):
        bootstrap_metric(absolute_error, [0.0, 1.0], [0.0, 1.0], n_resamples=1)
    with pytest.raises(ValueError, match="only 0 of 50 resamples were non-degenerate"):
        bootstrap_metric(rank_correlation, [0.0, 1.0, 2.0], [3.0, 3.0, 3.0], n_resamples=50)
    with pytest.raises(DegenerateMetricError, match="constant"):
        bootstrap_metric(absolute_error, [1.0, 1.0], [0.0, 1.0])


def test_bootstrap_warns_when_most_resamples_degenerate():
    # V = [0, 0, 1]: a resample is constant iff it avoids index 2 or is all index 2:
    # 8/27 + 1/27 = 1/3 of resamples skipped (< 1/2): no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        bootstrap_metric(absolute_error, [0.0, 0.0, 1.0], [0.0, 1.0, 1.0], n_resamples=300)

    def mostly_undefined(v, w):  # defined only when the first drawn policy is index 2: 1/3
        if v[0] != 2.0:
            raise DegenerateMetricError("undefined here")
        return 1.0

    with pytest.warns(RuntimeWarning, match="degenerate"):
        bootstrap_metric(mostly_undefined, [0.0, 1.0, 2.0], [0.0, 1.0, 2.0], n_resamples=300)


# ---------------------------------------------------------------- summarize


def test_summarize_matches_individual_metrics():
    rng = np.random.default_rng(7)
    v = rng.normal(size=12)
    w = v + rng.normal(scale=0.3, size=12)
    s = summarize(v, w, k=(1, 3), n_resamples=200, seed=3)
    assert s["absolute_error"] == absolute_error(v, w)
    assert s["rank_correlation"] == rank_correlation(v, w)
    assert s["pearson_correlation"] == pearson_correlation(v, w)
    assert s["regret@1"] == regret_at_k(v, w)
    assert s["regret@3"] == regret_at_k(v, w, k=3)
    assert s["num_policies"] == 12
    assert (
        s["rank_correlation_std"]
        == bootstrap_metric(rank_correlation, v, w, n_resamples=200, seed=3)[1]
    )
    assert s["regret@3_std"] == bootstrap_metric(regret_at_k, v, w, n_resamples=200, seed=3, k=3)[1]
    assert set(s) == {
        "absolute_error", "absolute_error_std", "rank_correlation", "rank_correlation_std",
        "pearson_correlation", "pearson_correlation_std", "regret@1", "regret@1_std",
        "regret@3", "regret@3_std", "num_policies",
    }  # fmt: skip


def test_summarize_constant_estimates_gives_nan_correlations():
    s = summarize([0.0, 1.0, 2.0, 3.0], [1.0, 1.0, 1.0, 1.0], n_resamples=100)
    assert math.isnan(s["rank_correlation"]) and math.isnan(s["rank_correlation_std"])
    assert math.isnan(s["pearson_correlation"])
    # v = [0, 1/3, 2/3, 1], w = 1/3 each: |w - v| = [1/3, 0, 1/3, 2/3] -> mean 1/3
    assert s["absolute_error"] == pytest.approx(1 / 3)
    # all tied, pessimistic: worst true policy chosen -> regret 1
    assert s["regret@1"] == 1.0
    with pytest.raises(DegenerateMetricError, match="true_values are constant"):
        summarize([1.0, 1.0], [0.0, 1.0])


def test_bootstrap_normalises_by_the_full_true_range():
    import numpy as np

    from torchrl_pcm.metrics import absolute_error, bootstrap_metric

    true = np.array([0.0, 1.0, 1.01, 10.0])
    est = np.array([1.0, 2.0, 0.0, 9.0])
    mean, std = bootstrap_metric(absolute_error, true, est, n_resamples=300, seed=5)
    idx = np.random.default_rng(5).integers(0, 4, size=(300, 4))
    by_hand = [np.mean(np.abs(est[i] - true[i])) / 10.0 for i in idx if np.ptp(true[i]) > 0]
    assert mean == pytest.approx(np.mean(by_hand))
    assert std == pytest.approx(np.std(by_hand, ddof=1))
    # every resample's error is bounded by the largest per-policy error over the full range
    assert mean <= np.max(np.abs(est - true)) / 10.0
