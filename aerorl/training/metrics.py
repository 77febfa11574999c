"""The agents' per-step metrics (losses, Q, temperature...) averaged over each training episode."""

from __future__ import annotations

import numpy as np
import torch


class EpisodeMetrics:
    """Sums and counts, per member, of the metrics of the gradient steps of its current episode."""

    def __init__(self, members: int, device):
        self.E, self.device = members, device
        self.sums, self.counts = {}, {}

    def add(self, metrics: dict, mask: np.ndarray) -> None:
        """Add this step's metrics of the members in ``mask`` (NaN entries: not applicable, skipped)."""
        m = torch.as_tensor(mask, device=self.device)
        for k, v in metrics.items():
            if k not in self.sums:
                self.sums[k] = torch.zeros(self.E, device=self.device)
                self.counts[k] = torch.zeros(self.E, device=self.device)
            ok = m & torch.isfinite(v)
            self.sums[k] += torch.where(ok, v.detach(), 0.0)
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
        return {"sums": {k: v.cpu() for k, v in self.sums.items()}, "counts": {k: v.cpu() for k, v in self.counts.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.sums = {k: v.to(self.device, copy=True) for k, v in state["sums"].items()}  # its own, not the state's
        self.counts = {k: state["counts"][k].to(self.device, dtype=torch.float32, copy=True) for k in self.sums}
