"""python -m experiments.cfd_validation run|report: the study's command line.

    python -m experiments.cfd_validation run [--only forces,flight,impulsive] [--cases c50_L6,c80_L6] [--alphas 40,50] [--force]
    python -m experiments.cfd_validation report      # docs/results/cfd/tables.md and docs/img/cfd_*.png

``run`` computes every live case (families.py) that has no file yet, then reports; ``report``
reads only the files.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from experiments.cfd_validation.cases import run  # noqa: E402
from experiments.cfd_validation.families import ALPHAS  # noqa: E402
from experiments.cfd_validation.figures import figures  # noqa: E402
from experiments.cfd_validation.tables import report  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.cfd_validation", description="The validation study of the CFD solver (docs/cfd.md).")
    ap.add_argument("action", choices=["run", "report"])
    ap.add_argument("--only", default="", help="comma-separated studies: forces, flight, impulsive")
    ap.add_argument("--cases", default="", help="comma-separated live case names (c50_L6, c50_in200, ...)")
    ap.add_argument("--force", action="store_true", help="recompute cases whose file exists")
    ap.add_argument("--alphas", default="", help="forces: only these angles (a part of each case, joined by report)")
    a = ap.parse_args(argv)
    if a.action == "run":
        alphas = sorted(int(x) for x in a.alphas.split(",") if x) or ALPHAS
        if not set(alphas) <= set(ALPHAS):
            ap.error(f"--alphas: each angle one of {ALPHAS}, got {a.alphas}")
        run({x for x in a.only.split(",") if x}, {x for x in a.cases.split(",") if x}, a.force, alphas)
    print(report())
    figures()


if __name__ == "__main__":
    main()
