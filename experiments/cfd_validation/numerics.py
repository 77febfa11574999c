"""The study's numerics: means over whole shedding periods, the three-grid h -> 0 procedure of
Celik et al. (2008, J. Fluids Eng. 130, 078001), and the paper's fit of its forces."""

from __future__ import annotations

import math

import numpy as np


def fit(alpha_deg):
    """The paper's fit of its CFD forces (Eq. 3), a comparison only: (cL, cD)."""
    a = math.radians(alpha_deg)
    return 1.3433 * math.sin(2 * a), 1.5055 - 1.3509 * math.cos(2 * a)


def period_mean(t: np.ndarray, q: np.ndarray, cl: np.ndarray, t_start: float) -> dict:
    """Mean of q over the whole periods of cl's oscillation after t_start, with a batch-means
    standard error (one batch per period); a flow with fewer than two periods: five equal batches."""
    m = t >= t_start
    t, q, cl = t[m], q[m], cl[m]
    x = cl - cl.mean()
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0)) + 1  # upward crossings
    amplitude = float(x.std())
    if len(up) >= 3 and amplitude > 1e-3:
        # keep crossings separated by at least half the median spacing (noise near a crossing)
        keep = [up[0]]
        for i in up[1:]:
            if t[i] - t[keep[-1]] > 0.5 * np.median(np.diff(t[up])):
                keep.append(i)
        up = np.array(keep)
    if len(up) >= 3 and amplitude > 1e-3:
        batches = [q[a:b].mean() for a, b in zip(up[:-1], up[1:])]
        window = (float(t[up[0]]), float(t[up[-1]]))
        period = (window[1] - window[0]) / len(batches)
        mean = float(q[up[0]:up[-1]].mean())
    else:
        edges = np.linspace(0, len(q), 6).astype(int)
        batches = [q[a:b].mean() for a, b in zip(edges[:-1], edges[1:])]
        window, period, mean = (float(t[0]), float(t[-1])), None, float(q.mean())
    k = len(batches)
    se = float(np.std(batches, ddof=1) / math.sqrt(k)) if k > 1 else float("nan")
    return {"mean": mean, "se": se, "batches": k, "period": period, "window": window}


def celik(h: list[float], phi: list[float]) -> dict:
    """Observed order (fixed-point iteration), h -> 0 value and fine-grid convergence index
    GCI = 1.25 |e21| / (r21^p - 1) from three grids (h coarse to fine)."""
    h3, h2, h1 = h
    p3, p2, p1 = phi
    r21, r32 = h2 / h1, h3 / h2
    e21, e32 = p2 - p1, p3 - p2
    out = {"monotone": bool(e21 * e32 > 0)}
    if e21 == 0 or e32 == 0:
        return {**out, "order": None, "extrapolated": p1, "gci": 0.0}
    s = math.copysign(1.0, e32 / e21)
    p = abs(math.log(abs(e32 / e21))) / math.log(r21)
    for _ in range(200):
        q = math.log(max(1e-12, (r21 ** p - s) / (r32 ** p - s)))
        p_new = abs(math.log(abs(e32 / e21)) + q) / math.log(r21)
        if abs(p_new - p) < 1e-12:
            break
        p = p_new
    ext = (r21 ** p * p1 - p2) / (r21 ** p - 1)
    gci = 1.25 * abs(e21 / p1) / (r21 ** p - 1) if p1 else float("nan")
    return {**out, "order": p, "extrapolated": ext, "gci": gci}


def clean(c: dict) -> bool:
    """Whether celik()'s extrapolation is a reference: a monotone series of observed order in [0.5, 3]."""
    return c["monotone"] and c["order"] is not None and 0.5 <= c["order"] <= 3


def order_text(c: dict) -> str:
    """A table cell for celik()'s observed order."""
    return "-" if c["order"] is None else f"{c['order']:.2f}" + ("" if c["monotone"] else " (not monotone)")
