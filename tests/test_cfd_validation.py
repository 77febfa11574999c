"""The CFD validation study's package (experiments/cfd_validation/): its declarations, its numerics
on synthetic series of known order and limit, and its tables on synthetic case files."""

import json

import numpy as np
import pytest

from aerorl.cfd.grids import GRIDS, LOCAL, UNIFORM_L6
from aerorl.cfd.solver import CfdParams, PlateSolver
from experiments.cfd_validation import cases as C
from experiments.cfd_validation import families as F
from experiments.cfd_validation import store
from experiments.cfd_validation import tables as T
from experiments.cfd_validation.numerics import celik, clean
from experiments.cfd_validation.reference import UNIFORM, reference

C16 = {"cells_per_chord": 16, "nx": 64, "ny": 44, "precision": "float64", "substeps": 1, "max_cfl": 0.36, "levels": 4,
       "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}
# the settings that left the production configuration: only archived cases used them
LEAVING = ("markers", "ib_retraction", "kernel", "jump_correction")


@pytest.fixture
def out(tmp_path, monkeypatch):
    """An empty study folder in place of docs/results/cfd; write(name, data) writes a forces file."""
    monkeypatch.setattr(store, "OUT", tmp_path)
    (tmp_path / "forces").mkdir()
    return lambda name, d: (tmp_path / "forces" / f"{name}.json").write_text(json.dumps(d))


def _forces_case(cpc, k, alphas=None, odd=None, ms=5.0):
    """A synthetic forces case: every mean 1 + k h (+0.05 at angle ``odd``), its histories over
    0.1-35 c/U0 1 + k h (1 + sin t) (cD twice that error)."""
    alphas = alphas or F.ALPHAS
    t = np.round(np.arange(1, 351) * 0.1, 10)
    per = {str(a): {**{q: {"mean": 1 + k / cpc + (0.05 if a == odd else 0.0), "se": 0.001} for q in ("cL", "cD")},
                    "t": t.tolist(), "cl": (1 + k / cpc * (1 + np.sin(t))).tolist(),
                    "cd": (1 + 2 * k / cpc * (1 + np.sin(t))).tolist()} for a in alphas}
    return {"params": {"cells_per_chord": cpc}, "alphas": alphas, "per_alpha": per, "wall_s": 10.0, "ms_per_plate_control_step": ms}


def _rows(table, starts=("| ",)):
    """{alpha + quantity: the row's cells} of a mean table's rows starting with one of ``starts``."""
    return {r.split(" | ")[0][2:] + r.split(" | ")[1]: r.split(" | ") for r in table if r.startswith(starts)}


def test_the_study_grids_are_the_named_grids_and_no_live_case_uses_a_setting_that_left_the_solver():
    """Each case runs on a grid of aerorl/cfd/grids.py (c50_L6 is the training grid, c50_in200 the
    reference grid); every live case is valid CfdParams without the settings that left the
    production configuration, and every archived case names one of those."""
    assert F.CASES["c50_L6"].params == GRIDS["c50"] and F.CASES["c50_in200"].params == GRIDS["c50_in200"]
    assert all(F.CASES[n].params == g for n, g in {**UNIFORM_L6, **LOCAL}.items())
    for c in F.CASES.values():
        if c.archived:
            assert c.params == {} and c.archived in (F.ENDS, F.ENDS_R2, F.HAT, F.SHEAR)
            continue
        assert not set(LEAVING) & set(c.params), c.name
        CfdParams(**{k: v for k, v in c.params.items() if k not in ("aligned", "t_end", "t_start", "start_substeps")})
    for fam in F.FAMILIES.values():
        assert set(fam.cases) <= set(F.CASES) and len(fam.h) == len(fam.cases), fam.name


def test_run_has_no_runner_for_an_archived_case(out):
    names = {n for _, n, _ in C.runners()}
    assert "c50_in200" in names and "midpoint" in names and "local" in names
    assert not names & {n for n, c in {**F.CASES, **F.IMPULSIVE}.items() if c.archived}
    with pytest.raises(SystemExit, match="no live runner for c50_L6_sj .*archived"):
        C.run(set(), {"c50_L6_sj"}, force=False)


def test_a_table_with_archived_cases_names_the_solver_commit_that_produced_them(out):
    out("c50_L6_sj", {**_forces_case(50, -3.0), "solver_commit": "abc1234"})
    out("c80_L6_sj", {**_forces_case(80, -3.0), "solver_commit": "abc1234"})
    out("c50_L6", {**_forces_case(50, 2.0), "solver_commit": "def5678"})
    note = T.archived_note(["c50_L6", "c50_L6_sj", "c80_L6_sj", "c32_L6_sj"])  # c50_L6: live; c32_L6_sj: no file
    assert len(note) == 2 and note[0].endswith(": c50_L6_sj, c80_L6_sj (jump_correction shear: abc1234).")
    assert T.archived_note(["c50_L6"]) == []


def test_the_report_regenerates_the_shipped_tables_from_the_shipped_files():
    """docs/results/cfd/tables.md is what the case files give (rerun `python -m
    experiments.cfd_validation report` after a change of either)."""
    text = "\n".join([T.HEADING, "", *(line for table in T.TABLES for line in table())]) + "\n"
    assert text == (store.OUT / "tables.md").read_text()


def test_celik_recovers_the_order_and_limit_of_an_exact_power_series():
    for p in (1.0, 2.0):
        c = celik([1 / 32, 1 / 50, 1 / 80], [1 + 3 * h ** p for h in (1 / 32, 1 / 50, 1 / 80)])
        assert c["order"] == pytest.approx(p, abs=1e-9) and c["extrapolated"] == pytest.approx(1, abs=1e-12) and clean(c)
    bumpy = celik([1 / 32, 1 / 50, 1 / 80], [1.0, 1.1, 1.05])
    assert not bumpy["monotone"] and not clean(bumpy)


def test_the_series_table_joins_parts_and_extrapolates_a_first_order_series(out):
    """A forces case computed in parts is joined by angle only when whole; the 6-level table takes
    its three finest computed grids (phi = 1 + 2h exactly: order 1, h -> 0 = 1) and, with c/128,
    the coarser three's h -> 0 beside."""
    for n, cpc in (("c32_L6", 32), ("c50_L6", 50), ("c80_L6", 80)):
        out(n, _forces_case(cpc, 2.0))
    out("c128_L6.a50-60", _forces_case(128, 2.0, alphas=[50, 60]))
    assert store.load("forces", "c128_L6") is None  # two angles of seven: not a whole case
    assert sorted(store.part_angles("c128_L6")) == [50, 60]
    table = T.series_table()
    assert table[0] == "Forces on the 6-level box; h -> 0 from c/32, c/50, c/80:"
    rest = [a for a in F.ALPHAS if a not in (50, 60)]
    out(f"c128_L6.a{'-'.join(map(str, rest))}", _forces_case(128, 2.0, alphas=rest))
    whole = store.load("forces", "c128_L6")
    assert whole["alphas"] == F.ALPHAS and whole["wall_s"] == 20.0
    rows = _rows(T.series_table())
    assert rows["50cL"][6:8] == ["1.00", "1.0000"]  # order, h -> 0 from c/50, c/80, c/128
    assert rows["50cL"][10] == f"{100 * 2 / 50:+.1f}%" and rows["50cL"][13] == "1.0000"  # c/50 vs h -> 0; the coarser three's


def test_the_local_table_uses_each_angles_reference_and_extrapolates_the_local_family(out):
    """The locally refined grids are measured against c/50-c/128 where c/128 has the angle and
    c/32-c/80 elsewhere; the local family (c/50, c50_in100, c50_in200) is extrapolated on its own
    (phi = 1 + 2h exactly: order 1, h -> 0 = 1)."""
    for n, cpc in (("c32_L6", 32), ("c50_L6", 50), ("c80_L6", 80), ("c50_in100", 100), ("c50_in200", 200)):
        out(n, _forces_case(cpc, 2.0))
    out("c128_L6.a40", _forces_case(128, 2.0, alphas=[40], ms=900.0))
    table = T.local_table()
    rows = _rows(table, ("| 1", "| 4"))
    assert rows["10cL"][2] == "c/32-c/80" and rows["40cL"][2] == "c/50-c/128"
    assert rows["10cL"][3] == "1.0000" and rows["40cL"][3] == "1.0000"
    assert rows["40cL"][4] == f"{100 * 2 / 50:+.1f}%" and rows["40cL"][6] == f"{100 * 2 / 128:+.1f}%"
    assert rows["10cL"][6] == "-"  # no c/128 at 10 deg
    assert rows["40cL"][8] == f"{100 * 2 / 200:+.1f}%"  # c50_in200
    assert rows["40cL"][9:11] == ["1.00", "1.0000"]  # the local family: order 1, h -> 0 = 1
    assert abs(float(rows["40cL"][11].rstrip(" |%"))) < 0.05
    assert table[-2].split(" | ")[3:8] == ["5", "5", "900", "5", "5"]  # ms per plate control step


def test_the_treatment_table_sets_each_grid_beside_the_default_boundary_and_extrapolates_its_series(out):
    """A boundary treatment's grids (phi = 1 - 3h exactly) beside the default boundary's (phi = 1 +
    2h), both against the default's reference (h -> 0 = 1); the treatment's own series extrapolates
    to 1 at order 1; a reference of order outside [0.5, 3] puts every distance in brackets."""
    for n, cpc in (("c32_L6", 32), ("c50_L6", 50), ("c80_L6", 80)):
        out(n, _forces_case(cpc, 2.0))
        out(f"{n}_sj", _forces_case(cpc, -3.0))
    rows = _rows(T.treatment_table("sj"), ("| 2",))
    assert rows["20cD"][3] == "1.0000"
    assert rows["20cD"][6:8] == [f"{100 * 2 / 50:+.1f}%", f"{-100 * 3 / 50:+.1f}%"]  # c/50, then c/50 corrected
    assert rows["20cD"][10:12] == ["1.00", "1.0000"] and rows["20cD"][12].rstrip(" |") == "+0.0%"
    assert T.sj_fine_table() == []  # no c/128 part yet
    out("c128_L6_sj.a40", _forces_case(128, -3.0, alphas=[40]))
    fine = [r.split(" | ") for r in T.sj_fine_table() if r.startswith("| 40 | cD")]
    assert fine[0][2] == "1.0000" and fine[0][5] == f"{1 - 3 / 128:.4f}" and fine[0][6] == "-"  # no default c/128 there
    assert fine[0][7:10] == ["1.00", "1.0000", "+0.0%"]
    out("c50_L6", _forces_case(50, 2.0, odd=30))  # 30 deg: not monotone
    rows = _rows(T.treatment_table("sj"), ("| 3",))
    assert rows["30cL"][4].startswith("(") and rows["30cL"][7].startswith("(")


def test_the_reference_falls_back_to_the_corrected_series_where_the_default_one_is_not_clean(out):
    """A mean whose c/50-c/128 series is not monotone takes the jump-corrected c/50-c/128's h -> 0
    when that one is clean (phi = 1 - 3h: exactly 1), and the accuracy table counts each grid's
    means within 3% of the references and names the farthest."""
    for n, cpc in (("c32_L6", 32), ("c80_L6", 80), ("c128_L6", 128)):
        out(n, _forces_case(cpc, 2.0))
    out("c50_L6", _forces_case(50, 2.0, odd=40))  # 40 deg: c/50-c/128 not monotone
    uniform, fine = {n: store.load("forces", n) for n in UNIFORM}, store.part_angles("c128_L6")
    ref, label = reference(40, "cL", uniform, fine)
    assert label == "c/50-c/128" and not clean(ref)  # no corrected series yet: the unclean one, bracketed
    for n, cpc in (("c50_L6_sj", 50), ("c80_L6_sj", 80)):
        out(n, _forces_case(cpc, -3.0))
    out("c128_L6_sj.a40", _forces_case(128, -3.0, alphas=[40]))
    ref, label = reference(40, "cL", uniform, fine)
    assert label == "c/50-c/128 sj" and clean(ref) and abs(ref["extrapolated"] - 1) < 1e-9
    assert reference(40, "cL", uniform, fine, corrected=False)[1] == "c/50-c/128"
    assert reference(30, "cL", uniform, fine)[1] == "c/50-c/128"  # clean: its own
    out("c50_in200", _forces_case(200, 2.0))
    rows = {r.split(" | ")[0][2:]: r.split(" | ") for r in T.accuracy_table() if r.startswith("| c")}
    assert rows["c50_in200"][1:3] == ["12", "12"] and rows["c50_in200"][3].startswith("+1.0% (")  # 1.01 everywhere
    assert rows["c50_L6"][1:3] == ["12", "0"] and rows["c50_L6"][3] == "+9.0% (40 deg cL)"  # 1.04, and 1.09 at 40 deg
    assert rows["c128_L6"][1:3] == ["12", "12"] and rows["c128_L6_sj"][1:3] == ["2", "2"]  # c/128 sj: its computed angle only


def test_the_long_table_extrapolates_the_uniform_long_series_and_places_the_default_against_it(out):
    """The long runs (phi = 1 + 2h) of c/32, c/50, c/80 extrapolate to 1 at order 1; the reference
    grid c50_in200 is +1.0% from it; an angle a grid lacks is '-'."""
    for n, cpc in (("c32_L6", 32), ("c50_L6", 50), ("c80_L6", 80), ("c50_in200", 200)):
        out(n, _forces_case(cpc, 2.0))
        out(f"{n}_long.a40-50", _forces_case(cpc, 2.0, alphas=[40, 50]))
    out("c32_L6_long.a30", _forces_case(32, 2.0, alphas=[30]))
    rows = _rows(T.long_table(), ("| 3", "| 4"))
    assert rows["40cD"][-3:-1] == ["1.00", "1.0000"] and rows["40cD"][-1].rstrip(" |") == "+1.0%"
    assert rows["40cD"][-5:-3] == ["-", "-"]  # no c50_in100: no local family
    assert rows["30cL"][4:6] == ["-", "-"] and rows["30cL"][-1].rstrip(" |") == "-"  # c/50 lacks 30 deg


def test_the_finest_local_table_extrapolates_c100_c200_c400_at_the_computed_angles(out):
    """With c/400 over the plate at two angles, c/100, c/200, c/400 (phi = 1 + 2h) extrapolate to 1
    at order 1 and the reference grid is +1.0% from it; the histories' differences halve with h."""
    assert T.finest_local_table() == []
    for n, cpc in (("c32_L6", 32), ("c50_L6", 50), ("c80_L6", 80), ("c50_in100", 100), ("c50_in200", 200)):
        out(n, _forces_case(cpc, 2.0))
    out("c50_in400.a0-10", _forces_case(400, 2.0, alphas=[0, 10]))
    table = T.finest_local_table()
    k = next(i for i, r in enumerate(table) if r.startswith("The force histories"))
    rows = [r.split(" | ") for r in table[:k] if r.startswith("| 10 ")]
    assert len(rows) == 2  # cL and cD at 10 deg
    assert rows[0][5:8] == ["1.00", "1.0000", "+1.0%"]
    assert rows[0][8] == "1.0000 (c/32-c/80)" and rows[0][10] == "+0.5%"
    # (1/100 - 1/200) / (1/200 - 1/400) = 2; no lift at 0 deg
    hist = {r.split(" | ")[0][2:]: r.rstrip(" |").split(" | ")[1:] for r in table[k:] if r[:3] in ("| 0", "| 1")}
    rms = np.sqrt(np.mean((1 + np.sin(np.arange(150, 351) * 0.1)) ** 2))
    assert hist["10"] == [f"{0.01 * rms:.4f}", f"{0.005 * rms:.4f}", "2.00", f"{0.02 * rms:.4f}", f"{0.01 * rms:.4f}", "2.00"]
    assert hist["0"][:3] == ["-", "-", "-"] and hist["0"][5] == "2.00"
    shifted = _forces_case(400, 2.0, alphas=[0, 10])
    shifted["per_alpha"]["10"]["t"] = (np.asarray(shifted["per_alpha"]["10"]["t"]) + 0.05).tolist()
    out("c50_in400.a0-10", shifted)
    with pytest.raises(ValueError, match="at 10 deg: the three grids' histories are not sampled at the same times"):
        T.finest_local_table()


def test_the_impulsive_start_is_the_courant_rules_or_start_substeps_and_a_diverged_case_writes_nothing(monkeypatch):
    """Without ``start_substeps`` the start is one ``advance`` (the Courant rule's steps), bit for
    bit; with it, the first control step is that many equal time steps of control_dt /
    start_substeps; a forces case whose forces turn non-finite raises (the divergence injected)."""
    p = CfdParams(**C16)
    angles = np.array([10.0, 40.0])
    ref = PlateSolver(p, plates=2)
    ref.set_body([0, 0], [-p.speed0, 0], -np.radians(angles))
    ref.advance(0.0, free=False)
    s = C.impulsive_start(p, angles)
    np.testing.assert_array_equal(np.concatenate(s.coefficients()), np.concatenate(ref.coefficients()))
    np.testing.assert_array_equal(s.last_substeps, ref.last_substeps)

    fine = PlateSolver(p, plates=2)
    fine.set_body([0, 0], [-p.speed0, 0], -np.radians(angles))
    for _ in range(6):
        fine.substep(np.zeros(2), fine.vel.copy(), 6)
    s = C.impulsive_start(p, angles, start_substeps=6)
    np.testing.assert_array_equal(np.concatenate(s.coefficients()), np.concatenate(fine.coefficients()))
    np.testing.assert_array_equal(s.last_substeps, [6, 6])
    assert s.t[0] == pytest.approx(p.control_dt, rel=1e-12)
    assert not np.allclose(np.concatenate(fine.coefficients()), np.concatenate(ref.coefficients()), rtol=1e-6)

    res = C.forces_case({**C16, "t_end": 0.2, "t_start": 0.0, "start_substeps": 6}, alphas=[40])
    assert res["start_substeps"] == 6 and "start_substeps" not in res["params"]

    advance = PlateSolver.advance

    def diverges(self, *args, **kwargs):
        advance(self, *args, **kwargs)
        self.force[:] = np.nan

    monkeypatch.setattr(PlateSolver, "advance", diverges)
    with pytest.raises(RuntimeError, match=r"diverged at alpha \[40\]"):
        C.forces_case({**C16, "t_end": 0.06, "t_start": 0.0}, alphas=[40])


def test_the_start_table_compares_the_resolved_start_with_the_default_at_its_angles(out):
    """c50_in200_start at one angle against c50_in200 (means 1 + 2/200 = 1.01 and 1 + 2/400 =
    1.005): -0.50%, in SE units (0.001 each) -3.5."""
    out("c50_in200", _forces_case(200, 2.0))
    assert T.start_table() == []
    out("c50_in200_start.a40", _forces_case(400, 2.0, alphas=[40]))
    rows = [r.split(" | ") for r in T.start_table() if r.startswith("| 40 ")]
    assert [r[:2] for r in rows] == [["| 40", "cL"], ["| 40", "cD"]]
    assert rows[0][2:] == ["1.0100", "1.0050", "-0.50%", "-3.5 |"]
