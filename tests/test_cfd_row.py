"""Table 4's CFD row (experiments/cfd_row.py): its report from small synthetic run directories in the
study's layout (jobs seeds_A-B/member_XX, archived as the study archives them), hand-computed Fisher
and Mann-Whitney values, won-after counts, the trials left out, the re-test plan and a tiny re-test,
the in-process replay that takes the solver's vorticity (experiments/cfd_fields.py) against the same
policy flown through a solver server, and the errors on a bad archive."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from aerorl import run_format as rf
from experiments import stats

TINY = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "substeps": 1, "warmup_convective": 0.5,
        "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24, "precision": "float64"}
EPISODES = 500


# ---------------------------------------------------------------------------- synthetic trials
def first_win_history(wins: list[int], episodes: int = EPISODES, steps_per_episode: int = 120) -> list:
    """eval.csv rows: an evaluation after each episode, won at the (0-based) episodes ``wins``."""
    return [(k, steps_per_episode * (k + 1), 80.0, steps_per_episode, 109.0 if k in wins else 90.0, int(k in wins))
            for k in range(episodes)]


def results(agent: str, seed: int, won: bool, ret: float, env: str = "cfd", grid: str | None = "c50",
            episodes: int = EPISODES, members: int = 2, wall: float = 7200.0) -> dict:
    settings = {"hidden_sizes": [32, 32], "batch_size": 64, "buffer_capacity": 500000, "warmup_episodes": 8, "c1": 100.0,
                "c2": 10.0, "dense_reward": "progress", "density_ratio": 30.0, "substeps": 1, "action_noise": 0.0,
                "target": "fixed", "device": "cpu"}
    if grid is not None:
        settings["cfd_grid"] = grid
    return {"won": won, "test_return": ret, "test_set": "fixed",
            "tests": {"fixed": {"won": int(won), "total": 1, "won_each": [won], "all_won": won, "mean_return": ret,
                                "returns": [ret]}},
            "steps": 60000, "episodes": episodes, "wall_time": wall, "seed": seed, "member": 0, "member_seed": seed,
            "members": members, "agent": agent, "env": env, "tested_policy": "final", "best_episode": 1,
            "best_eval_return": 109.0, "settings": settings}


def trajectory(path: Path, won: bool, steps: int = 100) -> None:
    """A test episode from A towards B (-2c, 0.2c), ending on B if ``won``, actions in [-1, 1]."""
    end = np.array([-0.02, 0.002]) if won else np.array([-0.02, 0.004])
    s = np.linspace(0, 1, steps + 1)
    xy = np.outer(s, end)
    acts = np.sin(np.linspace(0, 3, steps))
    paths = [np.column_stack([xy, np.full(steps + 1, -10.0), np.zeros(steps + 1), np.zeros(steps + 1)])]
    rf.write_test_trajectories(path, {"fixed": {"targets": np.array([[-0.02, 0.002]]), "won": np.array([[won]]),
                                                "paths": paths, "actions": [list(acts)]}}, 0)


def job(cell: Path, agent: str, first: int, trials: list, provenance: dict | None = None, cfg: str = "seed: 0\n") -> Path:
    """cell/seeds_A-B with one member per entry of ``trials``: (won, return, winning episodes, extra results keys)."""
    d = cell / f"seeds_{first}-{first + len(trials) - 1}"
    for e, (won, ret, wins, extra) in enumerate(trials):
        m = rf.member_dir(d, e, len(trials))
        m.mkdir(parents=True, exist_ok=True)
        rf.write_results(m / rf.RESULTS, {**results(agent, first + e, won, ret, members=len(trials)), **extra})
        rf.write_eval(m / rf.EVAL, first_win_history(wins))
        trajectory(m / rf.TEST_TRAJECTORY, won)
    (d / rf.CONFIG).write_text(cfg)
    if provenance is not False:
        prov = {"commit": "abc1234", "cpu": "AMD EPYC", "torch": "2.x", "uncommitted": [], "solver_version": 2,
                "job": {"seeds": list(range(first, first + len(trials)))}, "starts": [{}]}
        (d / "provenance.json").write_text(json.dumps({**prov, **(provenance or {})}))
    return d


def pack_cell(cell: Path, dest: Path) -> Path:
    from experiments.archive import pack

    return pack(cell, sorted(cell.rglob(rf.RESULTS)), dest)


def pack_job(d: Path, dest: Path) -> Path:
    """A finished job carried as the study carries it (experiments.archive.carry: RUN_FILES and TRIAL_FILES)."""
    from experiments.archive import RUN_FILES, _tar_files, _trial_files

    files = [d / f for f in RUN_FILES if (d / f).exists()]
    files += [f for t in sorted(p.parent for p in d.rglob(rf.RESULTS)) for f in _trial_files(t)]
    return _tar_files(files, d, dest)


# The SAC row of the synthetic archive: 4 counted trials in two jobs (their first winning
# evaluations after episodes 5, 30, never and 500) and one job whose provenance names another solver.
#   won after 10:  A                              -> 1      first win by 10:  A           -> 1
#   won after 25:  A                              -> 1      first win by 25:  A           -> 1
#   won after 50:  A, B                           -> 2      first win by 50:  A, B        -> 2
#   won after 100: A (B's evaluation 100 lost)    -> 1      first win by 100: A, B        -> 2
#   won after 500: A, B, D                        -> 3      first win by 500: A, B, D     -> 3
A = list(range(4, EPISODES))
B = [k for k in range(29, EPISODES) if k != 99]
C: list = []
D = [EPISODES - 1]


@pytest.fixture
def archive(tmp_path):
    return row_archive(tmp_path)


def row_archive(tmp_path):
    """docs/results/study/archive-like folder: cfd/sac.tar.xz (every SAC trial of 3 jobs), ddpg's first
    job carried in unfinished/ (finished; plus a carried checkpoint of its next job, not a result),
    no TD3; and baseline/sac.tar.xz, an ensemble of 5 low-order members."""
    arch = tmp_path / "archive"
    sac = tmp_path / "runs" / "cfd" / "sac"
    job(sac, "sac", 0, [(True, 109.2, A, {}), (True, 109.0, B, {})])
    job(sac, "sac", 2, [(False, 95.0, C, {}), (True, 108.8, D, {})])
    job(sac, "sac", 4, [(True, 109.5, A, {})], provenance={"solver_version": 1})
    pack_cell(sac, arch / "cfd" / "sac.tar.xz")
    ddpg = tmp_path / "runs" / "cfd" / "ddpg"
    d0 = job(ddpg, "ddpg", 0, [(False, 90.0, C, {}), (False, 91.0, [], {})])
    pack_job(d0, arch / "unfinished" / "cfd" / "ddpg" / "seeds_0-1.tar.xz")
    from experiments.archive import _write_tar

    _write_tar([("checkpoint/trainer.json", b"{}"), ("member_00/eval.csv", b"episode\n")],
               arch / "unfinished" / "cfd" / "ddpg" / "seeds_2-3.tar.xz")
    base = tmp_path / "runs" / "baseline" / "sac"
    base.mkdir(parents=True)
    (base / rf.CONFIG).write_text("seed: 0\nmembers: 5\n")
    # first wins after episodes 40, 45, 50 (steps 4800, 5400, 6000), 700 (past the horizon), never
    for e, wins in enumerate([range(39, 1000), range(44, 1000), range(49, 1000), range(699, 1000), []]):
        m = rf.member_dir(base, e, 5)
        m.mkdir()
        res = results("sac", e, bool(wins), 109.0 if wins else 90.0, env="low_order", grid=None, episodes=1000, members=5,
                      wall=900.0)
        rf.write_results(m / rf.RESULTS, res)
        rf.write_eval(m / rf.EVAL, first_win_history(list(wins), 1000))
        trajectory(m / rf.TEST_TRAJECTORY, bool(wins))
    pack_cell(base, arch / "baseline" / "sac.tar.xz")
    return arch


# ---------------------------------------------------------------------------- statistics
def test_mann_whitney_hand_computed():
    # x entirely below y: U = 0; exact two-sided p = 2 / C(7, 3) = 2 / 35
    r = stats.mann_whitney([1, 2, 3], [4, 5, 6, 7])
    assert (r["U"], r["method"], r["n"], r["m"]) == (0.0, "exact", 3, 4)
    assert r["p"] == pytest.approx(2 / 35) and r["p_less"] == 1.0
    # [600, 3600, 60000] against [4800, 5400, 6000]: U = 0 + 0 + 3 = 3; the 20 equally likely rank
    # sets of 3 of 6 give P(U <= 3) = (1 + 1 + 2 + 3) / 20, two-sided p = 2 x 7/20 = 0.7
    r = stats.mann_whitney([600, 3600, 60000], [4800, 5400, 6000])
    assert r["U"] == 3.0 and r["p"] == pytest.approx(0.7) and r["p_less"] == pytest.approx(2 / 3)
    assert stats.mann_whitney([1, 2, 2], [2, 5])["method"] == "asymptotic"  # ties
    assert stats.mann_whitney(range(9), range(5, 14))["method"] == "asymptotic"  # both above 8
    assert math.isnan(stats.mann_whitney([], [1.0])["p"])


# ---------------------------------------------------------------------------- the report
def test_the_row_report_counts_each_agent_from_the_archive(archive, tmp_path):
    from experiments.cfd_row import report

    out = tmp_path / "out"
    rep = report(archive=archive, baseline=archive, out=out, figures=True)
    sac, ddpg, td3 = (rep["agents"][a] for a in ("sac", "ddpg", "td3"))
    assert (sac["finished"], sac["won"], sac["complete"]) == (4, 3, False)
    # 3/4 against the paper's 17/20: [[3, 1], [17, 3]]; P(a) = C(20, a) C(4, 4 - a) / C(24, 4) for a = 0..4:
    # 1, 80, 1140, 4560, 4845 (of 10626); two-sided p: the tables no likelier than a = 3 (all but a = 4)
    assert sac["fisher_p"] == pytest.approx(5781 / 10626) and sac["flag"] is False
    assert sac["won_after"] == {"10": 1, "25": 1, "50": 2, "100": 1, "500": 3}
    assert sac["first_win_by"] == {"10": 1, "25": 1, "50": 2, "100": 2, "500": 3}
    assert [t["first_win_steps"] for t in sac["trials"]] == [600, 3600, None, 60000]
    assert sac["test_return"]["median"] == pytest.approx(np.median([109.2, 109.0, 95.0, 108.8]))
    assert sac["final_eval_differs"] == 0
    # DDPG: 0/2 against the paper's 20/20: [[0, 2], [20, 0]], p = C(20, 0) C(2, 2) ... = 1 / C(22, 2) = 1/231
    assert (ddpg["finished"], ddpg["won"]) == (2, 0)
    assert ddpg["fisher_p"] == pytest.approx(1 / 231) and ddpg["flag"] is True
    assert (td3["finished"], td3["won"], td3["fisher_p"]) == (0, None, None)
    assert [x["reason"] for x in rep["left_out"]["sac"]] == ["solver version 1, not the row's 2"]
    se = rep["sample_efficiency"]["agents"]["sac"]
    assert se["cfd"]["within"] == [600, 3600, 60000] and se["cfd"]["none_within"] == 1
    assert se["baseline"]["within"] == [4800, 5400, 6000] and (se["baseline"]["none_within"], se["baseline"]["later"]) == (2, 1)
    assert se["test"]["U"] == 3.0 and se["test"]["p"] == pytest.approx(0.7) and se["significant"] is False
    c = rep["cost"]
    assert c["core_h_per_trial"]["median"] == pytest.approx(1.0)  # jobs of 2 seeds, 7200 s each
    assert c["low_order_core_h_per_trial"] == pytest.approx(900 / 5 / 3600)
    assert c["ratio"] == pytest.approx(20.0) and c["core_h_spent"] == pytest.approx(3 * 2.0)
    md = (out / "cfd_row.md").read_text()
    assert "**Incomplete row: ddpg 2/20 trials, td3 0/20 trials, sac 4/20 trials.**" in md
    assert "| sac | 4/20 (incomplete) | 3/4 [" in md and "| td3 | 0/20 (incomplete) | - |" in md
    assert "sac seed 4 (seeds_4-4): solver version 1, not the row's 2" in md
    assert "1,200 times larger" in md
    assert json.loads((out / "cfd_row.json").read_text())["agents"]["sac"]["won_after"]["50"] == 2
    assert (out / "img" / "cfd_row_policies.png").is_file() and (out / "img" / "cfd_row_won_fraction.png").is_file()


def test_first_generation_trials_are_never_counted(tmp_path):
    """archive_solver1's layout: single runs seed_S with no job provenance and no grid recorded."""
    from experiments.cfd_row import report

    root = tmp_path / "root"
    d = root / "cfd" / "sac" / "seed_0"
    d.mkdir(parents=True)
    rf.write_results(d / rf.RESULTS, results("sac", 0, True, 109.2, grid=None, members=1))
    rf.write_eval(d / rf.EVAL, first_win_history(A))
    base = tmp_path / "base"
    base.mkdir()
    rep = report(root=root, baseline=base, out=tmp_path / "out", figures=False)
    assert rep["agents"]["sac"]["finished"] == 0
    assert rep["left_out"]["sac"][0]["reason"] == "grid not recorded, not the training grid c50"
    assert "| sac | 0/20 (incomplete) | - |" in (tmp_path / "out" / "cfd_row.md").read_text()


