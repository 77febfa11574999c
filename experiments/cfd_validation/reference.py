"""The h -> 0 reference of each mean (docs/cfd.md, *Validation*, "The reference of each mean").

From c/50, c/80, c/128 of the uniform 6-level series where c/128 is computed at that angle, else
from c/32, c/50, c/80. Where the c/50-c/128 series is not clean and the jump-corrected c/50, c/80,
c/128 (the archived family sj_fine) is, the corrected series' h -> 0: the two boundaries converge
to one limit wherever both are clean.
"""

from __future__ import annotations

from experiments.cfd_validation.families import FAMILIES
from experiments.cfd_validation.numerics import celik, clean
from experiments.cfd_validation.store import load, part_angles

UNIFORM = FAMILIES["uniform"].cases[:3]  # the uniform series below c/128: c32_L6, c50_L6, c80_L6


def reference(a: int, qn: str, uniform: dict, fine: dict, corrected: bool = True) -> tuple[dict, str]:
    """celik()'s dict of one mean's reference and where it comes from. ``uniform``: the loaded
    cases of UNIFORM by name; ``fine``: part_angles("c128_L6"); ``corrected``: whether the
    jump-corrected series may stand in."""
    hs = FAMILIES["uniform"].h[1:] if a in fine else FAMILIES["uniform"].h[:3]
    names = UNIFORM[1:] if a in fine else UNIFORM
    vals = [uniform[n]["per_alpha"][str(a)][qn]["mean"] for n in names] + ([fine[a][qn]["mean"]] if a in fine else [])
    c = celik(list(hs), vals)
    if corrected and a in fine and not clean(c):
        *coarse, finest = FAMILIES["sj_fine"].cases
        sj, fine_sj = [load("forces", n) for n in coarse], part_angles(finest)
        if all(sj) and a in fine_sj:
            alt = celik(list(hs), [r["per_alpha"][str(a)][qn]["mean"] for r in sj] + [fine_sj[a][qn]["mean"]])
            if clean(alt):
                return alt, "c/50-c/128 sj"
    return c, "c/50-c/128" if a in fine else "c/32-c/80"
