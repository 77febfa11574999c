"""Statistics of win counts and scores, hand-written with numpy (no study knowledge here).

- ``wilson(k, n)``: 95% Wilson score interval of a win rate k/n.
- ``fisher_p(k1, n1, k2, n2)``: two-sided Fisher exact test of two win rates.
- ``iqm(x)``: interquartile mean (mean of the middle 50%).
- ``stratified_bootstrap(groups, stat)``: percentile CI of a statistic of the pooled trials, with
  trials resampled with replacement within each setting (stratum).
- ``prob_improvement(x_groups, y_groups)``: P(X > Y), the probability that a trial of agent X
  beats a trial of agent Y on the same setting (Mann-Whitney, ties count 1/2), averaged over
  settings, with a stratified bootstrap CI.
"""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of the proportion k/n (n > 0)."""
    if n <= 0:
        return float("nan"), float("nan")
    p = k / n
    z2 = z * z
    den = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / den
    half = z / den * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher exact test p-value of the 2x2 table (k1, n1-k1; k2, n2-k2)."""
    from math import comb

    K, N = k1 + k2, n1 + n2
    denom = comb(N, K)

    def prob(a):
        return comb(n1, a) * comb(n2, K - a) / denom

    p_obs = prob(k1)
    lo, hi = max(0, K - n2), min(K, n1)
    return float(min(1.0, sum(prob(a) for a in range(lo, hi + 1) if prob(a) <= p_obs * (1 + 1e-7))))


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

