"""The study's figures (matplotlib; each saved as PNG and PDF).

- ``learning_curves``: ensemble mean and std of the evaluation return of the winning trials
  against control steps, one panel per setting (paper Figures 11-13, 18).
- ``history``: the evaluation return of one trial after each episode, coloured by episode (Fig. 8a).
- ``policies``: test trajectories, actions and pitch angles of a setting's policies (Figs. 10, 14a-b).
- ``action_pdfs``: density of the actions along the test trajectories per agent (Fig. 14c).
- ``beside``: two rows' test trajectories, actions and action PDFs over each other, per agent
  (Fig. 14 for the CFD row and the Baseline).
- ``vorticity``: vorticity snapshots of one CFD test episode (Fig. A1).
- ``task_comparison``: the policies of Task 1 and Task 2 flown to Task 1's target (Fig. 19).
- ``wins_heatmap``: won/20 per setting and agent, ours beside the paper's (Fig. 15).
- ``targets``: the Task 2 domain, evaluation, random and out-of-domain B positions, coloured by the
  fraction of policies that reached each (Figs. 16-17, Table B1).
- ``sample_efficiency``: control steps to the first winning evaluation per setting and agent.
- ``forest``: per-cell log odds ratios of ours against the paper's, with the pooled one.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from experiments.runs import EPISODE, EVAL_RETURN, STEPS, Trial, group, steps_to
from experiments.paper import AGENTS, CASE_NAMES


def case_label(preset: str) -> str:
    """The paper's name of a preset, for a plot: 'NN^{2x8}' -> 'NN$^{2x8}$' (matplotlib mathtext)."""
    name = CASE_NAMES.get(preset, preset)
    return re.sub(r"\^\{([^}]*)\}|\^(\S+)", lambda m: "$^{" + (m[1] or m[2]) + "}$", name)


COLORS = {"ddpg": "tab:blue", "td3": "tab:orange", "sac": "tab:green"}
CHORD = 0.01


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


PDF = False  # also write each figure as PDF beside its PNG (python -m experiments.reproduce ... --pdf)


def _save(fig, stem: Path) -> Path:
    """``stem``.png (and ``stem``.pdf when PDF is set: the committed results keep the PNGs only)."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(stem.with_suffix(".png"), dpi=120, bbox_inches="tight")
    if PDF:
        fig.savefig(stem.with_suffix(".pdf"), bbox_inches="tight", metadata={"CreationDate": None})  # reproducible bytes
    _plt().close(fig)
    return stem.with_suffix(".png")


def _grid(n: int):
    cols = min(3, n)
    return (n + cols - 1) // cols, cols


def _panels(n: int, height: float):
    """A figure of n panels, three a row, those past n switched off: (plt, fig, the n axes)."""
    plt = _plt()
    r, c = _grid(n)
    fig, axes = plt.subplots(r, c, figsize=(4.2 * c, height * r), squeeze=False)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    return plt, fig, list(axes.flat)[:n]


def ensemble_curve(trials: list[Trial], points: int = 200):
    """(grid, mean, std, count) of the eval-return curves of the trials, each interpolated onto a
    common grid of control steps from 0 to the shortest trial's last step (no extrapolation)."""
    hs = [t.history for t in trials if len(t.history) > 1]
    if not hs:
        return None
    end = min(h[-1, STEPS] for h in hs)
    grid = np.linspace(0.0, end, points)
    ys = np.array([np.interp(grid, h[:, STEPS], h[:, EVAL_RETURN]) for h in hs])
    return grid, ys.mean(0), ys.std(0), len(hs)


