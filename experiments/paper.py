"""The study's structure (which preset is a row of which table) and the paper's numbers.

The paper's won counts are data in ``experiments/paper_results.csv`` (transcribed from the text of
Berger et al. 2024, Tables 2-5 and B1), one row per table x preset x agent x metric.
"""

from __future__ import annotations

import csv
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONF_DIR = ROOT / "conf"
PAPER_CSV = Path(__file__).resolve().parent / "paper_results.csv"

AGENTS = ("ddpg", "td3", "sac")

# low-order rows of each table, in the paper's order (presets of conf/experiment/)
TABLES = {
    "table2": ["baseline", "nn_3x32", "nn_2x8", "nn_3x8", "nn_2x128", "nn_3x128", "p_80", "rb_5000", "rb_500"],
    "table3": ["baseline", "c2_0", "c2_100", "c2_1000", "r_0", "r_m1"],
    "table4": ["baseline", "f_half", "f_fifth", "d_150", "sigma_010", "sigma_020", "sigma_050", "sigma_075"],
    "table5": ["bvar_lo"],
    "tableB1": ["bvar_lo"],  # the ood test of the Table 5 runs: no runs of its own
}
# Navier-Stokes rows, run only with --cfd (single runs, members=1). A CFD episode costs about a
# thousand low-order ones (~40 s with its evaluation here), so they checkpoint every 10 episodes
# (the default 50 loses up to half an hour of a killed trial; a checkpoint costs about a second).
CFD_TABLES = {"table4": ["cfd"], "table5": ["bvar_cfd"], "tableB1": ["bvar_cfd"]}
CFD_CHECKPOINT = ["checkpoint_every=10"]
CFD_OVERRIDES = {"cfd": ["env=cfd"] + CFD_CHECKPOINT, "bvar_cfd": ["env=cfd_variable"] + CFD_CHECKPOINT}
CFD_EPISODES = 500
# A CFD row runs as jobs of a few seeds: one process each, an ensemble whose training plates share
# one solver server (its evaluation plates another), in (seed, agent) order so that a partial row
# stays balanced. Jobs of CFD_JOB_MEMBERS seeds (benchmarks/results/cfd_job_size.md: the largest
# whose projected time on one core fits a working period); the cost of one trial on one core in a
# job of that size, used to plan jobs before a deadline (--stop-after) until trials of the row
# itself are measured.
CFD_JOB_MEMBERS = {"cfd": 2, "bvar_cfd": 1}
# bvar_cfd: 270,066 plate control steps (500 episodes of 103 steps, 4 evaluation episodes after each, the
# final test) at 24.5 ms each in a job of 1 (benchmarks/results/cfd_job_size_bvar_cfd.json)
CFD_TRIAL_CORE_H = {"cfd": 1.12, "bvar_cfd": 1.84}
ALL_TABLES = ("table2", "table3", "table4", "table5", "tableB1")

# metric of each table: how a trial counts as won (see analysis.trial_metric)
OOD_LABELS = ("y=+0.4c", "y=-0.4c", "y=+0.6c", "y=-0.6c", "y=+0.8c", "y=-0.8c")  # order of the ood test set
METRICS = {
    "table2": ["won"], "table3": ["won"], "table4": ["won"],
    "table5": ["won_eval", "won_random100"],
    "tableB1": ["won_ood_" + y for y in OOD_LABELS],
}

CASE_NAMES = {
    "baseline": "Baseline", "nn_3x32": "NN^{3x32}", "nn_2x8": "NN^{2x8}", "nn_3x8": "NN^{3x8}",
    "nn_2x128": "NN^{2x128}", "nn_3x128": "NN^{3x128}", "p_80": "P^{80}", "rb_5000": "RB^{5000}",
    "rb_500": "RB^{500}", "c2_0": "c2^0", "c2_100": "c2^{100}", "c2_1000": "c2^{1000}", "r_0": "R^0",
    "r_m1": "R^{-1}", "f_half": "f^{1/2}", "f_fifth": "f^{1/5}", "d_150": "d^{150}",
    "sigma_010": "sigma^{0.1}", "sigma_020": "sigma^{0.2}", "sigma_050": "sigma^{0.5}",
    "sigma_075": "sigma^{0.75}", "cfd": "CFD", "bvar_lo": "Bvar^{LO}", "bvar_cfd": "Bvar^{CFD}",
}


def table_presets(table: str, cfd: bool = False) -> list[str]:
    """Rows of a table: its low-order presets, then (cfd=True) its Navier-Stokes rows."""
    if table not in TABLES:
        raise ValueError(f"unknown table {table!r}: one of {', '.join(ALL_TABLES)}")
    return TABLES[table] + (CFD_TABLES.get(table, []) if cfd else [])


def load_paper(path: Path | str = PAPER_CSV) -> dict:
    """{(table, preset, agent, metric): (won, of)} from paper_results.csv."""
    out = {}
    with open(path) as f:
        rows = csv.DictReader(line for line in f if not line.startswith("#"))
        for r in rows:
            out[(r["table"], r["preset"], r["agent"], r["metric"])] = (int(r["won"]), int(r["of"]))
    return out
