"""The study's tables: one row per setting x agent x metric, our won/n beside the paper's,
with interval estimates and the aggregate reliability statistics; as rows (dicts) and CSV.

Knows the trials (experiments.runs), the statistics (experiments.stats) and the paper's numbers
(experiments.paper); knows nothing of figures or Markdown (experiments.report).
"""

from __future__ import annotations

import csv
from collections import Counter
from pathlib import Path

import numpy as np

from experiments.paper import AGENTS, CASE_NAMES, CFD_TABLES, METRICS, OOD_LABELS, TABLES, load_paper
from experiments.runs import Trial, _same, group, steps_to, variant_of
from experiments.stats import (ALPHA, boschloo_p, conditional_mc, fisher_p, fisher_power, holm, iqm, log_odds_ratio,
                               mantel_haenszel, prob_improvement, stratified_bootstrap, wilson)


# ============================================================================ metrics
def trial_metric(t: Trial, metric: str) -> bool | None:
    """Whether a trial counts as won for a table metric (None: not available for this trial)."""
    if metric in ("won", "won_eval"):
        return t.won
    if metric == "won_random100":
        r = t.tests.get("random100")
        return None if r is None else bool(r["all_won"])
    if metric.startswith("won_ood_"):
        w = t.point_wins("ood")
        label = metric[len("won_ood_"):]
        if w is None or label not in OOD_LABELS or OOD_LABELS.index(label) >= len(w):
            return None
        return bool(w[OOD_LABELS.index(label)])
    raise ValueError(f"unknown metric {metric!r}")


def default_reward(t: Trial) -> bool:
    s = t.res.get("settings", {})
    return (_same(s.get("c1", 100.0), 100.0) and _same(s.get("c2", 10.0), 10.0)
            and s.get("dense_reward", "progress") == "progress" and s.get("target", "fixed") == "fixed")


def _fmt_steps(v: np.ndarray) -> str:
    v = v[np.isfinite(v)]
    if not len(v):
        return "-"
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return f"{med / 1000:.1f}k [{q1 / 1000:.1f}k, {q3 / 1000:.1f}k]"


def table_rows(trials, table: str, presets=None, paper=None) -> list[dict]:
    """One row per preset x agent x metric of a table: our won/n with its Wilson interval beside
    the paper's won/20, the flag and the two exact tests (compare_with_paper), test returns,
    and sample efficiency."""
    paper = load_paper() if paper is None else paper
    if presets is None:
        presets = TABLES[table] + CFD_TABLES.get(table, [])
    rows = []
    found = list(dict.fromkeys(t.preset for t in trials))
    # runs that match no preset, a variant of one of the table's (e.g. fewer episodes): their own
    # rows after it, without the paper's numbers (the paper ran the preset's settings)
    presets = [q for p in presets for q in [p] + [v for v in found if variant_of(v)[0] == p and variant_of(v)[1]]]
    for preset in presets:
        base, diff = variant_of(preset)
        for agent in AGENTS:
            ts = group(trials, preset, agent)
            for metric in METRICS[table]:
                vals = [v for v in (trial_metric(t, metric) for t in ts) if v is not None]
                n, k = len(vals), int(sum(vals))
                lo, hi = wilson(k, n) if n else (float("nan"), float("nan"))
                pk, pn = paper.get((table, preset, agent, metric), (None, None))
                case = CASE_NAMES.get(base, base) + (f" [{diff}]" if diff else "")
                row = {"table": table, "preset": preset, "case": case, "agent": agent,
                       "metric": metric, "n": n, "won": k if n else None, "rate": k / n if n else None,
                       "ci_lo": lo if n else None, "ci_hi": hi if n else None,
                       "paper_won": pk, "paper_of": pn}
                compare_with_paper(row)
                if preset in CFD_PRESETS:  # which solver and grid each trial trained on
                    row["cfd_physics"] = physics_of(ts)
                rets = np.array([t.test_return for t in ts])
                row["return_mean"] = float(rets.mean()) if n else None
                row["return_iqm"] = iqm(rets) if n else None
                s_won = np.array([steps_to(t, "won") for t in ts])
                row["steps_to_won"] = _fmt_steps(s_won) if n else "-"
                row["reached_won"] = int(np.isfinite(s_won).sum()) if n else None
                if n and all(default_reward(t) for t in ts):
                    s_ret = np.array([steps_to(t, "return") for t in ts])
                    row["steps_to_105"] = _fmt_steps(s_ret)
                    row["reached_105"] = int(np.isfinite(s_ret).sum())
                else:
                    row["steps_to_105"], row["reached_105"] = "-", None
                rows.append(row)
    return rows


