"""The transfer study's one page (experiments/transfer_page.py): its counts recomputed by hand from
small synthetic result files and archives in the study's layout (zero-shot and re-test files, a
fine-tuned cell, Table 4's CFD row from scratch), its figures, and the errors on a bad file."""

import json

import numpy as np
import pytest

from aerorl import run_format as rf
from experiments import stats
from tests.test_cfd_row import first_win_history, pack_cell, results, row_archive, trajectory

B = [-0.02, 0.002]  # the synthetic trajectories' target (tests.test_cfd_row.trajectory)
TOL = 0.0002


def flight(won_lo: bool, won_cfd: bool, end_gap: float) -> dict:
    """One trial of a zero-shot or re-test file: a straight CFD path from A to ``end_gap`` below B."""
    s = np.linspace(0.0, 1.0, 11)[:, None]
    cfd = s * np.array([B[0], B[1] - end_gap])
    return {"member_seed": 0, "low_order_won": won_lo, "low_order_return": 100.0, "cfd_won": won_cfd, "cfd_return": 101.0,
            "cfd_distance_to_B": end_gap, "cfd_steps": 10, "cfd_closest_to_B": end_gap,
            "cfd_path": cfd.tolist(), "low_order_path": (s * np.array(B)).tolist()}


def write_flights(path, cell, solver, trials):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"cell": cell, "solver": solver, "tolerance": TOL, "target": B, "trials": trials,
                                "commit": "abc1234", "cpu": "AMD EPYC", "date": "2026-12-24", "wall_s": 10.0}))


@pytest.fixture
def study(tmp_path):
    """OUT with baseline/sac zero-shot on c50 (3 of 4 won; gaps 0.5, 0.25, 0.75 of the tolerance) and on
    c50_in200 (4 of 4), a fine-tuned baseline/sac cell of 3 members (first wins after episodes 1, 12,
    never: won after 10, 25, 50 = 1, 2, 2) and its re-test on c50_in200 (2 of 3)."""
    out = tmp_path / "out"
    zs = [flight(True, True, 0.5 * TOL), flight(True, True, 0.25 * TOL), flight(True, True, 0.75 * TOL),
          flight(True, False, 3 * TOL)]
    write_flights(out / "zero_shot" / "baseline.sac.c50.json", "baseline/sac", "c50", zs)
    write_flights(out / "zero_shot" / "baseline.sac.c50_in200.json", "baseline/sac", "c50_in200",
                  [flight(True, True, 0.5 * TOL)] * 4)
    write_flights(out / "retest" / "baseline.sac.c50_in200.json", "baseline/sac", "c50_in200",
                  [flight(True, True, 0.4 * TOL), flight(True, True, 0.2 * TOL), flight(False, False, 2 * TOL)])
    cell = tmp_path / "runs" / "fine_tune" / "baseline" / "sac"
    cell.mkdir(parents=True)
    (cell / rf.CONFIG).write_text("seed: 0\nmembers: 3\n")
    for e, wins in enumerate([range(0, 50), range(11, 50), []]):
        m = rf.member_dir(cell, e, 3)
        m.mkdir()
        rf.write_results(m / rf.RESULTS, results("sac", e, bool(wins), 109.0 if wins else 90.0, episodes=50, members=3))
        rf.write_eval(m / rf.EVAL, first_win_history(list(wins), 50))
        trajectory(m / rf.TEST_TRAJECTORY, bool(wins))
    pack_cell(cell, out / "fine_tune" / "baseline" / "sac.tar.xz")
    return out


def rows(text: str, agent: str) -> list:
    return [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines() if line.startswith(f"| {agent} |")]


