"""The study runner and its analysis (experiments/): paper data, statistics, aggregation of
synthetic run directories, restart/skip, a tiny end-to-end table, the parallel launchers."""

import csv
import json
import os
import re
import shutil
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest

# experiments/ is not part of the installed package: import it from the repository root
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from experiments import report as REP  # noqa: E402
from experiments import runs as RUNS  # noqa: E402
from experiments import stats as S  # noqa: E402
from experiments import tables as T  # noqa: E402
from experiments import reproduce as R  # noqa: E402
from experiments.paper import AGENTS, METRICS, OOD_LABELS, TABLES, load_paper  # noqa: E402


# ------------------------------------------------------------------ paper data
def test_paper_results_cover_every_row():
    paper = load_paper()
    assert len(paper) == 120
    for table, presets in TABLES.items():
        for p in presets:
            for a in AGENTS:
                for m in METRICS[table]:
                    assert (table, p, a, m) in paper
    for t, p in (("table4", "cfd"), ("table5", "bvar_cfd"), ("tableB1", "bvar_cfd")):
        for a in AGENTS:
            for m in METRICS[t]:
                assert (t, p, a, m) in paper
    # spot checks against the paper's text
    assert paper[("table2", "nn_3x8", "td3", "won")] == (6, 20)
    assert paper[("table2", "rb_500", "ddpg", "won")] == (9, 20)
    assert paper[("table3", "r_m1", "sac", "won")] == (2, 20)
    assert paper[("table3", "c2_1000", "ddpg", "won")] == (2, 20)
    assert paper[("table4", "cfd", "sac", "won")] == (17, 20)
    assert paper[("table4", "sigma_020", "td3", "won")] == (20, 20)
    assert paper[("table5", "bvar_cfd", "td3", "won_random100")] == (17, 20)
    assert paper[("table5", "bvar_lo", "ddpg", "won_eval")] == (19, 20)
    assert paper[("tableB1", "bvar_lo", "td3", "won_ood_y=+0.6c")] == (8, 20)
    assert paper[("tableB1", "bvar_cfd", "ddpg", "won_ood_y=-0.8c")] == (10, 20)
    # the baseline is the same row in Tables 2-4
    for a in AGENTS:
        assert paper[("table2", "baseline", a, "won")] == paper[("table3", "baseline", a, "won")] \
            == paper[("table4", "baseline", a, "won")]


# ------------------------------------------------------------------ statistics
@pytest.mark.parametrize("k, n, lo, hi", [(19, 20, 0.7639, 0.9911), (20, 20, 0.8389, 1.0), (0, 20, 0.0, 0.1611),
                                          (10, 20, 0.2993, 0.7007), (9, 20, 0.2582, 0.6579)])
def test_wilson_against_hand_computed(k, n, lo, hi):
    got = S.wilson(k, n)
    assert got[0] == pytest.approx(lo, abs=1e-4) and got[1] == pytest.approx(hi, abs=1e-4)


def test_fisher_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for k1, n1, k2, n2 in [(19, 20, 9, 20), (20, 20, 20, 20), (0, 2, 19, 20), (12, 20, 15, 20), (3, 20, 17, 20)]:
        ref = stats.fisher_exact([[k1, n1 - k1], [k2, n2 - k2]])[1]
        assert S.fisher_p(k1, n1, k2, n2) == pytest.approx(min(1.0, ref), rel=1e-6)


def test_iqm():
    assert S.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert S.iqm([1, 2, 3, 4, 100]) == pytest.approx(3.0)  # fractional weights at the quartiles
    assert S.iqm([7.0]) == 7.0


def test_stratified_bootstrap_resamples_within_settings():
    # every setting is constant: a stratified resample cannot move the pooled mean
    pt, lo, hi = S.stratified_bootstrap({"a": [0.0, 0.0, 0.0], "b": [1.0, 1.0, 1.0]}, np.mean, n_boot=200)
    assert pt == lo == hi == 0.5
    pt, lo, hi = S.stratified_bootstrap({"a": np.arange(20.0)}, np.mean, n_boot=500, seed=1)
    assert pt == pytest.approx(9.5) and lo < 9.5 < hi and hi - lo < 8


def test_probability_of_improvement():
    x, y = {"s1": [2.0, 3.0], "s2": [5.0, 6.0]}, {"s1": [0.0, 1.0], "s2": [4.0, 4.5]}
    assert S.prob_improvement(x, y, n_boot=100) == (1.0, 1.0, 1.0)
    assert S.prob_improvement(y, x, n_boot=100) == (0.0, 0.0, 0.0)
    assert S.prob_improvement({"s": [1.0]}, {"s": [1.0]}, n_boot=10)[0] == 0.5
    # averaged over settings: better on s1, worse on s2
    p = S.prob_improvement({"s1": [1.0], "s2": [0.0]}, {"s1": [0.0], "s2": [1.0]}, n_boot=10)[0]
    assert p == 0.5


# ------------------------------------------------------------------ synthetic runs
def _settings(preset):
    return {**RUNS.preset_signatures()[preset][1], "device": "cpu"}


def fake_trial(d: Path, preset: str, agent: str, seed: int, won: bool, ret: float = 109.0, won_at: int = 5,
               env: str | None = None, tests: dict | None = None, test_set: str = "fixed"):
    """A run directory as the trainer writes it: results.json and eval.csv (10 episodes of 100
    steps; the evaluation is won from episode won_at on)."""
    d.mkdir(parents=True, exist_ok=True)
    penv = env or RUNS.preset_signatures()[preset][0]
    res = {"won": won, "test_return": ret, "test_set": test_set,
           "tests": tests or {"fixed": {"won": int(won), "total": 1, "all_won": won, "mean_return": ret,
                                        "returns": [ret]}},
           "steps": 1000, "episodes": RUNS.preset_episodes(preset) if preset in RUNS.preset_signatures() else 500,
           "wall_time": 1.0, "seed": 0, "member": seed, "member_seed": seed,
           "members": 20, "agent": agent, "env": penv, "tested_policy": "final", "best_episode": 9,
           "best_eval_return": ret, "settings": _settings(preset)}
    (d / "results.json").write_text(json.dumps(res))
    with open(d / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "steps", "train_return", "train_length", "eval_return", "eval_won"])
        for e in range(10):
            w.writerow([e, 100 * (e + 1), 80.0, 100, 109.0 if e >= won_at else 80.0, 1.0 if e >= won_at else 0.0])


def make_synthetic(root: Path):
    # the baseline as an ensemble in a Hydra-multirun-like layout: sac 19/20, ddpg 19/20, td3 15/20
    for agent, wins in (("sac", 19), ("ddpg", 19), ("td3", 15)):
        for s in range(20):
            fake_trial(root / "mr" / f"agent={agent},members=20" / f"member_{s:02d}", "baseline", agent, s,
                       s < wins, ret=109.0 + 0.01 * s if s < wins else 60.0, won_at=2 + s % 5)
    # rb_500 as single runs in arbitrary directories: ddpg 20/20 (paper: 9/20)
    for s in range(20):
        fake_trial(root / "singles" / f"x{s}", "rb_500", "ddpg", s, True)


def test_identify_preset_from_settings():
    sig = RUNS.preset_signatures()
    assert set(sig) >= {"baseline", "rb_500", "c2_1000", "r_m1", "sigma_075", "f_fifth", "bvar_lo"}
    for p in sig:
        assert RUNS.identify_preset({"env": sig[p][0], "settings": _settings(p)}) == p
    assert RUNS.identify_preset({"env": "cfd", "settings": _settings("baseline")}) == "cfd"
    assert RUNS.identify_preset({"env": "cfd_variable", "settings": _settings("bvar_lo")}) == "bvar_cfd"
    odd = {**_settings("baseline"), "buffer_capacity": 1234}
    assert RUNS.identify_preset({"env": "low_order", "settings": odd}) == "baseline[buffer_capacity=1234]"
    # a row is identified by every setting, its training episodes included: a 20-episode run of the
    # baseline's settings is not the baseline (and gets no paper comparison), in any layout
    assert RUNS.identify_preset({"env": "low_order", "settings": _settings("baseline"), "episodes": 1000}) == "baseline"
    assert RUNS.identify_preset({"env": "low_order", "settings": _settings("baseline"), "episodes": 20},
                                "/r/baseline/sac/member_00") == "baseline[episodes=20]"
    assert RUNS.identify_preset({"env": "cfd", "settings": _settings("baseline"), "episodes": 3}) == "cfd[episodes=3]"
    # tiny runs shorten warm-up: a variant of the preset the study layout names
    short = {**_settings("p_80"), "warmup_episodes": 2}
    assert RUNS.identify_preset({"env": "low_order", "settings": short, "episodes": 3},
                                "/r/p_80/sac/member_00") == "p_80[warmup_episodes=2,episodes=3]"