def learning_curves(trials, presets, stem, winners_only: bool = True) -> Path | None:
    presets = [p for p in presets if group(trials, p)]
    if not presets:
        return None
    plt, fig, axes = _panels(len(presets), 3.2)
    for ax, p in zip(axes, presets):
        for a in AGENTS:
            ts = [t for t in group(trials, p, a) if t.won or not winners_only]
            cur = ensemble_curve(ts)
            if cur is None:
                continue
            x, m, s, n = cur
            ax.plot(x / 1000, m, color=COLORS[a], label=f"{a} ({n})")
            ax.fill_between(x / 1000, m - s, m + s, color=COLORS[a], alpha=0.2)
        ax.set_title(case_label(p))
        ax.set_xlabel("control steps [k]")
        ax.set_ylabel("evaluation return")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle("Evaluation return of the winning trials: ensemble mean and std" if winners_only
                 else "Evaluation return: ensemble mean and std")
    fig.tight_layout()
    return _save(fig, stem)


def history(trial: Trial, stem) -> Path | None:
    h = trial.history
    if not len(h):
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(h[:, EPISODE], h[:, EVAL_RETURN], color="0.7", lw=0.6, zorder=1)
    sc = ax.scatter(h[:, EPISODE], h[:, EVAL_RETURN], c=h[:, EPISODE], s=5, cmap="viridis", zorder=2)
    fig.colorbar(sc, ax=ax, label="episode")
    ax.set_xlabel("episode")
    ax.set_ylabel("evaluation return")
    ax.set_title(f"{case_label(trial.preset)}, {trial.agent} seed {trial.seed}: "
                 f"{'WON' if trial.won else 'LOST'} (test return {trial.test_return:.2f})")
    fig.tight_layout()
    return _save(fig, stem)


def _primary(t: Trial) -> str:
    return t.res.get("test_set", next(iter(t.tests), "fixed"))


def _won_on(t: Trial, test_set: str, target: int | None = None) -> bool:
    """Whether the trial reached one target of a test set, or (target None) all of them: on its
    primary test set with no target named, its verdict."""
    if test_set == _primary(t) and (target is None or len(t.tests.get(test_set, {}).get("won_each", [])) <= 1):
        return bool(t.won)
    w = t.point_wins(test_set)
    return w is not None and len(w) > 0 and bool(w.all() if target is None else w[target])


def _episodes(trials, test_set: str | None = None, target: int = 0) -> list:
    """(trial, won there, test episode) on one target of a test set (default: each trial's primary)."""
    eps = []
    for t in trials:
        s = test_set or _primary(t)
        e = t.trajectories().get(s)
        if e and target < len(e):
            eps.append((t, _won_on(t, s, target), e[target]))
    return eps


def _draw_episodes(eps, ax_xy, ax_action, ax_beta=None, color=None, label=None, decorate: bool = True) -> None:
    """Trajectories (dashed: lost), actions and (optionally) pitch angles of test episodes; each in
    a colour of its own, or all in ``color`` (``label`` names them in a legend). ``decorate``: A, B,
    the axes' labels and titles (once per axes: it inverts the x axis)."""
    for i, (_, won, e) in enumerate(eps):
        style = dict(lw=0.9, alpha=0.8) if won else dict(lw=0.8, ls="--", color="0.6")
        if color is not None:
            style = {**style, "color": color, "alpha": 0.8 if won else 0.5}
        if label is not None and i == 0:
            style["label"] = label
        ln, = ax_xy.plot(e["xy"][:, 0] / CHORD, e["xy"][:, 1] / CHORD, **style)
        col, ls = ln.get_color(), style.get("ls", "-")
        ax_action.plot(np.arange(len(e["action"])), e["action"], color=col, lw=0.7, alpha=style.get("alpha", 0.8), ls=ls)
        if ax_beta is not None:
            ax_beta.plot(np.arange(len(e["beta"])), np.degrees(e["beta"]), color=col, lw=0.8, alpha=0.8, ls=ls)
    if not decorate:
        return
    b = eps[0][2]["target"]
    ax_xy.plot([0], [0], "ko")
    ax_xy.plot([b[0] / CHORD], [b[1] / CHORD], "r*", ms=12)
    ax_xy.invert_xaxis()
    ax_xy.set(xlabel="x / c", ylabel="y / c", title="trajectories (dashed: lost)")
    ax_action.set(xlabel="control step", ylabel="normalised pitch rate", ylim=(-1.05, 1.05), title="actions")
    if ax_beta is not None:
        ax_beta.set(xlabel="control step", ylabel="beta [deg]", title="pitch angle")


