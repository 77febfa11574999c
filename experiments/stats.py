"""Statistics of win counts and scores (no study knowledge here).

- ``wilson(k, n)``: 95% Wilson score interval of a win rate k/n, without continuity correction
  (scipy's ``binomtest(k, n).proportion_ci(method="wilson")``).
- ``fisher_p(k1, n1, k2, n2)``: two-sided Fisher exact test of two win rates (scipy's ``fisher_exact``).
- ``mann_whitney(x, y)``: two-sided Mann-Whitney U test of two samples (scipy's ``mannwhitneyu``),
  with the method it used and P(X < Y).
- ``iqm(x)``: interquartile mean (mean of the middle 50%).
- ``stratified_bootstrap(groups, stat)``: percentile CI of a statistic of the pooled trials, with
  trials resampled with replacement within each setting (stratum).
- ``prob_improvement(x_groups, y_groups)``: P(X > Y), the probability that a trial of agent X
  beats a trial of agent Y on the same setting (Mann-Whitney, ties count 1/2), averaged over
  settings, with a stratified bootstrap CI.

The last three are the aggregates of rliable (Agarwal et al. 2021), written here with numpy:
rliable pulls in arch, statsmodels, pandas and seaborn, and needs the same number of trials in
every setting. tests/test_stats.py checks them against rliable where it is installed (the
``rliable`` extra). One difference: rliable's IQM is ``scipy.stats.trim_mean(x, 0.25)``, which
drops whole trials; ours weighs the trials at the quartiles fractionally, so the two agree where
the number of trials is a multiple of 4 (20 per setting in the study).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import binomtest, fisher_exact

Z95 = 1.959963984540054  # the 97.5% normal quantile: the 95% intervals of the odds ratios below


def wilson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval (no continuity correction) of the proportion k/n; (nan, nan) if n = 0."""
    if n <= 0:
        return float("nan"), float("nan")
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def fisher_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher exact test p-value of the 2x2 table (k1, n1-k1; k2, n2-k2)."""
    return float(fisher_exact([[k1, n1 - k1], [k2, n2 - k2]], alternative="two-sided").pvalue)


def mann_whitney(x, y) -> dict:
    """Two-sided Mann-Whitney U test of samples ``x`` and ``y`` (scipy's ``mannwhitneyu``, its default
    method, named in the result: ``exact`` where a sample has at most 8 values and there are no
    ties, else ``asymptotic``, the normal approximation with tie and continuity corrections).
    Returns n, m, U (of x), p, the method, and ``p_less``: P(X < Y) + P(X = Y)/2 = 1 - U / (n m);
    p and the rest nan where a sample is empty."""
    from scipy.stats import mannwhitneyu

    x, y = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
    n, m = len(x), len(y)
    if not n or not m:
        return {"n": n, "m": m, "U": float("nan"), "p": float("nan"), "method": None, "p_less": float("nan")}
    both = np.concatenate([x, y])
    ties = len(np.unique(both)) < len(both)
    method = "asymptotic" if (n > 8 and m > 8) or ties else "exact"
    r = mannwhitneyu(x, y, alternative="two-sided", method=method)
    return {"n": n, "m": m, "U": float(r.statistic), "p": float(r.pvalue), "method": method,
            "p_less": 1.0 - float(r.statistic) / (n * m)}


def iqm(x) -> float:
    """Interquartile mean: the mean of the scores between the 25th and 75th percentiles
    (the middle half of the sorted scores, fractional weights at the cut points)."""
    x = np.sort(np.asarray(x, dtype=float).ravel())
    n = len(x)
    if n == 0:
        return float("nan")
    lo, hi = 0.25 * n, 0.75 * n
    w = np.clip(np.minimum(np.arange(1, n + 1), hi) - np.maximum(np.arange(n), lo), 0.0, 1.0)
    return float(np.sum(w * x) / np.sum(w))


def stratified_bootstrap(groups: dict, stat, n_boot: int = 2000, seed: int = 0, alpha: float = 0.05):
    """(point, lo, hi): stat of the pooled trials and its percentile CI, resampling trials with
    replacement within each group (setting). ``groups``: {setting: 1-D array}; ``stat``: f(array)."""
    rng = np.random.default_rng(seed)
    arrays = [np.asarray(v, dtype=float) for v in groups.values() if len(v)]
    if not arrays:
        return float("nan"), float("nan"), float("nan")
    point = stat(np.concatenate(arrays))
    reps = np.empty(n_boot)
    for b in range(n_boot):
        reps[b] = stat(np.concatenate([a[rng.integers(0, len(a), len(a))] for a in arrays]))
    lo, hi = np.quantile(reps, [alpha / 2, 1 - alpha / 2])
    return float(point), float(lo), float(hi)


def _p_greater(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) + P(X = Y)/2 over all pairs (the Mann-Whitney U statistic / (n m))."""
    d = x[:, None] - y[None, :]
    return float(np.mean((d > 0) + 0.5 * (d == 0)))