def test_the_page_counts_fine_tuned_zero_shot_and_from_scratch_at_the_same_budgets(study, tmp_path):
    from experiments.transfer_page import PAGE, write

    text = write(study, row_archive(tmp_path))
    assert (study / PAGE).read_text() == text
    zero, _, tuned, margins = rows(text, "sac")[:4]
    # Task 1 zero-shot: 3/4 on c50, the winners' closest approach 0.25, 0.5, 0.75 of the tolerance
    assert zero[:4] == ["sac", "c50", "4/4 [{:.2f}, {:.2f}]".format(*stats.wilson(4, 4)),
                        "3/4 [{:.2f}, {:.2f}]".format(*stats.wilson(3, 4))]
    assert zero[4] == "0.50 [0.25, 0.75]"
    # fine-tuned 1, 2, 2 of 3 after 10, 25, 50; the row's SAC from scratch (4 counted trials, one job
    # left out): 1, 1, 2 of 4 (tests.test_cfd_row's archive); Fisher's p of each pair
    assert tuned[1] == "3" and tuned[2].startswith("3/4")
    assert [c.split(" ")[0] for c in tuned[3:6]] == ["1/3", "2/3", "2/3"]
    assert tuned[6] == "4" and [c.split(" ")[0] for c in tuned[7:10]] == ["1/4", "1/4", "2/4"]
    assert tuned[10:13] == [f"{stats.fisher_p(k1, 3, k2, 4):.3f}" for k1, k2 in ((1, 1), (2, 1), (2, 2))]
    # steps to the first win within 50 episodes: 120 and 1440 (episode 12) of 3; from scratch 600
    # (episode 5) and 3600 (episode 30) of 4; the re-test: 2 of 3, closest 0.2 and 0.4
    assert margins[1] == "780 [120, 1440] (2/3)" and margins[2] == "2100 [600, 3600] (2/4)"
    assert margins[3] == "0.00 [0.00, 0.00]"  # the two winners' final tests end on B
    assert margins[4].startswith("2/3") and margins[5] == "0.30 [0.20, 0.40]"
    assert rows(text, "td3")[2][1] == "not run"  # neither fine-tuned nor zero-shot files for TD3
    assert (study / "img" / "transfer_won_fraction.png").is_file() and (study / "img" / "transfer_trajectories.png").is_file()


def test_without_the_row_the_page_still_reports_the_transfer_study(study):
    from experiments.transfer_page import study_page, write

    tuned = rows(write(study, None, figures=False), "sac")[2]
    assert tuned[6] == "0" and tuned[7:] == ["-"] * 6
    # a tiny study's own results folder is never set beside the study's CFD row
    assert rows(study_page(study), "sac")[2][6] == "0"


def test_a_bad_result_file_is_refused_naming_it(study, capsys):
    from experiments.transfer_page import main

    bad = study / "zero_shot" / "baseline.sac.c50_in200.json"
    bad.write_text("{not json")
    assert main(["--out", str(study), "--row-archive", str(study / "none"), "--no-figures"]) == 2
    assert str(bad) in capsys.readouterr().err
    bad.write_text(json.dumps({"trials": "all of them"}))
    assert main(["--out", str(study), "--row-archive", str(study / "none"), "--no-figures"]) == 2
    assert "a list 'trials'" in capsys.readouterr().err


def test_the_task2_fine_tuning_table_counts_an_evaluation_won_on_all_4_points(tmp_path):
    """Task 2's table: won after N counts a member whose evaluation after N episodes reached all 4
    points (an eval_won of 0.75 is no win); its re-test on the reference grid, on eval4 and on B."""
    from experiments.transfer_page import write

    out = tmp_path / "out"
    cell = tmp_path / "runs" / "fine_tune" / "bvar_lo" / "td3" / "seeds_0-1"
    cell.mkdir(parents=True)
    (cell / rf.CONFIG).write_text("seed: 0\nmembers: 2\n")
    # member 0: all 4 points from episode 5 on; member 1: 3 of 4 until episode 60, then all 4
    for e, won in enumerate([lambda k: 1.0 if k >= 4 else 0.5, lambda k: 1.0 if k >= 59 else 0.75]):
        m = rf.member_dir(cell, e, 2)
        m.mkdir()
        rf.write_results(m / rf.RESULTS, results("td3", e, True, 100.0, env="cfd_variable", episodes=100))
        rf.write_eval(m / rf.EVAL, [(k, 120 * (k + 1), 80.0, 120, 100.0, won(k)) for k in range(100)])
    pack_cell(cell.parent, out / "fine_tune" / "bvar_lo" / "td3.tar.xz")
    retest = {"cell": "bvar_lo/td3", "solver": "c50_in200", "test_set": "eval4", "targets": [[0, 0]] * 4,
              "trials": [{"low_order_won": [True] * 4, "cfd_won": [True] * 4}, {"low_order_won": [True] * 4,
                                                                                "cfd_won": [True, False, True, True]}]}
    (out / "retest_task2").mkdir(parents=True)
    (out / "retest_task2" / "bvar_lo.td3.c50_in200.eval4.json").write_text(json.dumps(retest))
    (row,) = [r for r in rows(write(out, None, figures=False), "bvar_lo") if r[1] == "td3"]
    assert row[2] == "2" and [c.split(" ")[0] for c in row[3:7]] == ["1/2", "1/2", "1/2", "2/2"]
    assert row[7] == "3900 [600, 7200] (2/2)"  # first wins on all 4 after episodes 5 and 60: 600 and 7200 steps
    assert row[8].startswith("1/2") and row[9] == "not run"