def policies(trials, stem, test_set: str | None = None, target: int = 0) -> Path | None:
    """Trajectories, actions and pitch angles of the trials on one target of a test set."""
    eps = _episodes(trials, test_set, target)
    if not eps:
        return None
    plt = _plt()
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.6))
    _draw_episodes(eps, *ax)
    rets = [t.test_return for t, _, _ in eps]
    t0 = eps[0][0]
    fig.suptitle(f"{case_label(t0.preset)}, {t0.agent}: {sum(t.won for t, _, _ in eps)}/{len(eps)} won; "
                 f"test returns in [{min(rets):.2f}; {max(rets):.2f}]")
    fig.tight_layout()
    return _save(fig, stem)


def action_densities(trials, test_set: str | None = None, winners_only: bool = True, bins: int = 41) -> dict:
    """Per agent: (bin centres, the density of the normalised actions along the test trajectories of
    a test set (default: each trial's primary) averaged over its trials that won every target of
    it (or all its trials), how many). Agents without such a trial are left out."""
    edges = np.linspace(-1, 1, bins + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    out = {}
    for a in AGENTS:
        dens = []
        for t in [t for t in trials if t.agent == a]:
            s = test_set or _primary(t)
            if winners_only and not _won_on(t, s):
                continue
            acts = np.concatenate([e["action"] for e in t.trajectories().get(s, [])] or [np.zeros(0)])
            if len(acts):
                dens.append(np.histogram(np.clip(acts, -1, 1), edges, density=True)[0])
        if dens:
            out[a] = (mid, np.mean(dens, 0), len(dens))
    return out


def _draw_pdfs(ax, trials, test_set: str | None = None, winners_only: bool = True, bins: int = 41) -> None:
    for a, (mid, dens, n) in action_densities(trials, test_set, winners_only, bins).items():
        ax.plot(mid, dens, color=COLORS[a], label=f"{a} ({n})")
    ax.set(xlabel="normalised action", ylabel="PDF")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def action_pdfs(trials, presets, stem, winners_only: bool = True, bins: int = 41) -> Path | None:
    """Per setting: the density of the actions along the test trajectories (first test set),
    averaged over each agent's (winning) trials."""
    presets = [p for p in presets if group(trials, p)]
    if not presets:
        return None
    plt, fig, axes = _panels(len(presets), 3.0)
    for ax, p in zip(axes, presets):
        _draw_pdfs(ax, group(trials, p), winners_only=winners_only, bins=bins)
        ax.set_title(case_label(p))
    fig.tight_layout()
    return _save(fig, stem)


def task_comparison(trials, presets, stem, agent: str = "sac", test_set: str = "fixed") -> Path | None:
    """The paper's Figure 19: the policies of several settings flown to the same target (Task 1's B,
    test set ``fixed``, which a Task 2 run tests when its ``env.test_sets`` names it). One row per
    setting: ``agent``'s trajectories and actions, and every agent's action PDF (winners only)."""
    rows = [(p, group(trials, p)) for p in presets]
    rows = [(p, ts) for p, ts in rows if any(test_set in t.trajectories() for t in ts)]
    if not rows:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(rows), 3, figsize=(14, 3.4 * len(rows)), squeeze=False)
    for ax, (p, ts) in zip(axes, rows):
        eps = _episodes([t for t in ts if t.agent == agent], test_set)
        if eps:
            _draw_episodes(eps, ax[0], ax[1])
            ax[0].set_title(f"{case_label(p)}, {agent}: {sum(w for _, w, _ in eps)}/{len(eps)} reached B")
        _draw_pdfs(ax[2], ts, test_set)
        ax[2].set_title(f"{case_label(p)}: action PDFs (winners)")
    fig.tight_layout()
    return _save(fig, stem)


