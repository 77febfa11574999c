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