def test_a_bad_archive_is_refused_naming_it(archive, tmp_path, capsys):
    from aerorl.errors import FileFormatError
    from experiments.cfd_row import main, report

    missing = tmp_path / "no_such_archive"
    with pytest.raises(FileNotFoundError, match=f"{missing}: no such folder"):
        report(archive=missing, baseline=archive, out=tmp_path / "out")
    assert main(["report", "--archive", str(missing), "--baseline", str(archive), "--out", str(tmp_path / "o")]) == 2
    assert f"error: {missing}: no such folder" in capsys.readouterr().err
    bad = archive / "cfd" / "sac.tar.xz"
    bad.write_bytes(b"not an archive")
    with pytest.raises(FileFormatError, match=f"{bad}: not a readable archive"):
        report(archive=archive, baseline=archive, out=tmp_path / "out")
    assert main(["report", "--archive", str(archive), "--baseline", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "nope: no such folder" in capsys.readouterr().err


def test_the_cells_files_are_its_archive_else_its_finished_jobs_in_seed_order(tmp_path):
    from experiments.transfer import archived_cell_files

    arch = tmp_path / "a"
    runs = tmp_path / "runs" / "cfd" / "td3"
    for first in (10, 2):
        pack_job(job(runs, "td3", first, [(True, 109.0, A, {}), (True, 109.0, A, {})]),
                 arch / "unfinished" / "cfd" / "td3" / f"seeds_{first}-{first + 1}.tar.xz")
    assert [sub for _, sub in archived_cell_files(arch, "cfd", "td3")] == ["seeds_2-3", "seeds_10-11"]
    pack_cell(runs, arch / "cfd" / "td3.tar.xz")
    assert archived_cell_files(arch, "cfd", "td3") == [(arch / "cfd" / "td3.tar.xz", "")]
    assert archived_cell_files(arch, "cfd", "sac") == []


def test_a_cfd_cells_retest_keeps_its_physics_and_never_its_server(compose_cfg):
    from omegaconf import OmegaConf

    from aerorl.cfd.grids import GRIDS, grid_name
    from experiments.transfer import cfd_config

    cell = compose_cfg("env=cfd", "agent=sac", "members=2", "env.cfd.solver.reynolds=301.0", "env.cfd.host=10.0.0.9",
                       "env.cfd.port=5555", "env.task.c2=7.0")
    cfg = cfd_config(cell, "c50_in200")
    assert cfg.env.cfd.solver.reynolds == 301.0 and cfg.env.task.c2 == 7.0 and list(cfg.env.test_sets) == ["fixed"]
    assert cfg.env.cfd.host is None and cfg.env.cfd.port is None
    assert grid_name(OmegaConf.to_container(cfg.env.cfd.solver)) == "c50_in200"
    assert all(cfg.env.cfd.solver[k] == v for k, v in GRIDS["c50_in200"].items())
    assert cell.env.cfd.host == "10.0.0.9"  # the cell's configuration is not changed


# ---------------------------------------------------------------------------- policies on a tiny grid
@pytest.fixture
def tiny_row(tmp_path, compose_cfg, monkeypatch):
    """An archived SAC job of the row with 2 untrained policies, configured on a tiny grid (float64,
    20-step episodes); SOLVERS['tiny'] names that grid for the re-test."""
    from omegaconf import OmegaConf

    from aerorl.agents import AGENTS
    from aerorl.envs import make_task
    from aerorl.tensorfile import save_tensors
    from aerorl.training import agent_kwargs
    from experiments import transfer

    monkeypatch.setenv("AERORL_CFD_CACHE", str(tmp_path / "cache"))
    monkeypatch.setitem(transfer.SOLVERS, "tiny", dict(TINY))
    cfg = compose_cfg("env=cfd", "agent=sac", "members=2", "seed=0", "env.task.max_steps=20",
                      *[f"env.cfd.solver.{k}={v}" for k, v in TINY.items()])
    cell = tmp_path / "tiny_runs" / "cfd" / "sac"
    d = job(cell, "sac", 0, [(True, 109.0, A, {}), (False, 90.0, C, {})], cfg=OmegaConf.to_yaml(cfg, resolve=True))
    task = make_task(cfg.env)
    agent = AGENTS["sac"](task.obs_dim, task.act_dim, seed=0, **agent_kwargs(cfg))
    for e in range(2):
        save_tensors({"actor": agent.actor_state(e), "algo": "sac", "policy": "final", "episode": 499},
                     rf.member_dir(d, e, 2) / rf.POLICY)
    arch = tmp_path / "tiny_archive"
    pack_cell(cell, arch / "cfd" / "sac.tar.xz")
    return arch, d


def test_the_retest_flies_the_rows_archive_and_the_report_reads_it(tiny_row, tmp_path, archive):
    """The transfer study's retest, addressed to the row's archive (one job per agent, its policies
    batched on one solver server): a smoke test on the tiny grid; the plan says to run, then done."""
    from experiments.cfd_row import opened, report, retest_plan
    from experiments.transfer import main

    arch, _ = tiny_row
    out = tmp_path / "out"
    with opened("cfd", arch) as cells:
        (plan,) = retest_plan(cells, arch, out)
    assert plan["agent"] == "sac" and plan["policies"] == 2 and plan["state"] == "to run"
    assert plan["command"].endswith(f"retest cfd/sac --solver c50_in200 --archive {arch} --out {out}")
    assert main(["retest", "cfd/sac", "--solver", "tiny", "--archive", str(arch), "--out", str(out)]) == 0
    res = json.loads((out / "retest" / "cfd.sac.tiny.json").read_text())
    assert [t["member_seed"] for t in res["trials"]] == [0, 1] and res["solver_settings"]["cells_per_chord"] == 16
    assert [t["low_order_won"] for t in res["trials"]] == [True, False]  # "where it trained": the trial's own test
    # the report counts a re-test on the reference grid: this one's file under that name
    (out / "retest" / "cfd.sac.c50_in200.json").write_text(json.dumps(res))
    rep = report(archive=arch, baseline=archive, out=out, figures=False)
    rt = rep["agents"]["sac"]["retest"]
    assert (rt["tested"], rt["won"], rt["untested"]) == (2, sum(t["cfd_won"] for t in res["trials"]), 0)
    assert rep["retest_plan"][0]["state"] == "done"
    (out / "retest" / "cfd.sac.c50_in200.json").write_text(json.dumps({**res, "trials": res["trials"][:1]}))
    rep = report(archive=arch, baseline=archive, out=out, figures=False)
    assert rep["agents"]["sac"]["retest"]["untested"] == 1
    assert rep["retest_plan"][0]["state"] == "stale: 1 trial(s) of the row not in it (rerun with --force)"
    assert rep["retest_plan"][0]["command"].endswith("--force")


def test_the_in_process_replay_flies_as_the_server_and_keeps_the_vorticity(tiny_row, tmp_path):
    """One policy flown by experiments.cfd_fields (the solver in this process) and by test_policy
    through a solver server (two plates batched): the same path; the vorticity of every level at
    the instants asked (one past the episode's end: its last step), drawn as Figure A1."""
    from experiments import figures as F
    from experiments.cfd_fields import replay_fields, summary
    from experiments.cfd_row import vorticity
    from experiments.transfer import zero_shot

    arch, d = tiny_row
    served = zero_shot("cfd/sac", "tiny", arch)["trials"][0]
    snap = replay_fields(rf.member_dir(d, 0, 2), "tiny", times=(0.0, 1e-4, 1.0))
    path = np.asarray(snap["path"])[:, :2]
    assert len(path) == len(served["cfd_path"])
    np.testing.assert_allclose(path, served["cfd_path"], atol=1e-7)  # the served path is rounded to 1e-7 m
    assert snap["won"] == served["cfd_won"] and snap["return"] == pytest.approx(served["cfd_return"], abs=1e-9)
    last = len(path) - 1
    assert [s["step"] for s in snap["snapshots"]] == [0, 5, last]
    assert len(snap["snapshots"][0]["omega"]) == TINY["levels"]
    assert snap["snapshots"][0]["omega"][0].shape == (TINY["nx"] + 1, TINY["ny"] + 1)
    assert np.abs(snap["snapshots"][-1]["omega"][0]).max() > 0
    assert snap["archived_steps"] == 100  # the synthetic archived trajectory, not this policy's
    rec = summary(snap)
    assert rec["steps"] == [0, 5, last] and rec["episode_steps"] == last
    assert F.vorticity(snap, tmp_path / "a1").is_file()
    # the command's function: the first SAC trial that won (seed 0), the paper's four instants
    rec = vorticity(archive=arch, grid="tiny", out=tmp_path / "out")
    assert (rec["seed"], rec["steps"], rec["trial"]) == (0, [0, last], "cfd/sac/seeds_0-1/member_00")
    assert (tmp_path / "out" / "img" / "cfd_row_vorticity_sac_seed0.png").is_file()
    assert json.loads((tmp_path / "out" / "vorticity_sac_seed0.json").read_text())["episode_steps"] == last


def test_the_rows_own_report_rewrites_its_paragraph_in_the_results_page(archive, tmp_path, monkeypatch):
    """Into OUT, the report rewrites docs/results.md's section on the row (experiments.results_doc) from the
    cfd_row.json it wrote; into another folder it leaves the page alone."""
    from experiments import cfd_row, results_doc

    out, doc = tmp_path / "out", tmp_path / "results.md"
    text = f"# Results\n\nBy hand.\n\n{results_doc.begin(cfd_row.COMMAND)}stale figures\n{results_doc.END}\n\nBy hand too.\n"
    doc.write_text(text)
    monkeypatch.setattr(cfd_row, "RESULTS_MD", doc)
    cfd_row.report(archive=archive, baseline=archive, out=tmp_path / "elsewhere", figures=False)
    assert doc.read_text() == text
    monkeypatch.setattr(cfd_row, "OUT", out)
    cfd_row.report(archive=archive, baseline=archive, out=out, figures=False)
    body = results_doc.section(cfd_row.COMMAND, doc)
    assert doc.read_text() == text.replace("stale figures\n", body)
    assert body == cfd_row.summary(json.loads((out / "cfd_row.json").read_text()))
    # the fixture's row, by hand: DDPG 0/2 (Fisher p 1/231 against 20/20), no TD3, SAC 3/4 (p 5781/10626
    # against 17/20); nothing re-tested; SAC's Mann-Whitney p 0.7 (DDPG has no win: no test); jobs of
    # 1.0 core-hour per trial, 20 low-order trials
    assert " ".join(body.split()) == (
        "So far, 6 of its 60 trials: DDPG wins 0/2, TD3 none yet and SAC 3/4 on c50 (the paper DDPG 20/20, SAC "
        f"17/20; Fisher p DDPG {1 / 231:.3f}, SAC {5781 / 10626:.3f}: DDPG below the paper at 5%), not re-tested on "
        "c50_in200 yet; the steps to the first win do not differ from the Baseline's (Mann-Whitney p DDPG -, "
        "SAC 0.70); a trial costs 1.00 core-hours (median of 3 jobs), as much as 20 low-order trials (the paper: 1,200).")


def test_the_rows_paragraph_names_each_verdict_the_reference_grid_changes():
    """summary() on a record whose SAC re-test lost one trial and left one untested, with every agent's
    20 trials: the paragraph says so instead of 'every verdict stands'."""
    from experiments.cfd_row import OUT, summary

    rec = json.loads((OUT / "cfd_row.json").read_text())
    for r in rec["agents"].values():
        r["complete"], r["retest"] = True, dict(r["retest"] or {}, untested=0, lost_there=0, won_there=0, won=7, tested=20)
    rec["agents"]["sac"]["retest"].update(lost_there=1, untested=1, won=6, tested=19)
    rec["sample_efficiency"]["agents"]["td3"]["significant"] = True
    text = " ".join(summary(rec).split())
    n = sum(r["n"] for r in rec["agents"].values())
    assert text.startswith(f"The row, all {n} trials: DDPG wins ")
    assert "; re-tested on c50_in200: DDPG 7/20, TD3 7/20 and SAC 6/19 (1 not re-tested);" in text
    assert "the steps to the first win differ from the Baseline's for TD3 (Mann-Whitney p " in text
    assert "every verdict stands" not in text
