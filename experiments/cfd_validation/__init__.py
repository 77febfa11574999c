"""The validation study of the CFD solver (docs/cfd.md): one JSON file per case, tables and figures.

    python -m experiments.cfd_validation run|report

families.py declares the cases and refinement families; numerics.py holds the period means and the
Celik procedure; store.py the case files and their provenance; cases.py the live runners and
``run``; episodes.py the flights' plates; reference.py the h -> 0 reference of each mean;
tables.py and figures.py the report.
"""