def test_table_counts_intervals_and_flags(tmp_path):
    make_synthetic(tmp_path)
    trials = RUNS.collect(tmp_path)
    assert len(trials) == 80
    rows = {(r["preset"], r["agent"]): r for r in T.table_rows(trials, "table2")}
    assert len(rows) == 27
    sac = rows[("baseline", "sac")]
    assert (sac["won"], sac["n"]) == (19, 20)
    assert sac["ci_lo"] == pytest.approx(0.7639, abs=1e-4) and sac["ci_hi"] == pytest.approx(0.9911, abs=1e-4)
    # the flag is Fisher's two-sided test at 5%, not the paper's rate outside our interval: the
    # paper's 20/20 = 1.0 lies above our [0.764, 0.991], yet 19/20 against 20/20 has p = 1
    assert sac["paper_won"] == 20 and sac["fisher_p"] == pytest.approx(1.0) and sac["flag"] is False
    ddpg = rows[("baseline", "ddpg")]
    assert (ddpg["won"], ddpg["paper_won"], ddpg["flag"]) == (19, 19, False)
    td3 = rows[("baseline", "td3")]
    assert td3["won"] == 15 and td3["ci_hi"] == pytest.approx(0.8881, abs=1e-4)
    # 15/20 against 19/20: the paper's 0.95 is above [0.531, 0.888], Fisher's p = 0.182 (by hand:
    # K = 34 of 40, P(a) = C(20,a) C(20,34-a) / C(40,34), the tables a <= 15 and a >= 19)
    from math import comb

    P = {a: comb(20, a) * comb(20, 34 - a) / comb(40, 34) for a in range(14, 21)}
    assert td3["fisher_p"] == pytest.approx(P[14] + P[15] + P[19] + P[20]) and td3["flag"] is False
    assert td3["boschloo_p"] <= td3["fisher_p"]
    rb = rows[("rb_500", "ddpg")]
    assert (rb["won"], rb["n"], rb["paper_won"], rb["flag"]) == (20, 20, 9, True)
    assert rb["fisher_p"] < 0.001 and rb["boschloo_p"] < 0.001
    assert rows[("nn_2x8", "sac")]["n"] == 0 and rows[("nn_2x8", "sac")]["flag"] is None
    # sample efficiency: first won evaluation at episode 2 + s % 5 -> steps 100 (3 + s % 5)
    med = np.median([100 * (3 + s % 5) for s in range(20)])
    assert sac["steps_to_won"].startswith(f"{med / 1000:.1f}k") and sac["reached_won"] == 20
    assert sac["return_mean"] == pytest.approx((sum(109.0 + 0.01 * s for s in range(19)) + 60.0) / 20)


def test_duplicates_are_counted_once(tmp_path):
    make_synthetic(tmp_path)
    fake_trial(tmp_path / "again" / "member_00", "baseline", "sac", 0, False)
    with pytest.warns(UserWarning, match="duplicate"):
        trials = RUNS.collect(tmp_path)
    assert len(RUNS.group(trials, "baseline", "sac")) == 20


def test_reliability_statistics(tmp_path):
    make_synthetic(tmp_path)
    rel = T.reliability(RUNS.collect(tmp_path), TABLES["table2"], n_boot=300)
    sac, td3 = rel["agents"]["sac"], rel["agents"]["td3"]
    assert sac["win_rate"][0] == pytest.approx(19 / 20) and td3["win_rate"][0] == pytest.approx(15 / 20)
    assert td3["win_rate"][1] < 0.75 < td3["win_rate"][2]
    # rb_500 has only DDPG's trials: left out, so that every agent is compared on the same settings
    # (and its min-max normalisation over DDPG's 20 winners alone would spread them over [0, 1])
    assert rel["settings"] == ["baseline"] and rel["left_out"] == ["rb_500"]
    assert rel["agents"]["ddpg"]["settings"] == 1 and rel["agents"]["ddpg"]["trials"] == 20
    # baseline normalised over all 60 trials: min 60 (the losers), max 109.18 (SAC/DDPG seed 18)
    x = (np.array([109.0 + 0.01 * s for s in range(19)] + [60.0]) - 60.0) / (109.18 - 60.0)
    assert rel["agents"]["sac"]["norm_return_mean"][0] == pytest.approx(x.mean())
    assert "left out, not run for every agent: RB^{500}." in "\n".join(REP._reliability_lines(rel, "#"))
    p = rel["prob_improvement"]["P(sac > td3)"]
    assert p[1] <= p[0] <= p[2] and p[0] > 0.5


