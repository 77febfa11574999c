"""The agents' per-step metrics (losses, Q, temperature...) averaged over each training episode."""

from __future__ import annotations

import numpy as np
import torch


class EpisodeMetrics:
    """Sums and counts, per member, of the metrics of the gradient steps of its current episode.

    Kept on the host as numpy arrays: a step's metrics come over in one transfer (one stacked
    tensor), and a few element-wise sums of E numbers cost about a microsecond each in numpy
    against several as tensor operations (the same float32 additions, so the same sums)."""

    def __init__(self, members: int, device):
        self.E, self.device = members, device
        self.sums, self.counts = {}, {}

    def add(self, metrics: dict, mask: np.ndarray) -> None:
        """Add this step's metrics of the members in ``mask`` (NaN entries: not applicable, skipped).
        A metric is one value per member (E,), or one for all of them."""
        if not metrics:
            return
        keys = list(metrics)
        rows = torch.stack([torch.broadcast_to(torch.as_tensor(metrics[k]).detach(), (self.E,)) for k in keys]).cpu().numpy()
        m = np.asarray(mask, dtype=bool)
        zero = rows.dtype.type(0.0)
        for k, v in zip(keys, rows):
            if k not in self.sums:
                self.sums[k] = np.zeros(self.E, dtype=np.float32)
                self.counts[k] = np.zeros(self.E, dtype=np.float32)
            ok = m & np.isfinite(v)
            self.sums[k] += np.where(ok, v, zero)
            self.counts[k] += ok

    def pop(self, e: int) -> dict:
        """Member e's episode means, and a fresh start for its next episode."""
        out = {}
        for k, s in self.sums.items():
            if self.counts[k][e] > 0:
                out[k] = float(s[e]) / float(self.counts[k][e])
            s[e] = 0.0
            self.counts[k][e] = 0
        return out

    def state_dict(self) -> dict:
        return {"sums": {k: torch.from_numpy(v.copy()) for k, v in self.sums.items()},
                "counts": {k: torch.from_numpy(v.copy()) for k, v in self.counts.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.sums = {k: np.array(v.detach().cpu().numpy(), dtype=np.float32) for k, v in state["sums"].items()}
        self.counts = {k: np.array(state["counts"][k].detach().cpu().numpy(), dtype=np.float32) for k in self.sums}
