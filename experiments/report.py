"""The study's report: Markdown tables beside the paper's, the figures, and the driver that
writes TABLE.md / .csv / .json and figures/ from the runs under some roots.

The top of experiments/: the only module that knows both the tables (experiments.tables) and the
figures (experiments.figures). Used by ``python -m experiments.reproduce TABLE --analyse-only``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from experiments import figures as F
from experiments.paper import CASE_NAMES, CFD_TABLES, METRICS
from experiments.runs import collect
from experiments.tables import (VERDICT_DRAWS, VERDICT_SEED, keep_earlier_rows, reliability, table_rows, verdict,
                                write_csv)

CFD_PRESETS = tuple(dict.fromkeys(p for ps in CFD_TABLES.values() for p in ps))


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
    lines += ["Won/n of our trials with its 95% Wilson interval (a description of our rate), beside the paper's "
              "won/20. **!** flags a cell whose two-sided Fisher exact test of the two samples (our n trials, the "
              "paper's 20) has p < 0.05, the test named before computing; Boschloo's exact p is given beside it. "
              "Test return: mean and IQM over trials. Steps to won: control steps (samples) at the first "
              "evaluation that reached every target, median [IQR] over trials that got there (k/n). Steps to 105: "
              "the same for an evaluation return >= 105 (default reward, Task 1 only).", ""]
    head = ["case", "agent"] + (["metric"] if multi else []) + ["ours", "95% CI", "paper", "!", "Fisher p",
                                                                   "Boschloo p", "test return mean / IQM", "steps to won (k/n)",
                                                                   "steps to 105 (k/n)"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        ours = f"{r['won']}/{r['n']}" if r["n"] else "not run"
        ci = f"[{r['ci_lo']:.3f}, {r['ci_hi']:.3f}]" if r["n"] else "-"
        pap = f"{r['paper_won']}/{r['paper_of']}" if r["paper_won"] is not None else "-"
        if r.get("kept"):
            ours += " †"
        case = r["case"] + (f" ({r['cfd_physics']})" if r.get("cfd_physics") not in (None, "-") else "")
        cells = [case, r["agent"]] + ([r["metric"]] if multi else []) + [
            ours, ci, pap, "**!**" if r["flag"] else "", _num(r["fisher_p"], "{:.3f}"),
            _num(r.get("boschloo_p"), "{:.3f}"),
            f"{_num(r['return_mean'])} / {_num(r['return_iqm'])}" if r["n"] else "-",
            f"{r['steps_to_won']} ({r['reached_won']}/{r['n']})" if r["n"] else "-",
            f"{r['steps_to_105']} ({r['reached_105']}/{r['n']})" if r["reached_105"] is not None else "-"]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    ran = [r for r in rows if r["n"]]
    if ran:
        lines += ["", f"Rows run: {len(ran)} of {len(rows)}; flagged (Fisher p < 0.05): {sum(bool(r['flag']) for r in ran)}."]
    kept = [r for r in rows if r.get("kept")]
    if kept:
        lines += ["", f"† {len(kept)} rows are kept from an earlier analysis of trials that are not under the "
                      "roots (a cell that was never archived; the first-generation CFD trials, archived apart in "
                      "archive_solver1): the first reliability statistics below do not include them, the "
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
        figs = F.table_figures(trials, table, rows, rows_presets, out_dir / "figures")
        drawn = True
    else:  # the figures already drawn stay, listed as they were drawn (else as found)
        listed = [out_dir / "figures" / n for n in prev.get("figures", [])]
        figs = [str(p) for p in listed if p.exists()] or sorted(str(p) for p in (out_dir / "figures").glob(f"{table}_*.png"))
        drawn = bool(prev.get("figures_drawn")) and bool(listed)
        wins = out_dir / "figures" / f"{table}_wins.png"
        if str(wins) in figs:  # the won/n heat map reads only the rows (their flags): redrawn from them
            F.wins_heatmap(rows, wins.with_suffix(""))
    write_csv(rows, out_dir / f"{table}.csv")
    (out_dir / f"{table}.md").write_text(markdown(rows, table, rel, roots, figs, earlier, drawn=drawn))
    out = {"rows": rows, "reliability": rel, **({"earlier_reliability": earlier} if earlier else {}),
           "figures": [Path(f).name for f in figs], "figures_drawn": drawn}
    (out_dir / f"{table}.json").write_text(json.dumps(out, indent=1, default=str))
    return {"rows": rows, "reliability": rel, "figures": figs, "trials": len(trials)}


def analyse_summary(roots, out_dir, tables=("table2", "table3", "table4"), n_boot: int = 2000,
                    table_rows_by_name: dict | None = None, draws: int = VERDICT_DRAWS, seed: int = VERDICT_SEED) -> dict:
    """Every setting of Tables 2-4 together (paper Figure 15): out_dir/summary.md, summary.csv and
    figures/summary_wins (heat map of won/20 per setting and agent, ours beside the paper's), the
    overall verdict over the low-order cells with archived trials (tables.verdict; CFD rows, of a
    few seeds, apart) in summary.md and summary.json, and its forest plot figures/summary_forest.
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
    ver = verdict(rows, draws, seed, exclude=CFD_PRESETS)
    figs = [F.wins_heatmap(rows, out_dir / "figures" / "summary_wins", metric="won")]
    if ver:
        cells = ver["per_cell"]
        figs.append(F.forest([f"{F.case_label(c['preset'])} {c['agent'].upper()}" for c in cells], [c["log_or"] for c in cells],
                             [c["log_or_lo"] for c in cells], [c["log_or_hi"] for c in cells],
                             out_dir / "figures" / "summary_forest", pooled=(ver["mh_or"], ver["mh_lo"], ver["mh_hi"])))
    figs = [f for f in figs if f]
    write_csv(rows, out_dir / "summary.csv")
    md = markdown(rows, "table2", rel, roots, figs)
    md = md.replace("# table2: ours vs", "# Every setting of Tables 2-4 (Figure 15): ours vs", 1)
    if ver:
        head, sep, tail = md.partition("\n## Reliability")
        md = head + "\n".join(verdict_lines(ver)) + "\n" + sep + tail
    (out_dir / "summary.md").write_text(md)
    (out_dir / "summary.json").write_text(json.dumps({"verdict": ver}, indent=1, default=str))
    return {"rows": rows, "reliability": rel, "verdict": ver}


def verdict_lines(v: dict) -> list:
    """The overall verdict (tables.verdict) in Markdown."""
    pw = v["power"]
    smallest = sorted(v["per_cell"], key=lambda c: c["fisher_p"])[:5]
    lines = ["", "## Overall verdict: ours against the paper's, every cell at once", "",
             f"Over the {v['cells']} cells with archived trials ({v['won']}/{v['trials']} trials won, the paper "
             f"{v['paper_won']}/{v['paper_trials']})" + (f"; left out: {', '.join(v['left_out'])}" if v["left_out"] else "")
             + ". Each cell is a 2x2 table (ours, the paper's; won, lost).", "",
             "| statistic | value | p |", "|---|---|---|",
             f"| Pearson X^2, summed over the cells ({v['df']} with both outcomes) | {v['x2']:.2f} | {v['x2_p']:.3f} |",
             f"| likelihood-ratio G, summed | {v['g']:.2f} | {v['g_p']:.3f} |",
             f"| Mantel-Haenszel pooled odds ratio, ours / paper's (95% CI, Robins-Breslow-Greenland) | "
             f"{v['mh_or']:.3f} [{v['mh_lo']:.3f}, {v['mh_hi']:.3f}] | |",
             f"| cells flagged by Fisher's exact test (two-sided, p < {v['alpha']:g}) | {v['flagged']} of {v['cells']} | |",
             f"| smallest Holm-adjusted Fisher p | {v['holm_min']:.3f} | |", "",
             f"The p of X^2 and G are exact conditional Monte Carlo p-values: each cell's table drawn "
             f"{v['draws']} times with its margins fixed (hypergeometric), numpy seed {v['seed']}. "
             "Smallest Fisher p (Holm-adjusted over every cell):", "",
             "| cell | ours | paper | Fisher p | Boschloo p | Holm p |", "|---|---|---|---|---|---|"]
    for c in smallest:
        lines.append(f"| {c['case']} {c['agent']} | {c['won']}/{c['n']} | {c['paper_won']}/{c['paper_of']} | "
                     f"{c['fisher_p']:.3f} | {c['boschloo_p']:.3f} | {c['holm_p']:.3f} |")
    lines += ["", "What \"no cell differs\" can mean with 20 trials a side: a two-sided Fisher test at 5% of 20 "
              "trials against 20 detects a win rate of 0.85 against 1.0 with probability "
              f"{pw['0.85 vs 1']:.3f}, 0.75 against 0.95 with {pw['0.75 vs 0.95']:.3f}, 0.5 against 0.8 with "
              f"{pw['0.5 vs 0.8']:.3f} (exact, by enumerating every pair of counts). The pooled statistics "
              "above are the ones with power against a difference shared by many cells."]
    return lines


def provenance_table(archive, cells, trials, out_dir) -> Path:
    """out_dir/provenance.md: per archived cell, the commit, CPU model, torch version and date it
    records (experiments.archive.read_provenance; "unknown" where its archive does not tell) and
    the longest wall time of its trials (their results.json)."""
    from experiments.archive import UNKNOWN, cell_archive, read_provenance
    from experiments.runs import group

    lines = ["# Provenance of the archived cells", "",
             "Per (setting, agent) cell of the archive: the commit of the checkout, the CPU model and the torch "
             "version of the machine that trained and archived it, the date its last trial finished, and the "
             "longest wall time of its trials (seconds, from their results.json). \"unknown\": the cell was "
             "archived before these were recorded; nothing is reconstructed.", "",
             "| case | agent | trials | commit | CPU | torch | date | wall time [s] |", "|---|---|---|---|---|---|---|---|"]
    for preset, agent in cells:
        if not cell_archive(archive, preset, agent).exists():
            continue
        prov = read_provenance(archive, preset, agent)
        ts = group(trials, preset, agent)
        walls = [t.wall_time for t in ts if math.isfinite(t.wall_time)]
        wall = prov["wall_time_s"] if prov["wall_time_s"] != UNKNOWN else (f"{max(walls):.0f}" if walls else UNKNOWN)
        lines.append(f"| {CASE_NAMES.get(preset, preset)} | {agent} | {len(ts)} | {prov['commit']} | {prov['cpu']} | "
                     f"{prov['torch']} | {prov['date']} | {wall} |")
    out = Path(out_dir) / "provenance.md"
    out.write_text("\n".join(lines) + "\n")
    return out