def prob_improvement(x_groups: dict, y_groups: dict, n_boot: int = 2000, seed: int = 0, alpha: float = 0.05):
    """(point, lo, hi) of P(X > Y) averaged over the settings both agents have, with a CI from
    resampling each agent's trials within each setting."""
    keys = [k for k in x_groups if k in y_groups and len(x_groups[k]) and len(y_groups[k])]
    if not keys:
        return float("nan"), float("nan"), float("nan")
    xs = [np.asarray(x_groups[k], dtype=float) for k in keys]
    ys = [np.asarray(y_groups[k], dtype=float) for k in keys]
    point = float(np.mean([_p_greater(x, y) for x, y in zip(xs, ys)]))
    rng = np.random.default_rng(seed)
    reps = np.empty(n_boot)
    for b in range(n_boot):
        reps[b] = np.mean([_p_greater(x[rng.integers(0, len(x), len(x))], y[rng.integers(0, len(y), len(y))])
                           for x, y in zip(xs, ys)])
    lo, hi = np.quantile(reps, [alpha / 2, 1 - alpha / 2])
    return point, float(lo), float(hi)



# ============================================================================ two-sample tests of win counts
ALPHA = 0.05  # the flag: two-sided Fisher exact test at 5%, named before computing (docs/study.md)


