"""The study's statistics (experiments/stats.py) against values computed by hand, or by direct
enumeration written independently here."""

import itertools
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from experiments import stats as S  # noqa: E402


def test_fisher_p_by_hand():
    # 3/3 against 0/3: K = 3 wins of 6; P(a) = C(3,a) C(3,3-a) / C(6,3) = 1, 9, 9, 1 over 20;
    # the tables at most as likely as the observed one (a = 3) are a = 0 and a = 3: p = 2/20
    assert S.fisher_p(3, 3, 0, 3) == pytest.approx(0.1, abs=1e-12)
    # 2/3 against 1/3: P(2) = 9/20, every table is at most that likely: p = 1
    assert S.fisher_p(2, 3, 1, 3) == pytest.approx(1.0)


def test_boschloo_is_scipys_and_never_above_fisher():
    from scipy.stats import boschloo_exact

    assert S.boschloo_p(16, 20, 20, 20) == pytest.approx(boschloo_exact([[16, 4], [20, 0]]).pvalue)
    for k1, k2 in ((16, 20), (4, 9), (12, 7), (19, 20)):
        assert S.boschloo_p(k1, 20, k2, 20) <= S.fisher_p(k1, 20, k2, 20) + 1e-12  # Boschloo is uniformly more powerful
    assert S.boschloo_p(20, 20, 20, 20) == 1.0


def test_holm_by_hand():
    # sorted 0.01, 0.03, 0.04, 0.5 -> 4 x 0.01, 3 x 0.03, max(0.09, 2 x 0.04), max(0.09, 0.5)
    assert S.holm([0.04, 0.01, 0.5, 0.03]) == pytest.approx([0.09, 0.04, 0.5, 0.09])
    assert S.holm([0.3, 0.6]) == pytest.approx([0.6, 0.6])


def test_pearson_x2_and_g_by_hand():
    # 19/20 against 15/20: expected 17 won and 3 lost on each side
    assert S.pearson_x2(19, 20, 20, 34) == pytest.approx(2 * (4 / 17 + 4 / 3))
    g = 2 * (19 * math.log(19 / 17) + 1 * math.log(1 / 3) + 15 * math.log(15 / 17) + 5 * math.log(5 / 3))
    assert S.likelihood_ratio_g(19, 20, 20, 34) == pytest.approx(g)
    assert S.pearson_x2(20, 20, 20, 40) == 0.0 and S.likelihood_ratio_g(20, 20, 20, 40) == 0.0  # a zero margin


def _hypergeom(a, n1, n2, K):
    return math.comb(n1, a) * math.comb(n2, K - a) / math.comb(n1 + n2, K)


def test_conditional_monte_carlo_p_agrees_with_exact_enumeration():
    cells = [(5, 5, 2, 5), (1, 5, 4, 5), (3, 6, 3, 4)]
    # the exact conditional distribution of the sum: every combination of the cells' tables
    supports = [range(max(0, k1 + k2 - n2), min(k1 + k2, n1) + 1) for k1, n1, k2, n2 in cells]
    out = S.conditional_mc(cells, draws=200_000, seed=1)
    for name, f in (("x2", S.pearson_x2), ("g", S.likelihood_ratio_g)):
        obs = sum(f(k1, n1, n2, k1 + k2) for k1, n1, k2, n2 in cells)
        p = 0.0
        for combo in itertools.product(*supports):
            stat = sum(f(a, n1, n2, k1 + k2) for a, (k1, n1, k2, n2) in zip(combo, cells))
            if stat >= obs * (1 - 1e-9):
                p += math.prod(_hypergeom(a, n1, n2, k1 + k2) for a, (k1, n1, k2, n2) in zip(combo, cells))
        assert out[name] == pytest.approx(obs)
        assert out[name + "_p"] == pytest.approx(p, abs=0.005)  # Monte Carlo error ~ 0.001
    assert (out["draws"], out["seed"], out["cells"], out["df"]) == (200_000, 1, 3, 3)


def test_mantel_haenszel_by_hand():
    # two strata: (a, b, c, d) = (10, 5, 5, 10), n = 30 and (4, 6, 2, 8), n = 20
    cells = [(10, 15, 5, 15), (4, 10, 2, 10)]
    R1, S1, R2, S2 = 10 * 10 / 30, 5 * 5 / 30, 4 * 8 / 20, 6 * 2 / 20
    P1, Q1, P2, Q2 = 20 / 30, 10 / 30, 12 / 20, 8 / 20
    R, Sx = R1 + R2, S1 + S2
    var = ((P1 * R1 + P2 * R2) / (2 * R * R) + (P1 * S1 + Q1 * R1 + P2 * S2 + Q2 * R2) / (2 * R * Sx)
           + (Q1 * S1 + Q2 * S2) / (2 * Sx * Sx))
    orr, lo, hi = S.mantel_haenszel(cells)
    assert orr == pytest.approx(R / Sx) and orr == pytest.approx(3.44186, abs=1e-5)
    assert math.log(hi) - math.log(orr) == pytest.approx(S.Z95 * math.sqrt(var))
    assert math.log(orr) - math.log(lo) == pytest.approx(S.Z95 * math.sqrt(var))
    # equal rates in every stratum: OR 1
    assert S.mantel_haenszel([(10, 20, 10, 20), (3, 20, 3, 20)])[0] == pytest.approx(1.0)