def beside(groups: dict, stem, test_set: str = "fixed", bins: int = 41) -> Path | None:
    """The paper's Figure 14 for two (or more) rows of trials drawn over each other, one line per
    agent: the test trajectories on one test set (dashed: lost), the actions along them, and the
    action PDFs over each row's winning trials. ``groups``: {label: trials}; the first row in the
    agent's colour, the others in greys (their PDFs dashed)."""
    rows = [a for a in AGENTS if any(_episodes([t for t in ts if t.agent == a], test_set) for ts in groups.values())]
    if not rows:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(rows), 3, figsize=(14, 3.4 * len(rows)), squeeze=False)
    greys = ("0.45", "0.7", "0.85")
    for ax, a in zip(axes, rows):
        counts = []
        for j, (label, ts) in reversed(list(enumerate(groups.items()))):  # the first row drawn last, on top
            eps = _episodes([t for t in ts if t.agent == a], test_set)
            if not eps:
                continue
            col = COLORS[a] if j == 0 else greys[(j - 1) % len(greys)]
            won = sum(w for _, w, _ in eps)
            _draw_episodes(eps, ax[0], ax[1], color=col, label=f"{label} ({won}/{len(eps)} won)", decorate=False)
            for b, (mid, dens, n) in action_densities(ts, test_set, True, bins).items():
                if b == a:
                    ax[2].plot(mid, dens, color=col, ls="-" if j == 0 else "--", label=f"{label} ({n})")
            counts.insert(0, f"{label} {won}/{len(eps)}")
            tgt = eps[0][2]["target"]
        ax[0].plot([0], [0], "ko")
        ax[0].plot([tgt[0] / CHORD], [tgt[1] / CHORD], "r*", ms=12)
        ax[0].invert_xaxis()
        ax[0].set(xlabel="x / c", ylabel="y / c", title=f"{a}: test trajectories (dashed: lost)")
        ax[0].legend(fontsize=7)
        ax[1].set(xlabel="control step", ylabel="normalised pitch rate", ylim=(-1.05, 1.05), title=f"{a}: actions")
        ax[2].set(xlabel="normalised action", ylabel="PDF", title=f"{a}: action PDFs (winners); " + ", ".join(counts))
        if ax[2].get_legend_handles_labels()[0]:
            ax[2].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, stem)


def vorticity(snap: dict, stem, window=(-2.6, 1.6, -0.9, 0.9), vmax: float = 10.0) -> Path | None:
    """The paper's Figure A1: the vorticity omega c / U0 around the plate at the instants of ``snap``
    (experiments.cfd_fields.replay_fields), in the inertial frame, every grid level drawn (the
    coarsest first), the plate as a black line, the episode's path dashed, A and B marked.
    ``window``: (x0, x1, y0, y1) in chords; colours clipped at +-vmax (blue: counter-clockwise)."""
    shots = snap.get("snapshots", [])
    if not shots:
        return None
    plt = _plt()
    c, u0 = snap["chord"], snap["speed0"]
    r, cols = (len(shots) + 1) // 2, min(2, len(shots))
    fig, axes = plt.subplots(r, cols, figsize=(6.2 * cols, 3.0 * r), squeeze=False)
    for ax in list(axes.flat)[len(shots):]:
        ax.axis("off")
    path = np.asarray(snap["path"])
    im = None
    for ax, s in zip(axes.flat, shots):
        th = s["beta"] - snap["plate_angle"]
        cs, sn = np.cos(th), np.sin(th)
        for k in reversed(range(len(snap["x"]))):
            xg, yg = np.meshgrid(np.asarray(snap["x"][k]), np.asarray(snap["y"][k]), indexing="ij")
            X = (s["xy"][0] + cs * xg - sn * yg) / c
            Y = (s["xy"][1] + sn * xg + cs * yg) / c
            im = ax.pcolormesh(X, Y, np.asarray(s["omega"][k]) * c / u0, cmap="RdBu", vmin=-vmax, vmax=vmax,
                               shading="gouraud", rasterized=True)
        e1 = 0.5 * c * np.array([np.cos(s["beta"]), np.sin(s["beta"])])
        ends = np.array([s["xy"] - e1, s["xy"] + e1]) / c
        ax.plot(ends[:, 0], ends[:, 1], "k-", lw=2.2)
        ax.plot(path[:, 0] / c, path[:, 1] / c, "k--", lw=0.6, alpha=0.6)
        ax.plot([0], [0], "ko", ms=4)
        ax.plot([snap["target"][0] / c], [snap["target"][1] / c], "k*", ms=8)
        ax.set_xlim(window[1], window[0])  # inverted, as the trajectories: the plate flies to -x
        ax.set_ylim(window[2], window[3])
        ax.set_aspect("equal")
        ax.set(xlabel="x / c", ylabel="y / c", title=f"t = {s['time']:.5f} s (control step {s['step']})")
    fig.colorbar(im, ax=list(axes.flat), label="vorticity  omega c / U0", shrink=0.8)
    fig.suptitle(snap.get("title", ""), fontsize=9)
    return _save(fig, stem)