def boschloo_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Boschloo exact test p-value of the 2x2 table (k1, n1-k1; k2, n2-k2) (scipy's
    ``boschloo_exact``: Fisher's p as the statistic, maximised over the nuisance win rate)."""
    from scipy.stats import boschloo_exact

    if k1 + k2 in (0, n1 + n2):  # a zero margin: the two samples cannot differ
        return 1.0
    return float(boschloo_exact([[k1, n1 - k1], [k2, n2 - k2]], alternative="two-sided").pvalue)


def holm(p) -> np.ndarray:
    """Holm's step-down adjustment of the p-values ``p`` (family-wise error): the i-th smallest
    becomes max over j <= i of min(1, (m - j + 1) p_(j)); returned in the input order."""
    p = np.asarray(p, dtype=float)
    m = len(p)
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adj
    return out


def _expected(a, n1, n2, K):
    """Observed and expected counts of the 2x2 tables with a wins among n1 (K wins in all)."""
    N = n1 + n2
    obs = np.stack([a, n1 - a, K - a, n2 - K + a], axis=-1).astype(float)
    exp = np.array([n1 * K, n1 * (N - K), n2 * K, n2 * (N - K)], dtype=float) / N
    return obs, exp


def pearson_x2(a, n1: int, n2: int, K: int):
    """Pearson's X^2 of the 2x2 table(s) with ``a`` wins of n1 and K - a of n2 (0 where a margin is 0)."""
    obs, exp = _expected(np.asarray(a), n1, n2, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(exp > 0, (obs - exp) ** 2 / np.where(exp > 0, exp, 1.0), 0.0)
    return terms.sum(-1)


def likelihood_ratio_g(a, n1: int, n2: int, K: int):
    """The likelihood-ratio statistic G = 2 sum O ln(O / E) of the 2x2 table(s) (0 ln 0 = 0)."""
    obs, exp = _expected(np.asarray(a), n1, n2, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(obs > 0, obs * np.log(np.where(obs > 0, obs, 1.0) / np.where(exp > 0, exp, 1.0)), 0.0)
    return 2.0 * terms.sum(-1)


def conditional_mc(cells, draws: int = 100_000, seed: int = 0) -> dict:
    """Sums of X^2 and G over independent 2x2 tables ``cells`` ((k1, n1, k2, n2) each) and their
    exact conditional Monte Carlo p-values: each table is drawn with its margins fixed (k1 from the
    hypergeometric distribution of K = k1 + k2 wins among n1 + n2, n1 of them ours), ``draws``
    times with ``numpy.random.default_rng(seed)``; p = (1 + #{simulated sum >= observed}) / (1 + draws)."""
    rng = np.random.default_rng(seed)
    obs = {"x2": 0.0, "g": 0.0}
    sim = {"x2": np.zeros(draws), "g": np.zeros(draws)}
    for k1, n1, k2, n2 in cells:
        K = k1 + k2
        lo, hi = max(0, K - n2), min(K, n1)
        support = np.arange(lo, hi + 1)
        a = rng.hypergeometric(K, n1 + n2 - K, n1, size=draws) if 0 < K < n1 + n2 else np.full(draws, K if K == 0 else n1)
        for name, f in (("x2", pearson_x2), ("g", likelihood_ratio_g)):
            table = f(support, n1, n2, K)
            obs[name] += float(f(k1, n1, n2, K))
            sim[name] += table[a - lo]
    out = {"cells": len(cells), "draws": draws, "seed": seed,
           "df": sum(1 for k1, n1, k2, n2 in cells if 0 < k1 + k2 < n1 + n2)}
    for name in ("x2", "g"):
        out[name] = obs[name]
        out[name + "_p"] = float((1 + np.sum(sim[name] >= obs[name] * (1 - 1e-9))) / (1 + draws))
    return out


def mantel_haenszel(cells, z: float = Z95) -> tuple[float, float, float]:
    """(pooled odds ratio, lo, hi): the Mantel-Haenszel odds ratio of ours against the paper's
    over the 2x2 tables ``cells`` ((k1, n1, k2, n2): our wins of n1, the paper's of n2), with the
    Robins-Breslow-Greenland variance of its logarithm for the 95% interval."""
    R = S = PR = PS_QR = QS = 0.0
    for k1, n1, k2, n2 in cells:
        a, b, c, d, n = k1, n1 - k1, k2, n2 - k2, n1 + n2
        r, s = a * d / n, b * c / n
        p, q = (a + d) / n, (b + c) / n
        R, S = R + r, S + s
        PR, PS_QR, QS = PR + p * r, PS_QR + p * s + q * r, QS + q * s
    if R == 0 or S == 0:
        return float("nan"), float("nan"), float("nan")
    orr = R / S
    se = math.sqrt(PR / (2 * R * R) + PS_QR / (2 * R * S) + QS / (2 * S * S))
    return orr, orr * math.exp(-z * se), orr * math.exp(z * se)


def log_odds_ratio(k1: int, n1: int, k2: int, n2: int, z: float = Z95) -> tuple[float, float, float]:
    """(log OR, lo, hi) of ours (k1/n1) against the paper's (k2/n2), Woolf's 95% interval; 0.5
    added to every count of a table with a zero count (Haldane-Anscombe)."""
    a, b, c, d = k1, n1 - k1, k2, n2 - k2
    if min(a, b, c, d) == 0:
        a, b, c, d = a + 0.5, b + 0.5, c + 0.5, d + 0.5
    lor = math.log(a * d / (b * c))
    se = math.sqrt(1 / a + 1 / b + 1 / c + 1 / d)
    return lor, lor - z * se, lor + z * se


def fisher_power(p1: float, p2: float, n1: int = 20, n2: int = 20, alpha: float = ALPHA) -> float:
    """The power of the two-sided Fisher exact test at level alpha of n1 trials at win rate p1
    against n2 at p2: the probability, by enumerating every pair of counts, that p <= alpha. A p-value
    equal to alpha counts up to rounding: scipy's p of a table whose exact p is 1/20 (2/4 against 0/12)
    can land an ulp on either side of 0.05."""
    def binom(k, n, p):
        return math.comb(n, k) * p ** k * (1 - p) ** (n - k)

    return float(sum(binom(i, n1, p1) * binom(j, n2, p2) for i in range(n1 + 1) for j in range(n2 + 1)
                     if fisher_p(i, n1, j, n2) <= alpha * (1 + 1e-9)))