def test_log_odds_ratio_with_haldane_correction():
    lor, lo, hi = S.log_odds_ratio(20, 20, 19, 20)  # a zero count: 0.5 added to all four
    assert lor == pytest.approx(math.log(20.5 * 1.5 / (0.5 * 19.5)))
    assert hi - lor == pytest.approx(S.Z95 * math.sqrt(1 / 20.5 + 1 / 0.5 + 1 / 19.5 + 1 / 1.5))
    assert S.log_odds_ratio(15, 20, 10, 20)[0] == pytest.approx(math.log(15 * 10 / (5 * 10)))


def test_fisher_power_by_direct_enumeration():
    from scipy.stats import binom, fisher_exact

    pmf1, pmf2 = binom.pmf(np.arange(21), 20, 0.85), binom.pmf(np.arange(21), 20, 1.0)
    power = sum(pmf1[i] * pmf2[j] for i in range(21) for j in range(21)
                if fisher_exact([[i, 20 - i], [j, 20 - j]]).pvalue <= 0.05)
    assert S.fisher_power(0.85, 1.0) == pytest.approx(power, abs=1e-9)
    assert S.fisher_power(0.85, 1.0) == pytest.approx(0.17, abs=0.005)  # the "~17%"
    assert S.fisher_power(0.5, 0.5) <= 0.05  # at equal rates: at most the level (the test is conservative)


# ------------------------------------------------------------------ Wilson interval (scipy's)
def test_wilson_closed_forms_without_continuity_correction():
    z2 = S.Z95 ** 2
    # k = 0: centre z^2 / (2 (n + z^2)) and half width the same, so [0, z^2 / (n + z^2)]; k = n mirrors it
    assert S.wilson(0, 20) == pytest.approx((0.0, z2 / (20 + z2)), abs=1e-12)
    assert S.wilson(20, 20) == pytest.approx((20 / (20 + z2), 1.0), abs=1e-12)
    # k = n/2: symmetric about 1/2, half width z sqrt(n + z^2) / (2 (n + z^2))
    half = S.Z95 * math.sqrt(10 + z2) / (2 * (10 + z2))
    assert S.wilson(5, 10) == pytest.approx((0.5 - half, 0.5 + half), abs=1e-12)
    # the continuity-corrected interval ('wilsoncc') is wider: not the one used
    from scipy.stats import binomtest

    cc = binomtest(9, 20).proportion_ci(method="wilsoncc")
    lo, hi = S.wilson(9, 20)
    assert cc.low < lo - 1e-3 and hi + 1e-3 < cc.high
    assert S.wilson(3, 0) == pytest.approx((float("nan"),) * 2, nan_ok=True)


def test_fisher_p_is_two_sided():
    # 3/3 against 0/3: the one-sided p would be 1/20; the two-sided one adds the mirror table
    assert S.fisher_p(3, 3, 0, 3) == pytest.approx(2 / 20)
    assert S.fisher_p(0, 3, 3, 3) == pytest.approx(2 / 20)
    assert S.fisher_p(0, 0, 5, 20) == 1.0  # a zero margin



def _exact_fisher(k1, n1, k2, n2):
    """The two-sided Fisher p in exact rationals: the tables at most as likely as the observed one."""
    from fractions import Fraction

    K = k1 + k2
    pr = [Fraction(math.comb(n1, a) * math.comb(n2, K - a), math.comb(n1 + n2, K))
          for a in range(max(0, K - n2), min(K, n1) + 1)]
    return sum(q for q in pr if q <= pr[k1 - max(0, K - n2)])


def test_fisher_power_counts_a_p_of_exactly_alpha():
    # 4/6 against 19/19 has p = 1/20 exactly; scipy's float is an ulp above 0.05
    assert _exact_fisher(4, 6, 19, 19) * 20 == 1 and S.fisher_p(4, 6, 19, 19) == pytest.approx(0.05)
    from scipy.stats import binom

    p1, p2 = 0.5, 0.9
    exact = sum(binom.pmf(i, 6, p1) * binom.pmf(j, 19, p2) for i in range(7) for j in range(20)
                if _exact_fisher(i, 6, j, 19) <= 0.05)
    assert S.fisher_power(p1, p2, 6, 19) == pytest.approx(exact, abs=1e-12)

# ------------------------------------------------------------------ aggregates, by hand
def test_iqm_fractional_weights_by_hand():
    # n = 6: the middle half is [1.5, 4.5] of the ranks: half of the 2nd and 5th scores, all of the 3rd and 4th
    assert S.iqm([100, 0, 3, 1, 10, 2]) == pytest.approx((0.5 * 1 + 2 + 3 + 0.5 * 10) / 3)
    # n = 8: exactly the 3rd to 6th scores
    assert S.iqm([0, 0, 1, 2, 3, 4, 50, 60]) == pytest.approx(2.5)
    assert math.isnan(S.iqm([]))