def test_the_from_scratch_paragraph_is_the_pages_and_the_results_pages(study, tmp_path, monkeypatch):
    """transfer.md holds the paragraph that sets the fine-tuned cells beside the CFD row from scratch; the
    study's own page (OUT, beside the study's archive) also rewrites docs/results.md's section with it,
    and no other page does."""
    from experiments import results_doc, transfer_page as tp

    doc = tmp_path / "results.md"
    text = f"By hand.\n\n{results_doc.begin(tp.COMMAND)}stale\n{results_doc.END}\nBy hand too.\n"
    doc.write_text(text)
    monkeypatch.setattr(tp, "RESULTS_MD", doc)
    row = row_archive(tmp_path)
    page = tp.write(study, row, figures=False)
    assert doc.read_text() == text  # a page in another folder leaves docs/results.md alone
    # by hand: from scratch (tests.test_cfd_row's archive) DDPG 0, 0, 0 of 2 and SAC 1, 1, 2 of 4 after
    # 10, 25, 50; fine-tuned SAC 1, 2, 2 of 3; Fisher's p of the three SAC pairs
    ps = [stats.fisher_p(k1, 3, k2, 4) for k1, k2 in ((1, 1), (2, 1), (2, 2))]
    want = ("From scratch, the CFD row's trials so far (DDPG 2 and SAC 4 of 20 per agent) win 0/2, 0/2 and 0/2 (DDPG) "
            "and 1/4, 1/4 and 2/4 (SAC) of their evaluations after 10, 25 and 50 CFD episodes, against 1/3, 2/3 and "
            f"2/3 (SAC) fine-tuned; fine-tuned against from scratch, Fisher p {min(ps):.3f} to {max(ps):.3f} over the "
            "budgets for SAC.")
    para = tp.scratch_summary(*_tuned_and_scratch(study, row))
    assert " ".join(para.split()) == want and f"\n{para}\n" in page
    monkeypatch.setattr(tp, "OUT", study)
    monkeypatch.setattr(tp, "DEFAULT_ARCHIVE", row)
    tp.write(study, row, figures=False)
    assert doc.read_text() == text.replace("stale\n", para)


def test_the_from_scratch_paragraph_says_so_far_only_while_the_row_is_incomplete():
    from experiments import transfer_page as tp

    def rec(members, k10, k25, k50):
        return {"members": members, "won_after": {"10": k10, "25": k25, "50": k50}}

    whole = {"ddpg": rec(20, 0, 1, 1), "td3": rec(20, 1, 0, 1), "sac": rec(20, 0, 0, 0)}
    para = " ".join(tp.scratch_summary({}, whole).split())
    assert para == ("From scratch, all 60 of the CFD row's trials (DDPG 20, TD3 20 and SAC 20) win 0/20, 1/20 and "
                    "1/20 (DDPG), 1/20, 0/20 and 1/20 (TD3) and 0/20, 0/20 and 0/20 (SAC) of their evaluations after "
                    "10, 25 and 50 CFD episodes.")
    for part in ({**whole, "sac": rec(18, 0, 0, 0)}, {a: whole[a] for a in ("ddpg", "td3")}):
        assert " ".join(tp.scratch_summary({}, part).split()).startswith("From scratch, the CFD row's trials so far (")


def _tuned_and_scratch(out, row):
    from experiments.transfer import fine_tune_records
    from experiments.transfer_page import FINE_TUNED, from_scratch

    return {a: r for lb, a, r in fine_tune_records(out) if lb == FINE_TUNED}, from_scratch(row)
