"""Aggregation and statistics of study runs: tables beside the paper's, interval estimates.

Runs are found by their ``results.json`` anywhere under the given roots (a study root, a Hydra
multirun, an ensemble's ``member_XX/``, a single run), and grouped by setting and agent. The
setting (preset) of a run is recognised from the settings it recorded (``results.json`` ->
``settings``, and ``env``), compared with those of every preset of ``conf/experiment/``, so any
directory layout works. Everything here is importable; the CLI is ``python -m
experiments.reproduce TABLE --analyse-only --root DIR``.

Statistics (all hand-written with numpy):

- ``wilson(k, n)``: 95% Wilson score interval of a win rate k/n.
- ``fisher_p(k1, n1, k2, n2)``: two-sided Fisher exact test of two win rates (ours vs the paper's;
  both are samples of 20 trials, so a paper value outside our interval is a hint, not a verdict).
- ``iqm(x)``: interquartile mean (mean of the middle 50%).
- ``stratified_bootstrap(groups, stat)``: percentile CI of a statistic of the pooled trials, with
  trials resampled with replacement within each setting (stratum).
- ``prob_improvement(x_groups, y_groups)``: P(X > Y), the probability that a trial of agent X
  beats a trial of agent Y on the same setting (Mann-Whitney, ties count 1/2), averaged over
  settings, with a stratified bootstrap CI.
"""

from __future__ import annotations

import csv
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from experiments.paper import AGENTS, CASE_NAMES, CONF_DIR, METRICS, OOD_LABELS, TABLES, CFD_TABLES, load_paper

Z95 = 1.959963984540054
RETURN_THRESHOLD = 105.0  # Task 1, default reward: "reached the maximum return" (won returns ~109)


# ============================================================================ statistics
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


# ============================================================================ runs
_SIGNATURES: dict | None = None
_SETTING_KEYS = ("hidden_sizes", "batch_size", "buffer_capacity", "warmup_episodes", "c1", "c2", "dense_reward",
                 "density_ratio", "substeps", "action_noise", "target")


def _settings_of_cfg(cfg) -> dict:
    """The settings a trainer records (aerorl.trainer.key_settings), without the device."""
    from aerorl.trainer import key_settings

    return key_settings(cfg)


def preset_signatures() -> dict:
    """{preset: (env name, settings)} of every preset of conf/experiment/, composed with Hydra."""
    global _SIGNATURES
    if _SIGNATURES is None:
        from hydra import compose, initialize_config_dir
        from hydra.core.global_hydra import GlobalHydra

        if GlobalHydra.instance().is_initialized():
            GlobalHydra.instance().clear()
        sigs = {}
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            for p in sorted(f.stem for f in (CONF_DIR / "experiment").glob("*.yaml")):
                cfg = compose("config", overrides=[f"+experiment={p}"])
                if cfg.env.get("physics_model", "low_order") == "cfd":
                    continue  # CFD runs are told apart by their env (identify_preset)
                sigs[p] = (str(cfg.env.name), _settings_of_cfg(cfg))
        _SIGNATURES = sigs
    return _SIGNATURES


def _same(a, b) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def identify_preset(res: dict, path: Path | str | None = None) -> str:
    """The preset whose settings a results.json records; CFD runs: 'cfd' / 'bvar_cfd';
    'custom(key=value,...)' (its differences from the baseline) when no preset matches.

    A directory of the run's path named after a preset (the study layout ROOT/PRESET/AGENT/...)
    is taken when the settings match that preset up to warmup_episodes (shortened with the
    episodes of tiny runs)."""
    env = str(res.get("env", "low_order"))
    if env.startswith("cfd"):
        return "bvar_cfd" if (env == "cfd_variable" or res.get("settings", {}).get("target") == "variable") else "cfd"
    settings = res.get("settings", {})
    sigs = preset_signatures()

    def match(p, skip=()):
        penv, s = sigs[p]
        return all(_same(settings.get(k), s[k]) for k in _SETTING_KEYS if k in settings and k not in skip) and \
            (penv == env or "target" in settings)

    for p in sigs:
        if match(p):
            return p
    if path is not None:
        for part in reversed(Path(path).parts):
            if part in sigs and match(part, skip=("warmup_episodes",)):
                return part
    base = sigs["baseline"][1]
    diff = [f"{k}={settings[k]}" for k in _SETTING_KEYS if k in settings and not _same(settings[k], base[k])]
    return f"custom({','.join(diff) or env})"