def test_ood_and_random_metrics(tmp_path):
    """Table 5 columns and Table B1 per-point wins, from results.json and from the trajectories."""
    tests = {"eval4": {"won": 4, "total": 4, "all_won": True, "mean_return": 90.0, "returns": [90.0] * 4},
             "random100": {"won": 97, "total": 100, "all_won": False, "mean_return": 88.0, "returns": [88.0] * 100},
             "ood": {"won": 2, "total": 6, "all_won": False, "mean_return": 50.0, "returns": [50.0] * 6}}
    d = tmp_path / "bvar_lo" / "sac" / "member_00"
    fake_trial(d, "bvar_lo", "sac", 0, True, tests={**tests})
    # ood trajectories: the targets of y=+0.4c and y=-0.6c reached (rho / (2.1 c) <= 0.01)
    reached = {0, 3}
    with open(d / "test_trajectory.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["set", "target", "target_x", "target_y", "step", "x", "y", "u", "v", "beta", "action"])
        for j, y in enumerate((0.4, -0.4, 0.6, -0.6, 0.8, -0.8)):
            tx, ty = -0.02, y * 0.01
            w.writerow(["ood", j, tx, ty, 0, 0.0, 0.0, -10.0, 0.0, 0.0, 0.1])
            end = (tx + 1e-5, ty) if j in reached else (tx + 0.003, ty)
            w.writerow(["ood", j, tx, ty, 1, *end, -9.0, 0.0, 0.01, "nan"])
    (t,) = RUNS.collect(tmp_path)
    assert T.trial_metric(t, "won_eval") is True and T.trial_metric(t, "won_random100") is False
    wins = [T.trial_metric(t, "won_ood_" + y) for y in OOD_LABELS]
    assert wins == [j in reached for j in range(6)]
    rows = T.table_rows([t], "tableB1", ["bvar_lo"])
    r = next(r for r in rows if r["agent"] == "sac" and r["metric"] == "won_ood_y=-0.6c")
    assert (r["won"], r["n"], r["paper_won"]) == (1, 1, 12)
    # a per-target list in results.json takes precedence
    res = json.loads((d / "results.json").read_text())
    res["tests"]["ood"]["won_each"] = [False] * 5 + [True]
    (d / "results.json").write_text(json.dumps(res))
    (t,) = RUNS.collect(tmp_path)
    assert [T.trial_metric(t, "won_ood_" + y) for y in OOD_LABELS] == [False] * 5 + [True]


def test_analyse_writes_markdown_csv_and_figures(tmp_path, monkeypatch):
    make_synthetic(tmp_path / "runs")
    out = tmp_path / "out"
    res = REP.analyse("table2", [tmp_path / "runs"], out, n_boot=200)
    md = (out / "table2.md").read_text()
    assert "| Baseline | sac | 19/20 | [0.764, 0.991] | 20/20 |  | 1.000 |" in md
    assert "| RB^{500} | ddpg | 20/20 | [0.839, 1.000] | 9/20 | **!** | 0.000 |" in md
    assert "| NN^{2x8} | sac | not run |" in md
    with open(out / "table2.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 27 and rows[0]["preset"] == "baseline"
    for name in ("table2_learning_curves", "table2_wins", "table2_sample_efficiency", "table2_baseline_history_sac_seed0"):
        assert (out / "figures" / f"{name}.png").stat().st_size > 1000
        assert not (out / "figures" / f"{name}.pdf").exists()  # PNG only, unless asked (--pdf)
    assert len(res["figures"]) >= 4
    from experiments import figures as F

    monkeypatch.setattr(F, "PDF", True)
    REP.analyse("table2", [tmp_path / "runs"], tmp_path / "pdf", n_boot=200)
    assert (tmp_path / "pdf" / "figures" / "table2_wins.pdf").stat().st_size > 1000
    monkeypatch.setattr(F, "PDF", False)
    # the baseline is a row of Table 3 too, but its trials' own figures are drawn once, with Table 2
    REP.analyse("table3", [tmp_path / "runs"], out, n_boot=200)
    assert (out / "figures" / "table3_learning_curves.png").exists()
    assert not list((out / "figures").glob("table3_baseline_*"))


def test_ensemble_curve_interpolates_on_common_grid(tmp_path):
    make_synthetic(tmp_path)
    ts = [t for t in RUNS.collect(tmp_path) if t.preset == "rb_500"]
    from experiments.figures import ensemble_curve

    grid, mean, std, n = ensemble_curve(ts, points=11)
    assert n == 20 and grid[0] == 0 and grid[-1] == 1000
    assert mean[-1] == pytest.approx(109.0) and std[-1] == pytest.approx(0.0)


# ------------------------------------------------------------------ plan, restart and skip
def test_plan_covers_tables_and_skips_finished(tmp_path):
    cmds = R.plan(list(R.ALL_TABLES), tmp_path)
    assert len(cmds) == 1 and cmds[0].jobs == 22 * 3  # every low-order preset once (baseline shared)
    argv = cmds[0].argv
    assert "members=20" in argv and f"hydra.sweep.dir={tmp_path.resolve()}" in argv
    cfd = R.plan(["table4", "table5"], tmp_path, cfd=True)
    cfd_argv = [c.argv for c in cfd if any(a.startswith("env=cfd") for a in c.argv)]
    k = R.CFD_JOB_MEMBERS["cfd"]
    assert len(cfd_argv) == 3 * (-(-20 // k) + 20)  # Table 4's jobs of k seeds, Bvar^CFD's single runs
    assert all("episodes=500" in a and "checkpoint_every=10" in a for a in cfd_argv)  # CFD episodes are dear
    assert any("env=cfd_variable" in a for a in cfd_argv)
    # finish baseline/sac (ensemble layout) and one seed of rb_500/ddpg in single mode
    for s in range(20):
        fake_trial(tmp_path / "baseline" / "sac" / f"member_{s:02d}", "baseline", "sac", s, True)
    cmds = R.plan(["table2"], tmp_path, presets=["baseline", "rb_500"])
    by = {tuple(c.presets): c.agents for c in cmds}
    assert by == {("baseline",): ["ddpg", "td3"], ("rb_500",): ["ddpg", "td3", "sac"]}
    fake_trial(tmp_path / "rb_500" / "ddpg" / "seed_0", "rb_500", "ddpg", 0, True)
    single = R.plan(["table2"], tmp_path, seeds=2, single=True, presets=["rb_500"], agents=["ddpg"])
    assert len(single) == 1 and single[0].seeds == [1] and "seed=1" in single[0].argv
    # tiny runs: warm-up shortened to fit the episodes; launcher presets
    tiny = R.plan(["table2"], tmp_path, seeds=2, episodes=3, presets=["p_80"], launcher="joblib", jobs=2)
    assert {"episodes=3", "warmup_episodes=2", "hydra/launcher=joblib_study", "hydra.launcher.n_jobs=2"} <= set(tiny[0].argv)
    assert "hydra/launcher=slurm" in R.plan(["table5"], tmp_path, launcher="submitit")[0].argv


def test_case_labels_render_superscripts():
    from experiments.figures import case_label

    assert case_label("nn_2x8") == "NN$^{2x8}$" and case_label("c2_0") == "c2$^{0}$"
    assert case_label("baseline") == "Baseline" and case_label("not_a_preset") == "not_a_preset"


def test_status_counts_finished_and_progress(tmp_path, capsys):
    for s in range(20):  # baseline/sac finished; baseline/ddpg: 3 members killed at episode 7, 9 and 9
        fake_trial(tmp_path / "baseline" / "sac" / f"member_{s:02d}", "baseline", "sac", s, True)
    for s, reached in ((0, 7), (1, 9), (2, 9)):
        fake_trial(tmp_path / "baseline" / "ddpg" / f"member_{s:02d}", "baseline", "ddpg", s, True)
        (tmp_path / "baseline" / "ddpg" / f"member_{s:02d}" / "results.json").unlink()
        lines = (tmp_path / "baseline" / "ddpg" / f"member_{s:02d}" / "eval.csv").read_text().splitlines()
        (tmp_path / "baseline" / "ddpg" / f"member_{s:02d}" / "eval.csv").write_text("\n".join(lines[:reached + 1]) + "\n")
    rows = {(r["preset"], r["agent"]): r for r in R.status(["table2"], tmp_path, presets=["baseline", "p_80"])}
    assert rows[("baseline", "sac")]["finished"] == 20 and rows[("baseline", "sac")]["wall_time"] == 1.0
    ddpg = rows[("baseline", "ddpg")]
    assert (ddpg["finished"], ddpg["started"], ddpg["reached"], ddpg["episodes"]) == (0, 3, 7, 1000)
    assert rows[("p_80", "td3")]["started"] == 0 and rows[("p_80", "td3")]["episodes"] == 1000
    assert R.main(["table2", "--status", "--root", str(tmp_path), "--presets", "baseline"]) == 0
    out = capsys.readouterr().out
    assert "20/20 trials finished" not in out and "20/60 trials finished; 1/3" in out
    assert "3 started, slowest at episode 7/1000" in out and not any(p.name == "results" for p in tmp_path.iterdir())


def test_dry_run_prints_and_runs_nothing(tmp_path, capsys):
    assert R.main(["table3", "--dry-run", "--root", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "+experiment=baseline,c2_0,c2_100,c2_1000,r_0,r_m1" in out and "18 job(s)" in out
    assert not any(tmp_path.iterdir())


def test_end_to_end_tiny_table_and_restart(tmp_path, capsys):
    """The real entry point: 2 seeds x 3 agents, 3 episodes, trained, aggregated; rerun skips."""
    root, out = tmp_path / "study", tmp_path / "results"
    args = ["table2", "--seeds", "2", "--episodes", "3", "--presets", "baseline", "--root", str(root),
            "--out", str(out)]
    assert R.main(args) == 0
    files = sorted(root.glob("baseline/*/member_*/results.json"))
    assert len(files) == 6
    rows = T.table_rows(RUNS.collect(root), "table2")
    assert [r["n"] for r in rows if r["preset"] == "baseline"] == [0, 0, 0]  # 3 episodes are not the paper's row
    tiny = [r for r in rows if r["preset"].startswith("baseline[")]
    assert [r["n"] for r in tiny] == [2, 2, 2] and tiny[0]["case"].startswith("Baseline [")
    assert all(r["paper_won"] is None and r["flag"] is None for r in tiny)  # tabulated, not compared
    assert (out / "table2.md").exists() and (out / "figures" / "table2_learning_curves.png").exists()
    mtimes = [f.stat().st_mtime_ns for f in files]
    capsys.readouterr()
    assert R.main(args + ["--no-figures"]) == 0
    assert "nothing to run" in capsys.readouterr().out
    assert [f.stat().st_mtime_ns for f in files] == mtimes
    assert R.plan(["table2"], root, seeds=2, episodes=3, presets=["baseline"]) == []


def test_submitit_local_launcher(tmp_path):
    """The submitit path for real, with submitit's local executor: 2 jobs of 2 episodes."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    root = tmp_path / "s"
    args = ["table2", "--launcher", "submitit_local", "--single", "--seeds", "2", "--episodes", "2",
            "--agents", "sac", "--presets", "baseline", "--root", str(root), "--no-analyse"]
    assert R.main(args) == 0
    assert sorted(p.parent.name for p in root.glob("baseline/sac/seed_*/results.json")) == ["seed_0", "seed_1"]
    assert (root / ".submitit").is_dir()


def test_joblib_launcher(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    root = tmp_path / "j"
    args = ["table2", "--launcher", "joblib", "--jobs", "2", "--seeds", "1", "--episodes", "2",
            "--agents", "td3,ddpg", "--presets", "rb_500", "--root", str(root), "--no-analyse"]
    assert R.main(args) == 0
    assert sorted(p.parent.name for p in root.glob("rb_500/*/results.json")) == ["ddpg", "td3"]


def test_archive_packs_finished_cells_small_and_restores_them(tmp_path, capsys):
    """--archive: a finished cell is packed without checkpoints/events, a lost study root gets it
    back, and the restored cell counts as finished (nothing to train, same analysis)."""
    import tarfile

    from experiments import archive as AR

    root, arch = tmp_path / "study", tmp_path / "archive"
    cell = root / "baseline" / "sac"
    for s in range(2):
        fake_trial(cell / f"member_{s:02d}", "baseline", "sac", s, s == 0)
        (cell / f"member_{s:02d}" / "tb").mkdir()
        (cell / f"member_{s:02d}" / "tb" / "events.out").write_bytes(b"x" * 1000)
        (cell / f"member_{s:02d}" / "policy.pt").write_bytes(bytes(range(256)) * (s + 1))  # binary, kept exactly
    (cell / "config.yaml").write_text("agent: sac\n")
    (cell / "checkpoint").mkdir()
    (cell / "checkpoint" / "agent.pt").write_bytes(b"y" * 1000)
    fake_trial(root / "baseline" / "td3" / "member_00", "baseline", "td3", 0, True)  # td3: 1 of 2 trials only
    args = ["table2", "--status", "--seeds", "2", "--presets", "baseline", "--root", str(root), "--archive", str(arch)]
    assert R.main(args) == 0
    assert "archived" in capsys.readouterr().out
    assert sorted(p.relative_to(arch).as_posix() for p in arch.rglob("*.tar.*")) == ["baseline/sac.tar.xz"]
    with tarfile.open(arch / "baseline" / "sac.tar.xz") as tar:
        names = sorted(tar.getnames())
    assert names == ["config.yaml"] + [f"member_{s:02d}/{f}" for s in range(2) for f in ("eval.csv", "policy.pt", "results.json")]
    before = T.table_rows(RUNS.collect(root), "table2", presets=["baseline"])
    import shutil

    shutil.rmtree(root)  # the machine is lost
    assert len(R.plan(["table2"], root, seeds=2, presets=["baseline"], agents=["sac"])) == 1
    packed = (arch / "baseline" / "sac.tar.xz").read_bytes()
    assert R.main(args) == 0
    out = capsys.readouterr().out
    assert "restored 1 finished cell(s)" in out and "baseline/sac" in out and "archived" not in out
    assert (arch / "baseline" / "sac.tar.xz").read_bytes() == packed
    assert R.plan(["table2"], root, seeds=2, presets=["baseline"], agents=["sac"]) == []
    assert [(cell / f"member_{s:02d}" / "policy.pt").read_bytes() for s in range(2)] == [bytes(range(256)) * (s + 1) for s in range(2)]
    after = T.table_rows(RUNS.collect(root), "table2", presets=["baseline"])
    assert [(r["agent"], r["n"], r["won"]) for r in after if r["agent"] == "sac"] == [("sac", 2, 1)]
    assert [r for r in before if r["agent"] == "sac"][0]["steps_to_won"] == [r for r in after if r["agent"] == "sac"][0]["steps_to_won"]
    with pytest.raises(FileNotFoundError, match="not finished"):
        AR.pack(root / "baseline" / "td3", [root / "baseline" / "td3" / f"member_{s:02d}" / "results.json" for s in range(2)],
                tmp_path / "x.tar.xz")


def test_archive_carries_a_killed_runs_checkpoint_across_a_lost_machine(compose_cfg, tmp_path, capsys):
    """An unfinished run's small checkpoint is packed into ARCHIVE/unfinished, restored into a lost
    root, and the run resumes from it to the numbers of an uninterrupted run; once finished, the
    carried copy is deleted."""
    import shutil
    import tarfile

    from aerorl.trainer import Trainer
    from experiments import archive as AR

    o = ["agent=sac", "members=1", "episodes=6", "warmup_episodes=2", "progress=false", "checkpoint_every=2", "seed=0"]
    ref = Trainer(compose_cfg(*o), tmp_path / "ref").run()
    root, arch = tmp_path / "study", tmp_path / "archive"
    cells = R.cells(["table2"], root, seeds=1, single=True, presets=["baseline"], agents=["sac"])
    run = root / "baseline" / "sac" / "seed_0"
    assert cells[("baseline", "sac")] == (root / "baseline" / "sac", [run / "results.json"])

    class Killed(Exception):
        pass

    def kill(trainer):
        if trainer.episode[0] >= 4:
            raise Killed

    with pytest.raises(Killed):
        Trainer(compose_cfg(*o), run).run(on_checkpoint=kill)
    assert AR.carry(arch, cells, limit_mb=1e-4) == []  # over the limit: stays behind
    assert "not carried" in capsys.readouterr().out
    dest = arch / "unfinished" / "baseline" / "sac" / "seed_0.tar.xz"
    assert AR.carry(arch, cells) == [dest]
    with tarfile.open(dest) as tar:
        names = sorted(tar.getnames())
    assert {"checkpoint/agent.pt", "checkpoint/buffer.npz", "checkpoint/trainer.json", "eval.csv"} <= set(names)
    assert AR.carry(arch, cells) == []  # not newer than its copy
    shutil.rmtree(root)  # the machine is lost
    assert AR.restore_unfinished(arch, cells) == [run]
    assert AR.restore_unfinished(arch, cells) == []  # a run that has its checkpoint keeps it
    assert AR.carry(arch, cells) == []  # restored files are as old as their archive
    resumed = Trainer(compose_cfg(*o), run).run()
    assert [(r["test_return"], r["steps"], r["won"]) for r in resumed] == [(r["test_return"], r["steps"], r["won"]) for r in ref]
    assert AR.carry(arch, cells) == [] and not dest.exists()
    assert "deleted" in capsys.readouterr().out


def test_carry_never_mixes_two_checkpoints(tmp_path, monkeypatch):
    """A checkpoint replaced while it is read (trainer.json changes) is read again, and given up
    on (not carried) if it keeps changing."""
    from experiments import archive as AR

    d = tmp_path / "run"
    (d / "checkpoint").mkdir(parents=True)
    (d / "checkpoint" / "trainer.json").write_text("1")
    (d / "checkpoint" / "agent.pt").write_bytes(b"a1")
    files = AR._carry_files(d)
    real = Path.read_bytes
    rewrites = []

    def read_bytes(self):
        data = real(self)
        if self.name == "agent.pt" and len(rewrites) < 1:  # the trainer writes checkpoint 2 meanwhile
            rewrites.append(1)
            (d / "checkpoint" / "agent.pt").write_bytes(b"a2")
            (d / "checkpoint" / "trainer.json").write_text("2")
        return data

    monkeypatch.setattr(AR.time, "sleep", lambda s: None)
    monkeypatch.setattr(Path, "read_bytes", read_bytes)
    assert dict(AR._read_checkpoint(d, files)) == {"checkpoint/agent.pt": b"a2", "checkpoint/trainer.json": b"2"}
    rewrites.clear()

    def always(self):
        data = real(self)
        if self.name == "agent.pt":
            (d / "checkpoint" / "trainer.json").write_text(str(len(rewrites)))
            rewrites.append(1)
        return data

    monkeypatch.setattr(Path, "read_bytes", always)
    assert AR._read_checkpoint(d, files) is None


def test_carry_takes_a_finished_trial_of_an_unfinished_cell_as_its_outputs(tmp_path):
    """CFD trials finish one by one: a finished seed is carried as its results (not sent back to
    its last carried checkpoint by a lost machine), restored as finished, and deleted with the
    rest once the cell is finished."""
    from experiments import archive as AR

    cell, arch = tmp_path / "root" / "cfd" / "ddpg", tmp_path / "arch"
    s0, s1 = cell / "seed_0", cell / "seed_1"
    for d in (s0, s1):
        (d / "checkpoint").mkdir(parents=True)
        (d / "checkpoint" / "trainer.json").write_text('{"episode": 140}')
        (d / "eval.csv").write_text("episode,eval_return\n0,39.43970710779651\n")
    cells = {("cfd", "ddpg"): (cell, [s0 / "results.json", s1 / "results.json"])}
    assert len(AR.carry(arch, cells)) == 2  # both unfinished: their checkpoints
    (s0 / "results.json").write_text('{"won": true, "test_return": 109.03903224586946}')
    (s0 / "test_trajectory.csv").write_text("t,x\n0,0.0\n")
    dest0 = AR.unfinished_archive(arch, "cfd", "ddpg", "seed_0")
    os.utime(dest0, (time.time() - 60, time.time() - 60))  # the checkpoint was carried a while before
    assert AR.carry(arch, cells) == [dest0]
    with tarfile.open(dest0) as tar:
        assert sorted(tar.getnames()) == ["eval.csv", "results.json", "test_trajectory.csv"]
    assert AR.carry(arch, cells) == []  # not newer than its copy
    shutil.rmtree(tmp_path / "root")  # the machine is lost
    assert AR.restore_unfinished(arch, cells) == [s0, s1]
    assert json.loads((s0 / "results.json").read_text())["test_return"] == 109.03903224586946
    assert not (s0 / "checkpoint").exists() and (s1 / "checkpoint" / "trainer.json").exists()
    assert not AR.finished(cells[("cfd", "ddpg")][1])
    (s1 / "results.json").write_text('{"won": true}')
    assert AR.carry(arch, cells) == [] and not dest0.exists()  # the cell is finished: copies deleted
    assert not AR.unfinished_archive(arch, "cfd", "ddpg", "seed_1").exists()
    # the two seeds archived as a cell, then a command with three: the archived ones are not carried
    assert AR.archive_finished(arch, cells) == [AR.cell_archive(arch, "cfd", "ddpg")]
    three = {("cfd", "ddpg"): (cell, [s0 / "results.json", s1 / "results.json", cell / "seed_2" / "results.json"])}
    assert AR.carry(arch, three) == []
    # a root where seed 1 was resumed from its carried checkpoint: the archive's finished trial wins
    (s1 / "results.json").unlink()
    (s1 / "eval.csv").write_text("episode,eval_return\n")
    assert AR.restore(arch, cells) == [("cfd", "ddpg")]
    assert (s1 / "results.json").exists() and (s1 / "eval.csv").read_text().count("\n") == 2


def test_a_cfd_row_runs_as_jobs_of_a_few_seeds_in_seed_then_agent_order(tmp_path, monkeypatch):
    """Jobs seeds_A-B of CFD_JOB_MEMBERS seeds (the last one shorter), one process each (an ensemble:
    members=B-A+1, seed=A), the first seeds of every agent first; a finished job is not planned again."""
    monkeypatch.setitem(R.CFD_JOB_MEMBERS, "cfd", 3)
    assert R.cfd_jobs("cfd", 7) == [(0, 2), (3, 5), (6, 6)]
    cmds = R.cfd_plan(["table4"], tmp_path, seeds=7, cfd=True, presets=["cfd"])
    assert [(c.agents[0], c.seeds) for c in cmds[:4]] == [("ddpg", [0, 1, 2]), ("td3", [0, 1, 2]), ("sac", [0, 1, 2]),
                                                          ("ddpg", [3, 4, 5])]
    assert len(cmds) == 9 and cmds[-1].seeds == [6]
    c = cmds[1]
    assert c.job == tmp_path.resolve() / "cfd" / "td3" / "seeds_0-2"
    assert "members=3" in c.argv and "seed=0" in c.argv and f"hydra.run.dir={c.job}" in c.argv and "-m" not in c.argv[3:]
    res = R.expected_results(tmp_path.resolve(), "cfd", "td3", 7, False)
    assert res[4] == c.job.parent / "seeds_3-5" / "member_01" / "results.json"
    assert res[6] == c.job.parent / "seeds_6-6" / "results.json"  # a job of one seed: no member_XX
    for s in range(3):
        fake_trial(c.job / f"member_{s:02d}", "baseline", "td3", s, True)
    again = R.cfd_plan(["table4"], tmp_path, seeds=7, cfd=True, presets=["cfd"])
    assert len(again) == 8 and ("td3", [0, 1, 2]) not in [(x.agents[0], x.seeds) for x in again]


def test_a_deadline_starts_only_the_jobs_that_end_in_time(tmp_path, monkeypatch):
    """--stop-after: jobs start in order while their projected time (trial core-hours x trials x the
    part left) fits; the first that does not, and every later one, wait; the plan says so."""
    monkeypatch.setitem(R.CFD_JOB_MEMBERS, "cfd", 2)
    monkeypatch.setitem(R.CFD_TRIAL_CORE_H, "cfd", 0.5)  # a job of 2: 1 h on its core
    cmds = R.cfd_plan(["table4"], tmp_path, seeds=4, cfd=True, presets=["cfd"])
    assert len(cmds) == 6
    log = []
    R.execute_jobs(cmds, slots=2, deadline=time.time() + 2.5 * 3600, root=tmp_path, dry_run=True, log=log.append)
    started = [x for x in log if x.startswith("[slot")]
    assert len(started) == 4  # two slots x two 1-h jobs fit in 2.5 h, the fifth would end after
    assert any(x.startswith("not started: td3 seeds 2-3 and the 1 job(s) after it") for x in log)
    assert log[-1].startswith("left for a later command: 2 job(s) (td3 2-3, sac 2-3)")
    # half of a job done (its checkpointed eval.csv): the part left counts
    for e in range(2):
        d = cmds[0].job / f"member_{e:02d}"
        d.mkdir(parents=True)
        (d / "eval.csv").write_text("episode\n" + "".join(f"{i}\n" for i in range(250)))
    assert R.job_progress(cmds[0]) == 0.5
    log = []
    R.execute_jobs(cmds[:1], slots=1, deadline=time.time() + 0.6 * 3600, root=tmp_path, dry_run=True, log=log.append)
    assert log[0].startswith("[slot 0] ddpg seeds 0-1 (projected 0.50 h)")


def test_a_deadline_stops_running_jobs_and_says_what_is_left(tmp_path, monkeypatch):
    """At the deadline the running jobs get SIGTERM (a trainer then keeps its last checkpoint); the
    jobs not run are listed for the next command."""
    monkeypatch.setitem(R.CFD_TRIAL_CORE_H, "cfd", 1e-5)  # projected to end long before the deadline
    script = "import signal, sys, time\nsignal.signal(signal.SIGTERM, lambda *a: sys.exit(143))\ntime.sleep(60)\n"
    cmds = [R.Command(["cfd"], [a], [0, 1], [sys.executable, "-c", script], job=tmp_path / a / "seeds_0-1")
            for a in ("ddpg", "td3")]
    log, t0 = [], time.time()
    failed = R.execute_jobs(cmds, slots=1, deadline=time.time() + 1.5, root=None, log=log.append)
    assert time.time() - t0 < 30 and failed == 0
    assert "deadline reached: stopping the running jobs at their last checkpoint" in log
    assert log[-1].startswith("left for a later command: 2 job(s) (ddpg 0-1, td3 0-1)")
    prov = json.loads((tmp_path / "ddpg" / "seeds_0-1" / "provenance.json").read_text())  # the started job's
    assert prov["job"] == {"seeds": [0, 1], "members": 2, "run_dir": "seeds_0-1"} and len(prov["starts"]) == 1
    assert {"commit", "cpu", "torch", "solver_version", "uncommitted"} <= set(prov)
    assert not (tmp_path / "td3" / "seeds_0-1" / "provenance.json").exists()  # never started


def test_cfd_status_projects_the_core_hours_to_go(tmp_path, monkeypatch):
    monkeypatch.setitem(R.CFD_JOB_MEMBERS, "cfd", 2)
    monkeypatch.setitem(R.CFD_TRIAL_CORE_H, "cfd", 0.5)
    text = R.cfd_status(["table4"], tmp_path, seeds=4, presets=["cfd"])
    assert "ddpg 0/4, td3 0/4, sac 0/4 finished; 6 job(s) to go, projected 6.0 core-hours (0.50 per trial: planning" in text
    job = tmp_path / "cfd" / "sac" / "seeds_0-1"  # a finished job, 3600 s on its core for 2 trials
    for e in range(2):
        fake_trial(job / f"member_{e:02d}", "baseline", "sac", e, True)
        res = json.loads((job / f"member_{e:02d}" / "results.json").read_text())
        (job / f"member_{e:02d}" / "results.json").write_text(json.dumps({**res, "wall_time": 3600.0}))
    text = R.cfd_status(["table4"], tmp_path, seeds=4, presets=["cfd"])
    assert "sac 2/4 finished; 5 job(s) to go, projected 5.0 core-hours (0.50 per trial: median of 1 finished job(s) here)" in text


@pytest.mark.parametrize("text, seconds", [("2.3h", 8280.0), ("90m", 5400.0), ("5400s", 5400.0), ("60", 60.0)])
def test_stop_after_takes_hours_minutes_or_seconds(text, seconds):
    assert R.parse_duration(text) == seconds


@pytest.mark.parametrize("bad", ["", "h", "-1h", "0", "soon"])
def test_stop_after_refuses_what_is_not_a_duration(bad, capsys):
    with pytest.raises(SystemExit):
        R.main(["table4", "--cfd", "--dry-run", "--stop-after", bad])
    assert "--stop-after" in capsys.readouterr().err
    with pytest.raises(ValueError, match="a positive duration such as 2.3h, 90m or 5400s"):
        R.parse_duration(bad)


def test_carry_takes_a_finished_job_of_an_unfinished_cfd_cell_as_its_outputs(tmp_path):
    """A job of two seeds (seeds_0-1, members member_00, member_01): its checkpoint is carried while
    it runs (from the job's directory), its members' outputs once it has finished, and a lost
    machine gets them back as finished."""
    from experiments import archive as AR

    cell, arch = tmp_path / "root" / "cfd" / "ddpg", tmp_path / "arch"
    j0, j1 = cell / "seeds_0-1", cell / "seeds_2-3"
    results = [j / f"member_{e:02d}" / "results.json" for j in (j0, j1) for e in range(2)]
    for j in (j0, j1):
        (j / "checkpoint").mkdir(parents=True)
        (j / "checkpoint" / "trainer.json").write_text('{"episode": 140}')
        for e in range(2):
            (j / f"member_{e:02d}").mkdir()
            (j / f"member_{e:02d}" / "eval.csv").write_text("episode,eval_return\n0,39.4\n")
    cells = {("cfd", "ddpg"): (cell, results)}
    written = AR.carry(arch, cells)
    assert sorted(p.name for p in written) == ["seeds_0-1.tar.xz", "seeds_2-3.tar.xz"]
    with tarfile.open(AR.unfinished_archive(arch, "cfd", "ddpg", "seeds_0-1")) as tar:
        assert "checkpoint/trainer.json" in tar.getnames() and "member_01/eval.csv" in tar.getnames()
    for e in range(2):  # the first job finishes
        (j0 / f"member_{e:02d}" / "results.json").write_text('{"won": true}')
    dest = AR.unfinished_archive(arch, "cfd", "ddpg", "seeds_0-1")
    os.utime(dest, (time.time() - 60, time.time() - 60))
    assert AR.carry(arch, cells) == [dest]
    with tarfile.open(dest) as tar:
        assert sorted(tar.getnames()) == ["member_00/eval.csv", "member_00/results.json", "member_01/eval.csv",
                                          "member_01/results.json"]
    shutil.rmtree(tmp_path / "root")  # the machine is lost
    assert AR.restore_unfinished(arch, cells) == [j0, j1]
    assert (j0 / "member_01" / "results.json").exists() and (j1 / "checkpoint" / "trainer.json").exists()


def test_a_job_carried_to_a_fresh_machine_keeps_its_earlier_starts(tmp_path):
    """provenance.json travels with the carried checkpoint, so the start on the next machine is added
    to the job's starts instead of replacing them; a provenance file that is not one is kept aside."""
    from experiments import archive as AR
    from experiments.jobs import Command, write_job_provenance

    cell, arch = tmp_path / "root" / "cfd" / "ddpg", tmp_path / "arch"
    job = cell / "seeds_0-1"
    cmd = Command(["cfd"], ["ddpg"], [0, 1], [], job=job)
    write_job_provenance(cmd)
    first = json.loads((job / "provenance.json").read_text())["starts"]
    assert len(first) == 1 and {"commit", "cpu", "cpu_family", "started", "uncommitted"} == set(first[0])
    assert re.fullmatch(r".+, torch \w+", first[0]["cpu_family"])  # e.g. AuthenticAMD family 25 model 1, torch AVX2
    (job / "checkpoint").mkdir()
    (job / "checkpoint" / "trainer.json").write_text('{"episode": 140}')
    for e in range(2):
        (job / f"member_{e:02d}").mkdir()
        (job / f"member_{e:02d}" / "eval.csv").write_text("episode,eval_return\n0,39.4\n")
    cells = {("cfd", "ddpg"): (cell, [job / f"member_{e:02d}" / "results.json" for e in range(2)])}
    [dest] = AR.carry(arch, cells)
    with tarfile.open(dest) as tar:
        assert "provenance.json" in tar.getnames()
    shutil.rmtree(tmp_path / "root")  # the machine is lost
    assert AR.restore_unfinished(arch, cells) == [job]
    write_job_provenance(cmd)  # the job starts again on the fresh machine
    starts = json.loads((job / "provenance.json").read_text())["starts"]
    assert len(starts) == 2 and starts[0] == first[0]
    (job / "provenance.json").write_text('{"starts": 3}')  # not a job's provenance: kept aside, said, not used
    log = []
    write_job_provenance(cmd, log.append)
    assert (job / "provenance.json.unreadable").read_text() == '{"starts": 3}'
    assert len(log) == 1 and "provenance.json" in log[0] and "'starts' is not a list of mappings" in log[0]
    assert len(json.loads((job / "provenance.json").read_text())["starts"]) == 1


def test_carry_limit_needs_archive(tmp_path):
    with pytest.raises(SystemExit):
        R.main(["table2", "--status", "--root", str(tmp_path), "--carry-limit", "4"])
    with pytest.raises(SystemExit):
        R.main(["table2", "--status", "--root", str(tmp_path), "--archive", str(tmp_path / "a"), "--carry-limit", "-1"])


def test_archive_rounds_csv_floats_only():
    from experiments import archive as AR

    text = "episode,steps,eval_return,name\n0,115,84.21136924371025,a.b\n1,230,nan,1e-05\n"
    assert AR.round_csv(text) == "episode,steps,eval_return,name\n0,115,84.21137,a.b\n1,230,nan,1e-05\n"
    assert AR.round_csv("x\n-0.00019974233270855\n", 3) == "x\n-0.0002\n"


def test_archive_refuses_paths_outside_the_cell(tmp_path):
    import io
    import tarfile

    from experiments import archive as AR

    bad = tmp_path / "bad.tar.gz"
    with tarfile.open(bad, "w:gz") as tar:
        info = tarfile.TarInfo("../escape.txt")
        info.size = 2
        tar.addfile(info, io.BytesIO(b"hi"))
    with pytest.raises(ValueError, match="refusing"):
        AR.unpack(bad, tmp_path / "cell")
    assert not (tmp_path / "escape.txt").exists()


def test_archive_refuses_what_unpacks_too_large_or_is_not_an_archive_and_writes_nothing(tmp_path):
    import io
    import tarfile

    from aerorl.errors import FileFormatError
    from experiments import archive as AR

    big = tmp_path / "big.tar.gz"
    with tarfile.open(big, "w:gz") as tar:
        for name, n in (("seed_0/results.json", 100), ("seed_0/eval.csv", 3000)):
            info = tarfile.TarInfo(name)
            info.size = n
            tar.addfile(info, io.BytesIO(b"x" * n))
    with pytest.raises(FileFormatError, match="more than the limit of 2048") as err:
        AR.unpack(big, tmp_path / "cell", max_bytes=2048)
    assert str(big) in str(err.value)
    assert not (tmp_path / "cell").exists()  # checked before anything is written
    assert len(AR.unpack(big, tmp_path / "cell", max_bytes=4096)) == 2
    junk = tmp_path / "junk.tar.xz"
    junk.write_bytes(b"\xfd7zXZ\x00 not really")
    with pytest.raises(FileFormatError, match="not a readable archive"):
        AR.unpack(junk, tmp_path / "cell2")


def test_analysis_keeps_earlier_rows_of_lost_cells(tmp_path):
    """--keep-rows: a cell whose runs are gone keeps its published row (marked †); cells with
    runs are recomputed; without the flag the lost cell reads 'not run'."""
    make_synthetic(tmp_path / "runs")
    out = tmp_path / "out"
    first = {(r["preset"], r["agent"]): r for r in REP.analyse("table2", [tmp_path / "runs"], out, figures=False, n_boot=50)["rows"]}
    import shutil

    shutil.rmtree(tmp_path / "runs" / "singles")  # rb_500/ddpg lost
    fake_trial(tmp_path / "runs" / "new" / "member_00", "p_80", "sac", 0, True)  # a new cell
    rows = {(r["preset"], r["agent"]): r for r in REP.analyse("table2", [tmp_path / "runs"], out, figures=False, n_boot=50,
                                                          keep=True)["rows"]}
    assert rows[("rb_500", "ddpg")]["kept"] and rows[("rb_500", "ddpg")]["won"] == first[("rb_500", "ddpg")]["won"] == 20
    assert rows[("p_80", "sac")]["n"] == 1 and not rows[("p_80", "sac")].get("kept")
    assert not rows[("baseline", "td3")].get("kept") and rows[("baseline", "td3")]["won"] == 15
    md = (out / "table2.md").read_text()
    assert "20/20 †" in md and "1 rows are kept" in md
    assert "† rows are in the won/n heat map" not in md  # no figure drawn, none captioned
    saved = json.loads((out / "table2.json").read_text())
    # the reliability of the earlier analysis (when rb_500/ddpg's trials existed) is carried beside the
    # new one; each leaves out the settings that not every agent has run
    assert saved["earlier_reliability"]["left_out"] == ["rb_500"] and saved["reliability"]["left_out"] == ["p_80"]
    assert saved["earlier_reliability"]["agents"]["ddpg"]["trials"] == saved["reliability"]["agents"]["ddpg"]["trials"] == 20
    assert "Reliability of the earlier analysis" in md
    drawn = REP.analyse("table2", [tmp_path / "runs"], out, figures=True, n_boot=50, keep=True)
    assert any(Path(f).name == "table2_learning_curves.png" for f in drawn["figures"])
    caption = "the † rows are in the won/n heat map, which reads the rows, and in no other figure"
    assert caption in (out / "table2.md").read_text()
    listed = [line for line in (out / "table2.md").read_text().splitlines() if line.startswith("- [table2_")]
    REP.analyse("table2", [tmp_path / "runs"], out, figures=False, n_boot=50, keep=True)  # figures kept as drawn
    md = (out / "table2.md").read_text()
    assert caption in md and [line for line in md.splitlines() if line.startswith("- [table2_")] == listed
    again = {(r["preset"], r["agent"]): r for r in REP.analyse("table2", [tmp_path / "runs"], out, figures=False, n_boot=50)["rows"]}
    assert again[("rb_500", "ddpg")]["n"] == 0 and "†" not in (out / "table2.md").read_text()
    assert "earlier_reliability" not in json.loads((out / "table2.json").read_text())


def test_summary_takes_the_kept_rows_of_each_table(tmp_path):
    """Figure 15's summary over every setting: given the tables' rows (with the rows kept for lost
    cells) it shows them; from the trials alone a lost cell reads 'not run'."""
    make_synthetic(tmp_path / "runs")
    out = tmp_path / "out"
    REP.analyse("table2", [tmp_path / "runs"], out, figures=False, n_boot=50)
    import shutil

    shutil.rmtree(tmp_path / "runs" / "singles")  # rb_500/ddpg lost
    rows = REP.analyse("table2", [tmp_path / "runs"], out, figures=False, n_boot=50, keep=True)["rows"]
    with_kept = REP.analyse_summary([tmp_path / "runs"], out, tables=("table2",), n_boot=50,
                                  table_rows_by_name={"table2": rows})
    cell = {(r["preset"], r["agent"]): r for r in with_kept["rows"]}
    assert cell[("rb_500", "ddpg")]["won"] == 20 and cell[("rb_500", "ddpg")]["kept"]
    assert cell[("baseline", "td3")]["won"] == 15
    assert (out / "figures" / "summary_wins.png").stat().st_size > 0
    assert "20/20 †" in (out / "summary.md").read_text()
    with open(out / "summary.csv") as f:
        got = {(r["preset"], r["agent"]): r["won"] for r in csv.DictReader(f)}
    assert got[("rb_500", "ddpg")] == "20"
    # every trial of the summary's reliability statistics is still under the roots
    assert with_kept["reliability"]["agents"]["ddpg"]["trials"] == 20
    # the overall verdict leaves out the kept row (its trials are not archived)
    v = json.loads((out / "summary.json").read_text())["verdict"]
    assert v["left_out"] == ["RB^{500}/ddpg †"] and v["cells"] == 3 and (v["won"], v["trials"]) == (53, 60)
    assert "## Overall verdict" in (out / "summary.md").read_text()
    alone = {(r["preset"], r["agent"]): r for r in REP.analyse_summary([tmp_path / "runs"], out, tables=("table2",),
                                                                     n_boot=50)["rows"]}
    assert alone[("rb_500", "ddpg")]["n"] == 0


def test_verdict_over_the_cells(tmp_path):
    """The overall verdict of the synthetic runs: baseline 19/20, 19/20, 15/20 against the paper's
    19, 20 and 19; rb_500/ddpg 20/20 against 9/20. Sums and pooled odds ratio by hand."""
    from experiments import stats as S2

    make_synthetic(tmp_path)
    rows = T.table_rows(RUNS.collect(tmp_path), "table2")
    v = T.verdict(rows, draws=2000, seed=3)
    assert v["cells"] == 4 and (v["won"], v["paper_won"]) == (73, 67) and v["flagged"] == 1
    cells = [(19, 20, 19, 20), (19, 20, 20, 20), (15, 20, 19, 20), (20, 20, 9, 20)]
    x2 = sum(S2.pearson_x2(k1, n1, n2, k1 + k2) for k1, n1, k2, n2 in cells)
    assert v["x2"] == pytest.approx(x2) and (v["draws"], v["seed"]) == (2000, 3)
    # Mantel-Haenszel: sum a d / n over sum b c / n, n = 40
    num = (19 * 1 + 19 * 0 + 15 * 1 + 20 * 11) / 40
    den = (1 * 19 + 1 * 20 + 5 * 19 + 0 * 9) / 40
    assert v["mh_or"] == pytest.approx(num / den)
    holm = {(c["preset"], c["agent"]): c["holm_p"] for c in v["per_cell"]}
    assert holm[("rb_500", "ddpg")] == pytest.approx(min(1.0, 4 * S2.fisher_p(20, 20, 9, 20)))
    assert v["power"]["0.85 vs 1"] == pytest.approx(0.170, abs=0.001)


def test_wins_grid_one_line_per_setting_and_metric(tmp_path):
    """The won/n heat map of a table with several metrics (Table B1: six ood targets) has a line
    per (setting, metric); one metric picked, a line per setting; kept rows carry their †."""
    d = tmp_path / "bvar_lo" / "ddpg" / "member_00"
    fake_trial(d, "bvar_lo", "ddpg", 0, True,
               tests={"ood": {"won": 6, "total": 6, "all_won": True, "mean_return": 50.0, "returns": [50.0] * 6,
                              "won_each": [True, False, True, False, True, False]}})
    from experiments import figures as F

    rows = T.table_rows(RUNS.collect(tmp_path), "tableB1", ["bvar_lo", "bvar_cfd"])
    labels, ours, paper, txt_o, txt_p = F.wins_grid(rows)
    assert len(labels) == 12 and labels[0].endswith(" y=+0.4c") and labels[5].endswith(" y=-0.8c")
    j = list(F.AGENTS).index("ddpg")
    np.testing.assert_array_equal(ours[:6, j], [1, 0, 1, 0, 1, 0])
    assert np.isnan(ours[6:, j]).all() and np.isnan(ours[:, list(F.AGENTS).index("sac")]).all()
    assert txt_p[0][j] == "18/20" and paper[0, j] == 0.9  # the paper's Table B1, DDPG at y = +0.4c
    assert txt_o[1][j].startswith("0/1")
    labels1, ours1, *_ = F.wins_grid(rows, metric="won_ood_y=-0.6c")
    assert len(labels1) == 2 and " y=" not in labels1[0] and ours1[0, j] == 0
    rows[0] = {**rows[0], "kept": True}
    assert F.wins_grid(rows)[3][0][j].endswith("†")
    assert F.wins_heatmap(rows, tmp_path / "wins").stat().st_size > 0


def _write_trajectories(d: Path, episodes):
    """test_trajectory.csv with, per (set, target index), two states and one action."""
    with open(d / "test_trajectory.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["set", "target", "target_x", "target_y", "step", "x", "y", "u", "v", "beta", "action"])
        for name, j, action in episodes:
            w.writerow([name, j, -0.02, 0.002, 0, 0.0, 0.0, -10.0, 0.0, 0.0, action])
            w.writerow([name, j, -0.02, 0.002, 1, -0.02, 0.002, -9.0, 0.0, 0.01, "nan"])


def test_task_comparison_flies_task_2_policies_to_task_1_target(tmp_path):
    """Figure 19: a Task 2 trial counts as a winner on the 'fixed' set by that set's outcome, not by its
    verdict on the evaluation points; the baseline's by its verdict; a setting without the set is left out."""
    from experiments import figures as F

    four = {"won": 4, "total": 4, "all_won": True, "mean_return": 90.0, "returns": [90.0] * 4, "won_each": [True] * 4}
    for s, (won_fixed, action) in enumerate(((True, 0.5), (False, -0.5))):  # both won eval4
        d = tmp_path / "bvar_lo" / "sac" / f"member_{s:02d}"
        fake_trial(d, "bvar_lo", "sac", s, True, tests={"eval4": four, "fixed": {
            "won": int(won_fixed), "total": 1, "all_won": won_fixed, "mean_return": 1.0, "returns": [1.0],
            "won_each": [won_fixed]}}, test_set="eval4")
        _write_trajectories(d, [("eval4", j, 0.0) for j in range(4)] + [("fixed", 0, action)])
    for s, won in enumerate((True, False)):
        d = tmp_path / "baseline" / "ddpg" / f"member_{s:02d}"
        fake_trial(d, "baseline", "ddpg", s, won)
        _write_trajectories(d, [("fixed", 0, -0.9 if won else 0.9)])
    fake_trial(tmp_path / "rb_500" / "sac" / "member_00", "rb_500", "sac", 0, True)  # no trajectories
    trials = RUNS.collect(tmp_path)
    bvar = [t for t in trials if t.preset == "bvar_lo"]
    base = [t for t in trials if t.preset == "baseline"]
    mid, dens, n = F.action_densities(bvar, "fixed")["sac"]
    assert n == 1 and mid[np.argmax(dens)] == pytest.approx(0.5, abs=0.03)  # the one that reached B
    assert F.action_densities(bvar, "fixed", winners_only=False)["sac"][2] == 2
    assert F.action_densities(bvar)["sac"][2] == 2  # on their own (eval4) both won
    mid, dens, n = F.action_densities(base)["ddpg"]
    assert n == 1 and mid[np.argmax(dens)] == pytest.approx(-0.9, abs=0.03) and "sac" not in F.action_densities(base)
    assert [w for _, w, _ in F._episodes(bvar, "fixed")] == [True, False]
    out = F.task_comparison(trials, ["baseline", "rb_500", "bvar_lo"], tmp_path / "fig19")
    assert out.stat().st_size > 1000 and not out.with_suffix(".pdf").exists()
    assert F.task_comparison(trials, ["rb_500"], tmp_path / "none") is None


def test_noise_robustness_retests_every_member(compose_cfg, tmp_path):
    """experiments.noise_robustness: each member's final policy re-tested on many noisy episodes;
    without noise every episode is the same (fraction 0 or 1); the clipped mode bounds the pitch
    rate the physics sees; bad modes are refused."""
    from aerorl.trainer import Trainer
    from experiments import noise_robustness as N

    cfg = compose_cfg("+experiment=sigma_050", "episodes=2", "warmup_episodes=1", "progress=false", "members=2")
    Trainer(cfg, tmp_path).run()
    ms = N.members(tmp_path)
    assert [m.name for m in ms] == ["member_00", "member_01"]
    for m in ms:
        assert N.win_fraction(m, 20, "none") in (0.0, 1.0)
        f = N.win_fraction(m, 20, "trained", seed=3)
        assert 0.0 <= f <= 1.0 and f == N.win_fraction(m, 20, "trained", seed=3)  # seeded
    with pytest.raises(ValueError, match="mode"):
        N.win_fraction(ms[0], 5, "loud")
    assert N.main([str(tmp_path), "--modes", "loud"]) == 2

    class Recorder:
        def advance(self, beta_dot, mask=None):
            self.seen = np.array(beta_dot)

    rec = N.clip_pitch_rate(Recorder(), 2.0)
    rec.advance(np.array([-5.0, 1.5, 3.0]))
    np.testing.assert_array_equal(rec.seen, [-2.0, 1.5, 2.0])


def test_a_killed_study_stops_every_parallel_run_at_a_checkpoint(tmp_path, running):
    import signal
    import subprocess

    root = tmp_path / "s"
    argv = [sys.executable, "-m", "experiments.reproduce", "table2", "--presets", "nn_2x8", "--agents", "sac,td3",
            "--seeds", "2", "--episodes", "400", "--launcher", "joblib", "--jobs", "2", "--root", str(root),
            "--no-analyse", "--override", "checkpoint_every=1000"]  # no periodic checkpoint before the end
    p = subprocess.Popen(argv, cwd=R.ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    runs = [root / "nn_2x8" / a for a in ("sac", "td3")]
    group = None
    try:
        deadline = time.time() + 300
        while not all((d / "member_01" / "tb").exists() for d in runs):  # both workers have started training
            assert p.poll() is None and time.time() < deadline, p.stdout.read()
            time.sleep(0.2)
        time.sleep(3.0)  # tb/ is made at the start (the config as text): give each worker time to end an episode
        assert p.poll() is None, p.stdout.read()  # 400 episodes take far longer
        group = os.getpgid(running(f"hydra.sweep.dir={root}")[0])  # the multirun's own process group
        assert group != os.getpgid(0)
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 128 + signal.SIGTERM, out
        assert "stopped by SIGTERM" in out
        with pytest.raises(ProcessLookupError):  # nothing of the multirun is left
            os.killpg(group, 0)
        for d in runs:  # each trainer wrote its checkpoint before it went
            meta = json.loads((d / "checkpoint" / "trainer.json").read_text())
            assert min(len(h) for h in meta["history"]) < 400 and not (d / "member_00" / "results.json").exists()
    finally:  # a failed test leaves no training behind
        for pid in running(str(root)):
            os.kill(pid, signal.SIGKILL)
        if p.poll() is None:
            p.kill()


def test_archive_records_provenance_and_reports_unknown_where_absent(tmp_path):
    """A cell archived now records commit, CPU, torch, date and wall time beside its archive; one
    archived before has none, and the generated table says 'unknown' (nothing reconstructed)."""
    from experiments import archive as AR

    make_synthetic(tmp_path / "runs")
    cell = tmp_path / "runs" / "mr" / "agent=sac,members=20"
    results = sorted(cell.glob("member_*/results.json"))
    archive = tmp_path / "archive"
    AR.archive_finished(archive, {("baseline", "sac"): (cell, results)})
    prov = AR.read_provenance(archive, "baseline", "sac")
    assert set(prov) == set(AR.PROVENANCE_KEYS) and prov["wall_time_s"] == 1.0  # fake trials record 1 s
    assert len(prov["date"]) == 10 and prov["torch"] != "unknown"
    AR.pack(cell, results, AR.cell_archive(archive, "baseline", "ddpg"))  # an older archive: no provenance
    assert set(AR.read_provenance(archive, "baseline", "ddpg").values()) == {"unknown"}
    md = REP.provenance_table(archive, [("baseline", "sac"), ("baseline", "ddpg"), ("rb_500", "sac")],
                              RUNS.collect(tmp_path / "runs"), tmp_path).read_text()
    assert f"| Baseline | sac | 20 | {prov['commit']} |" in md
    assert "| Baseline | ddpg | 20 | unknown | unknown | unknown | unknown | 1 |" in md  # wall time from results.json
    assert "rb_500" not in md and "RB^{500}" not in md  # not archived


def test_compacting_an_archive_keeps_whole_sets_and_each_targets_first_row(tmp_path):
    """A Task 2 cell's archive keeps every row of the sets its figures draw and, of the others, one
    row per target (the target map reads its position); the other files stay byte for byte."""
    import io

    from experiments.archive import compact_trajectories

    header = "set,target,target_x,target_y,step,x,y,u,v,beta,action\n"
    rows = [f"{s},{j},-0.015,0.001,{k},{-(k + 1)},0,-10,0,0,0.5\n" for s, n in (("eval4", 2), ("random100", 3))
            for j in range(n) for k in range(3)]
    dest = tmp_path / "sac.tar.xz"
    with tarfile.open(dest, "w:xz") as tar:
        for name, data in (("config.yaml", b"a: 1\n"), ("member_00/test_trajectory.csv", (header + "".join(rows)).encode())):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    assert compact_trajectories(dest, whole=("eval4",))
    with tarfile.open(dest, "r:xz") as tar:
        text = tar.extractfile("member_00/test_trajectory.csv").read().decode()
        assert tar.extractfile("config.yaml").read() == b"a: 1\n"
    lines = text.splitlines(keepends=True)
    assert lines[0] == header and lines[1:7] == rows[:6]  # eval4: both targets, every step
    assert [x.split(",")[:2] + [x.split(",")[4]] for x in lines[7:]] == [["random100", str(j), "0"] for j in range(3)]
    assert not compact_trajectories(dest, whole=("eval4",))  # nothing left to drop: the archive is not rewritten
    assert compact_trajectories(dest, whole=("eval4",), targets=False)  # a transfer source: the other sets dropped
    with tarfile.open(dest, "r:xz") as tar:
        assert tar.extractfile("member_00/test_trajectory.csv").read().decode().splitlines(keepends=True) == [header] + rows[:6]


def _cfd_trial(d: Path, agent: str, seed: int, grid: str | None, solver: int | None):
    fake_trial(d, "baseline", agent, seed, True, env="cfd")
    res = json.loads((d / "results.json").read_text())
    res["episodes"] = 500
    if grid is not None:
        res["settings"]["cfd_grid"] = grid
    (d / "results.json").write_text(json.dumps(res))
    if solver is not None:
        (d.parent / "provenance.json").write_text(json.dumps({"solver_version": solver}))


def test_a_cfd_row_says_which_solver_and_grid_each_trial_used(tmp_path):
    from experiments import figures as F

    for s in range(2):  # a job of the campaign (its provenance names solver 2), and a first-generation trial
        _cfd_trial(tmp_path / "cfd" / "sac" / "seeds_0-1" / f"member_{s:02d}", "sac", s, "c50", 2)
    _cfd_trial(tmp_path / "old" / "ddpg" / "seed_0", "ddpg", 0, None, None)
    trials = RUNS.collect(tmp_path)
    assert sorted((t.preset, t.physics()) for t in trials) == [
        ("cfd", "solver 2, grid c50"), ("cfd", "solver 2, grid c50"), ("cfd", "solver not recorded, grid not recorded")]
    rows = T.table_rows(trials, "table4", presets=["baseline", "cfd"])
    cfd = {r["agent"]: r["cfd_physics"] for r in rows if r["preset"] == "cfd"}
    assert cfd == {"sac": "solver 2, grid c50: 2", "ddpg": "solver not recorded, grid not recorded: 1", "td3": "-"}
    assert all("cfd_physics" not in r for r in rows if r["preset"] == "baseline")
    text = REP.markdown(rows, "table4")
    assert "| CFD (solver 2, grid c50: 2) | sac |" in text and "| CFD | td3 | not run |" in text
    T.write_csv(rows, tmp_path / "t.csv")
    header = (tmp_path / "t.csv").read_text().splitlines()[0]
    assert header.endswith(",kept,cfd_physics")
    T.write_csv([r for r in rows if r["preset"] == "baseline"], tmp_path / "lo.csv")
    assert (tmp_path / "lo.csv").read_text().splitlines()[0].endswith(",kept")  # a low-order table: no such column
    labels = F.wins_grid(rows)[0]
    assert labels == ["Baseline", "CFD (solver not recorded, grid not recorded / solver 2, grid c50)"]  # rows in agent order
    # a row kept from an earlier analysis that did not record them says so
    prev = {"rows": [{**r, "n": 2, "won": 2} for r in rows if r["preset"] == "cfd" and r["agent"] == "td3"]}
    for r in prev["rows"]:
        r.pop("cfd_physics")
    fresh = T.table_rows([t for t in trials if t.agent != "td3"], "table4", presets=["cfd"])
    T.keep_earlier_rows(fresh, prev)
    assert [r["cfd_physics"] for r in fresh if r["agent"] == "td3"] == [T.EARLIER_CFD]


def test_jobs_stopped_by_a_signal_still_have_their_checkpoints_carried(tmp_path, monkeypatch):
    """A signal to the command (the end of a working period) stops its jobs at their checkpoints and
    raises SystemExit; the archive step still runs after them, so the checkpoints are carried."""
    events = []

    def stopped(*a, **k):
        events.append("jobs")
        raise SystemExit(143)

    monkeypatch.setattr(R, "execute_jobs", stopped)
    monkeypatch.setattr(R, "_archive", lambda *a, **k: events.append("archive"))
    with pytest.raises(SystemExit) as got:
        R.main(["table4", "--cfd", "--presets", "cfd", "--agents", "sac", "--seeds", "2", "--root", str(tmp_path / "study"),
                "--archive", str(tmp_path / "archive"), "--no-analyse"])
    assert got.value.code == 143
    assert events == ["archive", "jobs", "archive"]  # cells finished earlier; the jobs; what they kept