def wins_grid(rows, metric: str | None = None):
    """The cells of ``wins_heatmap``: one line per (setting, metric) of ``rows`` (one metric when
    ``metric`` is given) and one column per agent. Returns (labels, ours, paper, text of ours, text
    of the paper's), the fractions NaN where there is no value; None if no row is left."""
    rows = [r for r in rows if metric is None or r["metric"] == metric]
    lines = list(dict.fromkeys((r["preset"], r["metric"]) for r in rows))
    if not lines:
        return None
    multi = len({m for _, m in lines}) > 1
    ours = np.full((len(lines), len(AGENTS)), np.nan)
    paper = np.full_like(ours, np.nan)
    txt_o = [["" for _ in AGENTS] for _ in lines]
    txt_p = [["" for _ in AGENTS] for _ in lines]
    for r in rows:
        i, j = lines.index((r["preset"], r["metric"])), AGENTS.index(r["agent"])
        if r["n"]:
            ours[i, j] = r["won"] / r["n"]
            txt_o[i][j] = f"{r['won']}/{r['n']}" + ("!" if r["flag"] else "") + (" †" if r.get("kept") else "")
        if r["paper_won"] is not None:
            paper[i, j] = r["paper_won"] / r["paper_of"]
            txt_p[i][j] = f"{r['paper_won']}/{r['paper_of']}"
    labels = [case_label(p) + (" " + re.sub(r"^won_(ood_)?", "", m) if multi else "") + _physics_label(rows, p, m)
              for p, m in lines]
    return labels, ours, paper, txt_o, txt_p


def _physics_label(rows, preset: str, metric: str) -> str:
    """`` (solver 2, grid c50)``: the solvers and grids of a CFD line's trials (tables.physics_of,
    counts left out); empty for a low-order line."""
    found = [r["cfd_physics"] for r in rows if r["preset"] == preset and r["metric"] == metric
             and r.get("cfd_physics") not in (None, "-")]
    kinds = dict.fromkeys(part.rsplit(": ", 1)[0] if part.rsplit(": ", 1)[-1].isdigit() else part
                          for f in found for part in f.split("; "))
    return f" ({' / '.join(kinds)})" if kinds else ""