@dataclass
class Trial:
    """One trained policy (one seed of a setting and agent)."""
    preset: str
    agent: str
    seed: int
    won: bool
    test_return: float
    tests: dict
    steps: int
    episodes: int
    wall_time: float
    dir: Path
    res: dict = field(repr=False)
    _history: np.ndarray | None = field(default=None, repr=False)
    _traj: dict | None = field(default=None, repr=False)

    @property
    def history(self) -> np.ndarray:
        """eval.csv as an array: episode, steps, train_return, train_length, eval_return, eval_won."""
        if self._history is None:
            p = self.dir / "eval.csv"
            h = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2) if p.exists() else np.zeros((0, 6))
            self._history = h.reshape(-1, 6) if h.size else np.zeros((0, 6))
        return self._history

    def trajectories(self) -> dict:
        """test_trajectory.csv: {set: [ {target_x, target_y, xy (n,2), beta (n,), action (n-1,)} per target ]}."""
        if self._traj is None:
            out: dict = {}
            p = self.dir / "test_trajectory.csv"
            if p.exists():
                with open(p) as f:
                    rd = csv.reader(f)
                    next(rd)
                    for row in rd:
                        s, j = row[0], int(row[1])
                        eps = out.setdefault(s, [])
                        while len(eps) <= j:
                            eps.append({"rows": []})
                        eps[j]["rows"].append([float(v) for v in row[2:]])
                for eps in out.values():
                    for e in eps:
                        a = np.array(e.pop("rows")).reshape(-1, 9)  # tx, ty, step, x, y, u, v, beta, action
                        e["target"] = a[0, :2] if len(a) else np.full(2, np.nan)
                        e["xy"], e["beta"] = a[:, 3:5], a[:, 7]
                        e["action"] = a[:-1, 8]
            self._traj = out
        return self._traj

    def point_wins(self, test_set: str) -> np.ndarray | None:
        """Per target of a test set: reached or not (from results.json if recorded, else from the
        final state of each test trajectory: rho / rho0 <= won_tolerance)."""
        t = self.tests.get(test_set)
        if t is None:
            return None
        for key in ("won_each", "wins", "won_per_target"):
            if isinstance(t.get(key), list):
                return np.asarray(t[key], dtype=bool)
        eps = self.trajectories().get(test_set)
        if not eps:
            return None
        cfg = self.config()
        task = cfg.get("env", {}).get("task", {})
        chord = float(task.get("chord", 0.01))
        tol = float(task.get("won_tolerance", 0.01))
        variable = task.get("target", self.res.get("settings", {}).get("target")) == "variable"
        wins = []
        for e in eps:
            xy, b = e["xy"][-1], e["target"]
            rho0 = float(task.get("ring_r_max", 2.1)) * chord if variable else math.hypot(*b)
            wins.append(math.hypot(xy[0] - b[0], xy[1] - b[1]) / rho0 <= tol)
        return np.asarray(wins, dtype=bool)

    def config(self) -> dict:
        for d in (self.dir, self.dir.parent):
            p = d / "config.yaml"
            if p.exists():
                from omegaconf import OmegaConf

                return OmegaConf.to_container(OmegaConf.load(p), resolve=False)
        return {}


def find_results(*roots) -> list[Path]:
    """Every results.json under the roots (recursively), sorted."""
    paths = []
    for r in roots:
        r = Path(r)
        if r.is_file() and r.name == "results.json":
            paths.append(r)
        elif r.is_dir():
            paths.extend(p for p in r.rglob("results.json") if ".submitit" not in p.parts)
    return sorted(set(paths))


def collect(*roots) -> list[Trial]:
    """The trials under the roots, one per (preset, agent, seed) (duplicates: the first kept, warned)."""
    trials, seen = [], {}
    for p in find_results(*roots):
        try:
            res = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as err:
            warnings.warn(f"skipping {p}: {err}")
            continue
        t = Trial(preset=identify_preset(res, p.parent), agent=str(res["agent"]), seed=int(res.get("member_seed", res.get("seed", 0))),
                  won=bool(res["won"]), test_return=float(res["test_return"]), tests=res.get("tests", {}),
                  steps=int(res.get("steps", 0)), episodes=int(res.get("episodes", 0)),
                  wall_time=float(res.get("wall_time", float("nan"))), dir=p.parent, res=res)
        key = (t.preset, t.agent, t.seed)
        if key in seen:
            warnings.warn(f"duplicate trial {key}: {p.parent} (keeping {seen[key]})")
            continue
        seen[key] = p.parent
        trials.append(t)
    return trials


