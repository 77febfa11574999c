"""The flight study's plates: free plates, the hand-made episode that reaches B on the low-order
model, and the actions of the archived CFD test episodes (also replayed by benchmarks/cfd_step.py)."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import numpy as np

from aerorl.quasi_steady import PlateParams, QuasiSteadyPhysics
from experiments.cfd_validation.families import TARGET

ROOT = Path(__file__).resolve().parents[2]
ARCHIVE = ROOT / "docs" / "results" / "study" / "archive_solver1" / "cfd"  # the first-generation CFD trials


def archived_episodes() -> list[list[float]]:
    """Pitch rates [rad/s] of the archived CFD test episodes."""
    seqs = []
    for tar in sorted(ARCHIVE.glob("*.tar.xz")):
        with tarfile.open(tar) as tf:
            for m in tf.getmembers():
                if m.name.endswith("test_trajectory.csv"):
                    rows = np.genfromtxt(io.BytesIO(tf.extractfile(m).read()), delimiter=",", names=True, dtype=None, encoding="utf-8")
                    a = np.asarray(rows["action"], dtype=float)
                    seqs.append((500.0 * a[np.isfinite(a)]).tolist())
    return seqs


def hand_made_rates(n=150):
    """A bang-bang pitch-rate sequence that reaches B = (-2c, 0.2c) on the low-order model.

    k_up steps at -500 rad/s (nose up), k_hold at 0, k_down at +500 rad/s, then 0; all
    combinations on the batched low-order model; the one passing closest to B, cut there.
    """
    combos = [(a, b, d) for a in range(1, 30) for b in range(0, 60, 2) for d in range(0, 30)]
    N = len(combos)
    rates = np.zeros((N, n))
    for i, (a, b, d) in enumerate(combos):
        rates[i, :a] = -500.0
        rates[i, a + b:a + b + d] = 500.0
    q = QuasiSteadyPhysics(PlateParams(density_ratio=30.0))
    st = q.reset(np.tile([0, 0, -10.0, 0, 0], (N, 1)))
    tgt = np.array(TARGET)
    best_d = np.hypot(*(st[:, :2] - tgt).T)
    best_k = np.zeros(N, dtype=int)
    alive = np.ones(N, dtype=bool)
    for k in range(n):
        st = q.advance(rates[:, k])
        d = np.hypot(st[:, 0] - tgt[0], st[:, 1] - tgt[1])
        better = alive & (d < best_d)
        best_d[better], best_k[better] = d[better], k + 1
        alive &= st[:, 0] - tgt[0] > 0
    i = int(np.argmin(best_d))
    return rates[i, :best_k[i]].tolist()


def flight_plates() -> list[dict]:
    plates = [{"name": "free, density 30", "density_ratio": 30.0, "rates": [0.0] * 150},
              {"name": "free, density 5", "density_ratio": 5.0, "rates": [0.0] * 150},
              {"name": "hand-made episode", "density_ratio": 30.0, "rates": hand_made_rates()}]
    for j, r in enumerate(archived_episodes()):
        plates.append({"name": f"archived episode {j}", "density_ratio": 30.0, "rates": r})
    return plates


def low_order_path(rates, density_ratio):
    q = QuasiSteadyPhysics(PlateParams(density_ratio=density_ratio))
    st = [q.reset(np.array([[0, 0, -10.0, 0, 0]]))[0]]
    for r in rates:
        st.append(q.advance(np.array([r]))[0])
    return np.array(st)