def wins_heatmap(rows, stem, metric: str | None = None) -> Path | None:
    """Won out of n per setting and agent: ours (left) and the paper's (right), as fractions. A
    table with several metrics (Table 5: evaluation and random points; Table B1: six ood targets)
    gets one line per (setting, metric) unless ``metric`` picks one (``wins_grid``). ``!``: the
    row's flag (two-sided Fisher exact test against the paper, p < 0.05); ``†``: a row kept from an
    earlier analysis."""
    grid = wins_grid(rows, metric)
    if grid is None:
        return None
    labels, ours, paper, txt_o, txt_p = grid
    wide = max(len(s) for s in labels) > 14
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8 + 0.6 * wide, 0.4 * len(labels) + 1.6), sharey=True)
    for ax, data, title, txt in ((axes[0], ours, "ours (!: Fisher p < 0.05 against the paper; †: kept row)", txt_o),
                                 (axes[1], paper, "paper", txt_p)):
        im = ax.imshow(data, cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
        ax.set_xticks(range(len(AGENTS)), [a.upper() for a in AGENTS])
        ax.set_title(title, fontsize=9)
        for i in range(len(labels)):
            for j in range(len(AGENTS)):
                ax.text(j, i, txt[i][j] or "-", ha="center", va="center", fontsize=7)
    axes[0].set_yticks(range(len(labels)), labels)
    fig.colorbar(im, ax=axes, label="won fraction", shrink=0.8)
    return _save(fig, stem)


def forest(labels, est, lo, hi, stem, pooled=None) -> Path | None:
    """Forest plot: one line per cell, its log odds ratio (ours against the paper's) and 95%
    interval; ``pooled``: (odds ratio, lo, hi) drawn as a band and a diamond at the bottom."""
    if not labels:
        return None
    plt = _plt()
    n = len(labels)
    fig, ax = plt.subplots(figsize=(6.5, 0.17 * n + 1.4))
    y = np.arange(n)[::-1] + 1
    ax.errorbar(est, y, xerr=[np.subtract(est, lo), np.subtract(hi, est)], fmt="o", ms=3, color="k", lw=0.8)
    ax.axvline(0.0, color="0.5", lw=0.8)
    ticks, names = list(y), list(labels)
    if pooled is not None:
        m, a, b = np.log(pooled)
        ax.axvspan(a, b, color="tab:blue", alpha=0.15, lw=0)
        ax.plot([a, m, b, m, a], [0, 0.3, 0, -0.3, 0], color="tab:blue")
        ticks.append(0)
        names.append("pooled (Mantel-Haenszel)")
    ax.set_yticks(ticks, names, fontsize=6)
    ax.set_ylim(-0.8, n + 0.8)
    ax.set_xlabel("log odds ratio of winning, ours / paper's (95% CI; 0.5 added to tables with a zero)")
    fig.tight_layout()
    return _save(fig, stem)


def targets(trials, stem) -> Path | None:
    """Task 2: the ring domain and every test target, coloured by the fraction of trials that reached it."""
    sets = {}
    for t in trials:
        for name, eps in t.trajectories().items():
            w = t.point_wins(name)
            if w is None:
                continue
            s = sets.setdefault(name, {"xy": np.array([e["target"] for e in eps]), "wins": []})
            if len(w) == len(s["xy"]):
                s["wins"].append(w)
    if not sets:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    phi = np.radians(np.linspace(-8, 8, 50))
    for rr in (1.5, 2.1):
        ax.plot(-rr * np.cos(phi), rr * np.sin(phi), "k--", lw=0.8)
    for sgn in (-1, 1):
        ax.plot([-1.5 * np.cos(np.radians(8)), -2.1 * np.cos(np.radians(8))],
                [sgn * 1.5 * np.sin(np.radians(8)), sgn * 2.1 * np.sin(np.radians(8))], "k--", lw=0.8)
    markers = {"random100": ("o", 14), "eval11": ("s", 40), "eval4": ("D", 60), "ood": ("^", 60), "fixed": ("*", 120)}
    sc = None
    for name, s in sets.items():
        m, size = markers.get(name, ("x", 30))
        frac = np.mean(s["wins"], 0) if s["wins"] else np.full(len(s["xy"]), np.nan)
        sc = ax.scatter(s["xy"][:, 0] / CHORD, s["xy"][:, 1] / CHORD, c=frac, cmap="RdYlGn", vmin=0, vmax=1,
                        marker=m, s=size, edgecolors="k", linewidths=0.4, label=f"{name} ({len(s['xy'])})")
    ax.plot([0], [0], "ko")
    ax.annotate("A", (0, 0), textcoords="offset points", xytext=(4, 4))
    ax.invert_xaxis()
    ax.set_aspect("equal")
    ax.set(xlabel="x / c", ylabel="y / c")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.2, 1))
    if sc is not None:
        fig.colorbar(sc, ax=ax, label="fraction of policies reaching B", shrink=0.8)
    t0 = trials[0]
    ax.set_title(f"{case_label(t0.preset)}, {t0.agent}: test targets ({len(trials)} policies)")
    fig.tight_layout()
    return _save(fig, stem)