def group(trials, preset=None, agent=None) -> list[Trial]:
    return sorted((t for t in trials if (preset is None or t.preset == preset) and (agent is None or t.agent == agent)),
                  key=lambda t: t.seed)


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


def steps_to(t: Trial, criterion: str = "won", threshold: float = RETURN_THRESHOLD) -> float:
    """Control steps (training samples) at the end of the first episode whose evaluation reached
    every evaluation target (criterion 'won') or a return >= threshold ('return'); nan if never."""
    h = t.history
    if not len(h):
        return float("nan")
    hit = h[:, 5] >= 1.0 if criterion == "won" else h[:, 4] >= threshold
    i = np.flatnonzero(hit)
    return float(h[i[0], 1]) if len(i) else float("nan")


def _fmt_steps(v: np.ndarray) -> str:
    v = v[np.isfinite(v)]
    if not len(v):
        return "-"
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return f"{med / 1000:.1f}k [{q1 / 1000:.1f}k, {q3 / 1000:.1f}k]"


def table_rows(trials, table: str, presets=None, paper=None) -> list[dict]:
    """One row per preset x agent x metric of a table: our won/n with its Wilson interval beside
    the paper's won/20, the flag (paper's rate outside our interval), Fisher's p, test returns,
    and sample efficiency."""
    paper = load_paper() if paper is None else paper
    if presets is None:
        presets = TABLES[table] + CFD_TABLES.get(table, [])
    rows = []
    for preset in presets:
        for agent in AGENTS:
            ts = group(trials, preset, agent)
            for metric in METRICS[table]:
                vals = [v for v in (trial_metric(t, metric) for t in ts) if v is not None]
                n, k = len(vals), int(sum(vals))
                lo, hi = wilson(k, n) if n else (float("nan"), float("nan"))
                pk, pn = paper.get((table, preset, agent, metric), (None, None))
                row = {"table": table, "preset": preset, "case": CASE_NAMES.get(preset, preset), "agent": agent,
                       "metric": metric, "n": n, "won": k if n else None, "rate": k / n if n else None,
                       "ci_lo": lo if n else None, "ci_hi": hi if n else None,
                       "paper_won": pk, "paper_of": pn}
                if n and pk is not None:
                    prate = pk / pn
                    row["flag"] = bool(prate < lo - 1e-12 or prate > hi + 1e-12)
                    row["fisher_p"] = fisher_p(k, n, pk, pn)
                else:
                    row["flag"], row["fisher_p"] = None, None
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
    for i, x in enumerate(AGENTS):
        for y in AGENTS:
            if x != y and x in per_agent and y in per_agent:
                pairs[f"P({x} > {y})"] = prob_improvement(raw[x], raw[y], n_boot, seed)
    return {"agents": per_agent, "prob_improvement": pairs, "settings": presets, "left_out": left_out}


# ============================================================================ outputs
CSV_FIELDS = ["table", "preset", "case", "agent", "metric", "n", "won", "rate", "ci_lo", "ci_hi", "paper_won",
              "paper_of", "flag", "fisher_p", "return_mean", "return_iqm", "steps_to_won", "reached_won",
              "steps_to_105", "reached_105", "kept"]


def write_csv(rows, path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else (f"{r[k]:.4f}" if isinstance(r[k], float) else r[k]))
                        for k in CSV_FIELDS})


def _rel(p) -> str:
    """A path relative to the repository root where it lies inside it."""
    from experiments.paper import ROOT

    p = Path(p).resolve()
    try:
        return str(p.relative_to(ROOT))
    except ValueError:
        return str(p)


def _num(v, fmt="{:.2f}") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _settings_sentence(rel: dict) -> str:
    """Which settings the statistics cover (older analyses did not record it: empty)."""
    if "settings" not in rel:
        return ""
    names = lambda ps: ", ".join(CASE_NAMES.get(p, p) for p in ps)  # noqa: E731
    out = f" Settings: {names(rel['settings'])}" if rel["settings"] else " No setting has every agent's trials"
    if rel.get("left_out"):
        out += f"; left out, not run for every agent: {names(rel['left_out'])}"
    return out + "."