def test_stratified_bootstrap_quartiles_by_hand():
    # two settings of trials [0, 1]: each resample sums Binomial(2, 1/2) per setting, so the pooled mean
    # is S/4 with S ~ Binomial(4, 1/2), CDF 1/16, 5/16, 11/16, 15/16: its quartiles are 1/4 and 3/4
    assert S.stratified_bootstrap({"a": [0, 1], "b": [1, 0]}, np.mean, n_boot=4000, alpha=0.5) == (0.5, 0.25, 0.75)
    # settings 0 and 1 resampled within themselves: the pooled mean cannot move
    assert S.stratified_bootstrap({"a": [0, 0], "b": [1, 1]}, np.mean, n_boot=500, alpha=0.5) == (0.5, 0.5, 0.5)


def test_prob_improvement_point_by_hand():
    # s1: x = 1, 3, 3 against y = 2, 2: pairs (1,2) lose twice, (3,2) win four times -> 4/6; s2: 0 < 1 -> 0
    assert S.prob_improvement({"s1": [1, 3, 3], "s2": [0]}, {"s1": [2, 2], "s2": [1]}, n_boot=10)[0] \
        == pytest.approx((4 / 6 + 0) / 2)
    # ties count one half: x = 2, 2 against y = 2, 3 -> (0.5 + 0 + 0.5 + 0) / 4
    assert S.prob_improvement({"s": [2, 2]}, {"s": [2, 3]}, n_boot=10)[0] == pytest.approx(0.25)
    # settings only one agent has are left out
    assert S.prob_improvement({"s": [1], "t": [9]}, {"s": [0]}, n_boot=10)[0] == 1.0


# ------------------------------------------------------------------ aggregates against rliable
def _rliable():
    return (pytest.importorskip("rliable.library", reason="rliable is not installed (pip install -e '.[rliable]')"),
            pytest.importorskip("rliable.metrics", reason="rliable is not installed (pip install -e '.[rliable]')"))


def _scores(seed, shift=0.0, runs=20):
    """(runs x 3 settings) scores, settings far apart (a bootstrap that mixed them would be much wider),
    rounded to 0.1 so that trials tie."""
    rng = np.random.default_rng(seed)
    return np.round(rng.normal([0.0, 5.0, 10.0], [1.0, 2.0, 0.5], size=(runs, 3)) + shift, 1)


def _groups(m):
    return {f"s{j}": m[:, j] for j in range(m.shape[1])}


def test_iqm_and_prob_improvement_points_equal_rliables():
    rly, rlm = _rliable()
    x, y = _scores(1, 0.3), _scores(2)
    assert S.iqm(x) == pytest.approx(rlm.aggregate_iqm(x), rel=1e-12)  # 60 trials: a multiple of 4
    assert S.iqm(x[:, :1]) == pytest.approx(rlm.aggregate_iqm(x[:, :1]), rel=1e-12)
    p = S.prob_improvement(_groups(x), _groups(y), n_boot=10)[0]
    assert p == pytest.approx(rlm.probability_of_improvement(x, y), rel=1e-12)
    assert S.prob_improvement(_groups(x), _groups(x), n_boot=10)[0] == rlm.probability_of_improvement(x, x) == 0.5


def test_stratified_bootstrap_intervals_agree_with_rliables():
    rly, rlm = _rliable()
    x, y = _scores(3, 0.3), _scores(4)
    for ours, theirs in ((S.iqm, rlm.aggregate_iqm), (np.mean, rlm.aggregate_mean)):
        pt, lo, hi = S.stratified_bootstrap(_groups(x), ours, n_boot=10_000, seed=0)
        np.random.seed(0)  # rliable's StratifiedBootstrap draws its indices from numpy's global generator
        points, cis = rly.get_interval_estimates({"x": x}, lambda m, f=theirs: np.array([f(m)]), reps=10_000)
        assert pt == pytest.approx(points["x"][0], rel=1e-12)
        # two Monte Carlo estimates of the same percentiles: each within 5% of the width
        # (about 7 standard errors of their difference at 10000 resamples)
        assert lo == pytest.approx(cis["x"][0, 0], abs=0.05 * (hi - lo))
        assert hi == pytest.approx(cis["x"][1, 0], abs=0.05 * (hi - lo))
    pt, lo, hi = S.prob_improvement(_groups(x), _groups(y), n_boot=2000, seed=0)
    np.random.seed(0)
    points, cis = rly.get_interval_estimates({"x,y": [x, y]}, lambda a, b: np.array([rlm.probability_of_improvement(a, b)]),
                                             reps=2000)  # scipy's Mann-Whitney per resample: slow
    assert pt == pytest.approx(points["x,y"][0], rel=1e-12)
    assert lo == pytest.approx(cis["x,y"][0, 0], abs=0.1 * (hi - lo))
    assert hi == pytest.approx(cis["x,y"][1, 0], abs=0.1 * (hi - lo))