def sample_efficiency(trials, presets, stem) -> Path | None:
    presets = [p for p in presets if group(trials, p)]
    if not presets:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(presets) + 2), 3.6))
    w = 0.25
    for j, a in enumerate(AGENTS):
        data, pos = [], []
        for i, p in enumerate(presets):
            s = np.array([steps_to(t, "won") for t in group(trials, p, a)])
            s = s[np.isfinite(s)]
            if len(s):
                data.append(s / 1000)
                pos.append(i + (j - 1) * w)
        if data:
            bp = ax.boxplot(data, positions=pos, widths=0.8 * w, patch_artist=True, showfliers=True)
            for box in bp["boxes"]:
                box.set_facecolor(COLORS[a])
                box.set_alpha(0.6)
        ax.plot([], [], color=COLORS[a], lw=6, alpha=0.6, label=a)
    ax.set_xticks(range(len(presets)), [case_label(p) for p in presets], rotation=30)
    ax.set_ylabel("control steps to first won evaluation [k]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, stem)


def table_figures(trials, table: str, rows, presets, out_dir) -> list[Path]:
    """Every figure of a table from its trials; returns the PNG paths written."""
    out_dir = Path(out_dir)
    ts = [t for t in trials if t.preset in presets]
    if not ts:
        return []
    figs = []
    if table != "tableB1":
        figs.append(learning_curves(ts, presets, out_dir / f"{table}_learning_curves"))
        figs.append(sample_efficiency(ts, presets, out_dir / f"{table}_sample_efficiency"))
        figs.append(action_pdfs(ts, presets, out_dir / f"{table}_action_pdfs"))
    figs.append(wins_heatmap(rows, out_dir / f"{table}_wins"))
    # the baseline, a row of Tables 2-4 alike, has its trials drawn once: with Table 2
    own = [p for p in presets if group(ts, p) and (table == "table2" or p != "baseline")]
    if table in ("table2", "table3", "table4") and own:
        first = own[0]
        sac = group(ts, first, "sac") or group(ts, first)
        figs.append(history(sac[0], out_dir / f"{table}_{first}_history_{sac[0].agent}_seed{sac[0].seed}"))
        for a in AGENTS:
            if group(ts, first, a):
                figs.append(policies(group(ts, first, a), out_dir / f"{table}_{first}_policies_{a}"))
        for p in own:  # Fig. 14a-b: the SAC policies of every setting
            if p != first and group(ts, p, "sac"):
                figs.append(policies(group(ts, p, "sac"), out_dir / f"{table}_{p}_policies_sac"))
    if table == "table5":  # Fig. 19: Task 2's policies beside the baseline's, on Task 1's B
        figs.append(task_comparison(trials, ["baseline", *presets], out_dir / "table5_task_comparison"))
    if table == "table5":  # the test targets, ood ones included: Table B1's trials are Table 5's
        for p in presets:
            for a in AGENTS:
                if group(ts, p, a):
                    figs.append(targets(group(ts, p, a), out_dir / f"{table}_{p}_targets_{a}"))
    return [f for f in figs if f is not None]