def _reliability_lines(rel: dict, heading: str) -> list:
    lines = ["", heading, "",
             "Win rate over every trial; test return min-max normalised per setting over all agents' trials, "
             "then mean and IQM; trials resampled within each setting (2000 replicates)."
             + _settings_sentence(rel), "",
             "| agent | settings | trials | win rate | normalised return: mean | IQM |", "|---|---|---|---|---|---|"]
    for a, st in rel["agents"].items():
        f3 = lambda v: f"{v[0]:.3f} [{v[1]:.3f}, {v[2]:.3f}]"  # noqa: E731
        lines.append(f"| {a} | {st['settings']} | {st['trials']} | {f3(st['win_rate'])} | "
                     f"{f3(st['norm_return_mean'])} | {f3(st['norm_return_iqm'])} |")
    if rel["prob_improvement"]:
        lines += ["", "Probability that a trial of one agent has a higher test return than one of another on the "
                  "same setting, averaged over settings:", "", "| comparison | P | 95% CI |", "|---|---|---|"]
        for k, v in rel["prob_improvement"].items():
            lines.append(f"| {k} | {v[0]:.3f} | [{v[1]:.3f}, {v[2]:.3f}] |")
    return lines


def markdown(rows, table: str, rel: dict | None = None, roots=(), figures=(), earlier: dict | None = None,
             drawn: bool = False) -> str:
    """A table in Markdown: ours beside the paper's, then the aggregate reliability statistics.
    drawn: the figures were drawn by this analysis, from the trials under the roots (so without the
    kept rows' trials, which the caption then says)."""
    multi = len(METRICS[table]) > 1
    lines = [f"# {table}: ours vs Berger et al. (2024)", ""]
    if roots:
        lines += ["Runs: " + ", ".join(f"`{_rel(r)}`" for r in roots), ""]
    lines += ["Won/n of our trials with its 95% Wilson interval, beside the paper's won/20. **!** marks a "
              "paper value outside our interval (Fisher's exact p compares the two samples: our n trials and the paper's 20). "
              "Test return: mean and IQM over trials. Steps to won: control steps (samples) at the first "
              "evaluation that reached every target, median [IQR] over trials that got there (k/n). Steps to 105: "
              "the same for an evaluation return >= 105 (default reward, Task 1 only).", ""]
    head = ["case", "agent"] + (["metric"] if multi else []) + ["ours", "95% CI", "paper", "!", "Fisher p",
                                                                   "test return mean / IQM", "steps to won (k/n)",
                                                                   "steps to 105 (k/n)"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        ours = f"{r['won']}/{r['n']}" if r["n"] else "not run"
        ci = f"[{r['ci_lo']:.3f}, {r['ci_hi']:.3f}]" if r["n"] else "-"
        pap = f"{r['paper_won']}/{r['paper_of']}" if r["paper_won"] is not None else "-"
        if r.get("kept"):
            ours += " †"
        cells = [r["case"], r["agent"]] + ([r["metric"]] if multi else []) + [
            ours, ci, pap, "**!**" if r["flag"] else "", _num(r["fisher_p"], "{:.3f}"),
            f"{_num(r['return_mean'])} / {_num(r['return_iqm'])}" if r["n"] else "-",
            f"{r['steps_to_won']} ({r['reached_won']}/{r['n']})" if r["n"] else "-",
            f"{r['steps_to_105']} ({r['reached_105']}/{r['n']})" if r["reached_105"] is not None else "-"]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    ran = [r for r in rows if r["n"]]
    if ran:
        lines += ["", f"Rows run: {len(ran)} of {len(rows)}; flagged: {sum(bool(r['flag']) for r in ran)}."]
    kept = [r for r in rows if r.get("kept")]
    if kept:
        lines += ["", f"† {len(kept)} rows are kept from an earlier analysis of runs that are no longer under the "
                      "roots (not archived): the first reliability statistics below do not include them, the "
                      "earlier analysis's (last section) do."]
    if rel and rel["agents"]:
        lines += _reliability_lines(rel, "## Reliability over the settings run (stratified bootstrap, 95% CI)")
    if earlier and earlier.get("agents"):
        lines += _reliability_lines(earlier, "## Reliability of the earlier analysis, with the † rows' trials")
    if figures:
        lines += ["", "## Figures", ""]
        if drawn and kept:
            lines += ["Drawn from the trials under the roots: the † rows are in the won/n heat map, which "
                      "reads the rows, and in no other figure (their trials are gone).", ""]
        lines += [f"- [{Path(f).name}]({Path(f).name if Path(f).parent.name != 'figures' else 'figures/' + Path(f).name})"
                  for f in figures]
    return "\n".join(lines) + "\n"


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
            rows[i] = {**o, "kept": True}
            kept += 1
    return (prev.get("earlier_reliability") or prev.get("reliability")) if kept else None


def analyse(table: str, roots, out_dir, presets=None, figures: bool = True, n_boot: int = 2000,
            keep: bool = False) -> dict:
    """Table `table` from the runs under `roots`: writes out_dir/TABLE.md, TABLE.csv, TABLE.json
    (rows and reliability statistics) and the figures under out_dir/figures/. Returns the rows.
    keep: cells without runs keep their row of the TABLE.json already in out_dir (keep_earlier_rows).
    figures=False keeps the figures of the last analysis that drew them, listed (and captioned) as then."""
    roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    trials = collect(*roots)
    rows = table_rows(trials, table, presets)
    prev_json = out_dir / f"{table}.json"  # the last analysis: its rows (keep) and its figure list
    prev = json.loads(prev_json.read_text()) if prev_json.exists() else {}
    earlier = keep_earlier_rows(rows, prev) if keep else None
    rows_presets = list(dict.fromkeys(r["preset"] for r in rows))
    rel = reliability(trials, rows_presets, n_boot=n_boot)
    if figures:
        from experiments import figures as F

        figs = F.table_figures(trials, table, rows, rows_presets, out_dir / "figures")
        drawn = True
    else:  # the figures already drawn stay, listed as they were drawn (else as found)
        listed = [out_dir / "figures" / n for n in prev.get("figures", [])]
        figs = [str(p) for p in listed if p.exists()] or sorted(str(p) for p in (out_dir / "figures").glob(f"{table}_*.png"))
        drawn = bool(prev.get("figures_drawn")) and bool(listed)
    write_csv(rows, out_dir / f"{table}.csv")
    (out_dir / f"{table}.md").write_text(markdown(rows, table, rel, roots, figs, earlier, drawn=drawn))
    out = {"rows": rows, "reliability": rel, **({"earlier_reliability": earlier} if earlier else {}),
           "figures": [Path(f).name for f in figs], "figures_drawn": drawn}
    (out_dir / f"{table}.json").write_text(json.dumps(out, indent=1, default=str))
    return {"rows": rows, "reliability": rel, "figures": figs, "trials": len(trials)}


def analyse_summary(roots, out_dir, tables=("table2", "table3", "table4"), n_boot: int = 2000,
                    table_rows_by_name: dict | None = None) -> dict:
    """Every setting of Tables 2-4 together (paper Figure 15): out_dir/summary.md, summary.csv and
    figures/summary_wins (heat map of won/20 per setting and agent, ours beside the paper's).
    table_rows_by_name: the rows of each table as ``analyse`` returned them (with the rows it kept,
    marked †); without it the rows are computed from the trials under the roots. The heat map reads
    only the rows, so it is drawn in either case; the reliability statistics need every trial and
    cover the settings with trials."""
    roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
    out_dir = Path(out_dir)
    trials = collect(*roots)
    rows, seen = [], set()
    for t in tables:
        given = (table_rows_by_name or {}).get(t)
        for r in (given if given is not None else table_rows(trials, t)):
            if (r["preset"], r["agent"], r["metric"]) not in seen:
                seen.add((r["preset"], r["agent"], r["metric"]))
                rows.append(r)
    presets = list(dict.fromkeys(r["preset"] for r in rows))
    rel = reliability(trials, presets, n_boot=n_boot)
    from experiments import figures as F

    fig = F.wins_heatmap(rows, out_dir / "figures" / "summary_wins", metric="won")
    write_csv(rows, out_dir / "summary.csv")
    md = markdown(rows, "table2", rel, roots, [fig] if fig else [])
    md = md.replace("# table2: ours vs", "# Every setting of Tables 2-4 (Figure 15): ours vs", 1)
    (out_dir / "summary.md").write_text(md)
    return {"rows": rows, "reliability": rel}
