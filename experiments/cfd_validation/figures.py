"""docs/img/cfd_*.png from the case files: the first series' mean forces beside the paper's fit,
the reference grid's lift histories, the added-mass ratios and the flights."""

from __future__ import annotations

import numpy as np

from experiments.cfd_validation.families import ALPHAS, FAMILIES, T_START, TARGET
from experiments.cfd_validation.numerics import fit
from experiments.cfd_validation.store import ROOT, load

IMG = ROOT / "docs" / "img"


def figures() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    IMG.mkdir(parents=True, exist_ok=True)
    first = FAMILIES["first"].cases
    res = {n: load("forces", n) for n in first}
    if all(res.values()):
        al = np.linspace(0, 60, 100)
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
        for i, qn in enumerate(("cL", "cD")):
            ax[i].plot(al, [fit(x)[i] for x in al], "k-", lw=0.8, label="paper's fit (comparison)")
            for g, mk in zip(first, "os^"):
                pa = res[g]["per_alpha"]
                ax[i].errorbar(ALPHAS, [pa[str(a)][qn]["mean"] for a in ALPHAS], yerr=[2 * pa[str(a)][qn]["se"] for a in ALPHAS],
                               fmt=mk, ms=4, capsize=2, label=f"c/{res[g]['params']['cells_per_chord']}")
            ax[i].set_xlabel(r"$\alpha$ [deg]")
            ax[i].set_ylabel(f"mean ${qn[0].lower()}_{qn[1]}$")
            ax[i].grid(alpha=0.3)
            ax[i].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(IMG / "cfd_polar.png", dpi=120)
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(7, 3.4))
        default = load("forces", "c50_in200")  # the reference grid, when computed; else the first series' c/50
        pa = (default or res["c50_L4"])["per_alpha"]
        for a in ALPHAS:
            ax.plot(pa[str(a)]["t"], pa[str(a)]["cl"], lw=0.8, label=f"{a} deg")
        ax.axvline(T_START, color="k", lw=0.6, ls=":")
        ax.set_xlabel("t U0 / c")
        ax.set_ylabel("$c_L$ (default grid)" if default else "$c_L$ (c/50, 4 levels)")
        ax.set_ylim(-0.5, 3)
        ax.legend(ncol=4, fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(IMG / "cfd_history.png", dpi=120)
        plt.close(fig)
    imp = {n: load("impulsive", n) for n in ("midpoint", "ends", "ends_r2")}  # the marker layouts (ends, ends_r2: archived)
    if any(imp.values()):
        fig, ax = plt.subplots(figsize=(5.5, 3.4))
        for n, r in imp.items():
            if r:
                h = [1 / g["cells_per_chord"] for g in r["grids"]]
                ax.plot(h, [g["added_mass_ratio"] for g in r["grids"]], "o-", ms=3, label=f"{n}: added mass")
                ax.plot(h, [g["inertia_ratio"] for g in r["grids"]], "s--", ms=3, label=f"{n}: inertia")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_xlabel("h / c")
        ax.set_ylabel("ratio to potential flow")
        ax.set_xlim(left=0)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(IMG / "cfd_added_mass.png", dpi=120)
        plt.close(fig)
    fl = {n: load("flight", n) for n in first}
    if all(fl.values()):
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
        for g, ls in zip(first, ("-", "--", ":")):
            for pl, col in zip(fl[g]["plates"], plt.rcParams["axes.prop_cycle"].by_key()["color"]):
                c = np.array(pl["cfd"])
                ax[0].plot(c[:, 0] / 0.01, c[:, 1] / 0.01, ls, color=col, lw=1, label=pl["name"] if g == "c50_L4" else None)
                if pl["name"] == "hand-made episode":
                    ax[1].plot(np.array(pl["force"])[:, 1], ls, color=col, label=f"c/{fl[g]['params']['cells_per_chord']}")
        lo = np.array(fl["c50_L4"]["plates"][2]["low_order"])
        ax[0].plot(lo[:, 0] / 0.01, lo[:, 1] / 0.01, "k-.", lw=0.8, label="hand-made, low-order")
        ax[0].plot([TARGET[0] / 0.01], [TARGET[1] / 0.01], "r*", ms=10)
        ax[0].set_xlabel("x / c")
        ax[0].set_ylabel("y / c")
        ax[0].legend(fontsize=6)
        ax[1].set_xlabel("control step")
        ax[1].set_ylabel("$F_y$ [N], hand-made episode")
        ax[1].legend(fontsize=7)
        for axi in ax:
            axi.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(IMG / "cfd_flight.png", dpi=120)
        plt.close(fig)