CFD_PRESETS = {p for ps in CFD_TABLES.values() for p in ps}
# the solver of a kept CFD row whose analysis recorded none: every analysis since the trials record
# their solver and grid does; the ones before counted the first-generation trials only
EARLIER_CFD = "first-generation solver, grid not recorded"  # its trials: docs/results/study/archive_solver1


def physics_of(trials) -> str:
    """The solvers and grids of CFD trials, with their counts: ``solver 2, grid c50: 20`` (``-``: none)."""
    counts = Counter(t.physics() for t in trials)
    return "; ".join(f"{k}: {n}" for k, n in sorted(counts.items())) or "-"


def compare_with_paper(row: dict) -> dict:
    """Our won/n against the paper's won/20 in a row (in place): ``fisher_p`` and ``boschloo_p``,
    the two-sided exact tests, and ``flag``: Fisher's p < ALPHA (5%), the test named before
    computing (docs/study.md); None where either count is missing. The Wilson interval only
    describes our rate."""
    n, k, pk, pn = row.get("n"), row.get("won"), row.get("paper_won"), row.get("paper_of")
    if n and pk is not None:
        row["fisher_p"] = fisher_p(k, n, pk, pn)
        row["boschloo_p"] = boschloo_p(k, n, pk, pn)
        row["flag"] = bool(row["fisher_p"] < ALPHA)
    else:
        row["flag"], row["fisher_p"], row["boschloo_p"] = None, None, None
    return row


VERDICT_DRAWS, VERDICT_SEED = 100_000, 0


def verdict(rows, draws: int = VERDICT_DRAWS, seed: int = VERDICT_SEED, exclude=()) -> dict:
    """One verdict over the cells of ``rows`` that have our trials and a paper count (rows kept
    from an earlier analysis, †, have no archived trials and are left out, as are the presets
    ``exclude``): the sums of Pearson X^2 and likelihood-ratio G with their exact conditional
    Monte Carlo p (``stats.conditional_mc``: ``draws`` tables per cell, seed ``seed``), the
    Mantel-Haenszel pooled odds ratio (ours against the paper's) with its Robins-Breslow-Greenland
    95% interval, the cells flagged by Fisher's test, Holm-adjusted Fisher p of every cell, each
    cell's log odds ratio (forest plot), and the power of a 20-vs-20 Fisher test at 5%."""
    cells = [r for r in rows if r.get("n") and r.get("paper_won") is not None and not r.get("kept")
             and r["preset"] not in exclude]
    counts = [(r["won"], r["n"], r["paper_won"], r["paper_of"]) for r in cells]
    if not counts:
        return {}
    adj = holm([r["fisher_p"] for r in cells])
    per_cell = []
    for r, c, a in zip(cells, counts, adj):
        lor, lo, hi = log_odds_ratio(*c)
        per_cell.append({"preset": r["preset"], "case": r["case"], "agent": r["agent"], "metric": r["metric"],
                         "won": c[0], "n": c[1], "paper_won": c[2], "paper_of": c[3], "fisher_p": r["fisher_p"],
                         "boschloo_p": r["boschloo_p"], "holm_p": float(a), "log_or": lor, "log_or_lo": lo,
                         "log_or_hi": hi})
    mh = mantel_haenszel(counts)
    left = [r for r in rows if r.get("kept") or r["preset"] in exclude]
    return {**conditional_mc(counts, draws, seed), "won": sum(c[0] for c in counts), "trials": sum(c[1] for c in counts),
            "paper_won": sum(c[2] for c in counts), "paper_trials": sum(c[3] for c in counts),
            "mh_or": mh[0], "mh_lo": mh[1], "mh_hi": mh[2], "flagged": sum(bool(r["flag"]) for r in cells),
            "alpha": ALPHA, "holm_min": float(adj.min()), "per_cell": per_cell,
            "left_out": [f"{r['case']}/{r['agent']}" + (" †" if r.get("kept") else "") for r in left],
            "power": {f"{p1:g} vs {p2:g}": fisher_power(p1, p2) for p1, p2 in ((0.85, 1.0), (0.75, 0.95), (0.5, 0.8))}}


def normalised_returns(trials, presets) -> dict:
    """{agent: {preset: test returns min-max normalised per preset over every agent's trials}}."""
    out = {a: {} for a in AGENTS}
    for p in presets:
        ts = group(trials, p)
        if not ts:
            continue
        r = np.array([t.test_return for t in ts])
        lo, span = r.min(), r.max() - r.min()
        for a in AGENTS:
            x = np.array([t.test_return for t in ts if t.agent == a])
            if len(x):
                out[a][p] = (x - lo) / span if span > 0 else np.ones_like(x)
    return out


def reliability(trials, presets, n_boot: int = 2000, seed: int = 0) -> dict:
    """Aggregate interval estimates per agent over the settings (stratified bootstrap, 95%):
    win rate, mean and IQM of the per-setting min-max normalised test return; and P(X > Y) of
    the raw test return for each pair of agents.

    Only the settings that every agent with trials has run enter ("settings"; the others are
    "left_out"), so that the agents are compared on the same settings and each setting's min-max
    normalisation spans every agent (over one agent's trials alone it would stretch their spread,
    winners included, to [0, 1])."""
    presets = [p for p in presets if group(trials, p)]
    agents = [a for a in AGENTS if any(group(trials, p, a) for p in presets)]
    left_out = [p for p in presets if not all(group(trials, p, a) for a in agents)]
    presets = [p for p in presets if p not in left_out]
    norm = normalised_returns(trials, presets)
    per_agent = {}
    for a in AGENTS:
        wins = {p: np.array([float(t.won) for t in group(trials, p, a)]) for p in presets}
        wins = {p: v for p, v in wins.items() if len(v)}
        if not wins:
            continue
        per_agent[a] = {
            "settings": len(wins), "trials": int(sum(len(v) for v in wins.values())),
            "win_rate": stratified_bootstrap(wins, np.mean, n_boot, seed),
            "norm_return_mean": stratified_bootstrap(norm[a], np.mean, n_boot, seed),
            "norm_return_iqm": stratified_bootstrap(norm[a], iqm, n_boot, seed),
        }
    raw = {a: {p: np.array([t.test_return for t in group(trials, p, a)]) for p in presets} for a in AGENTS}
    pairs = {}
    for x in AGENTS:
        for y in AGENTS:
            if x != y and x in per_agent and y in per_agent:
                pairs[f"P({x} > {y})"] = prob_improvement(raw[x], raw[y], n_boot, seed)
    return {"agents": per_agent, "prob_improvement": pairs, "settings": presets, "left_out": left_out}


# ============================================================================ outputs
CSV_FIELDS = ["table", "preset", "case", "agent", "metric", "n", "won", "rate", "ci_lo", "ci_hi", "paper_won",
              "paper_of", "flag", "fisher_p", "boschloo_p", "return_mean", "return_iqm", "steps_to_won", "reached_won",
              "steps_to_105", "reached_105", "kept"]


def write_csv(rows, path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = CSV_FIELDS + (["cfd_physics"] if any("cfd_physics" in r for r in rows) else [])  # a table with a CFD row
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else (f"{r[k]:.4f}" if isinstance(r[k], float) else r[k]))
                        for k in fields})


def keep_earlier_rows(rows, prev: dict) -> dict | None:
    """Rows without trials take the row of an earlier analysis (``prev``: its TABLE.json, parsed) where
    that one had trials, marked ``kept``: the runs of a cell can be lost while its published
    numbers stand. The reliability statistics cannot be recomputed without every trial, so the
    earlier analysis's statistics are returned (the oldest ones that still stand, when that
    analysis kept rows itself) to be shown beside the new ones; None if no row was kept."""
    if not prev:
        return None
    old = {(r["preset"], r["agent"], r["metric"]): r for r in prev["rows"] if r.get("n")}
    kept = 0
    for i, r in enumerate(rows):
        o = old.get((r["preset"], r["agent"], r["metric"]))
        if not r["n"] and o is not None:
            rows[i] = compare_with_paper({**o, "kept": True})
            if r["preset"] in CFD_PRESETS:  # an analysis that did not record them predates the campaign's (solver 2)
                rows[i].setdefault("cfd_physics", EARLIER_CFD)
            kept += 1
    return (prev.get("earlier_reliability") or prev.get("reliability")) if kept else None
