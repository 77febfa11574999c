"""The progress bar of a training loop, an observer (:class:`aerorl.training.observer.Observer`).

:class:`ProgressBar` counts the trainer's evaluations (one per training episode of each member) or
``learn``'s steps, and shows the last evaluation: its return and whether it won (one member), or of
an ensemble the members whose last evaluation won every episode (of E) and the mean and minimum of
their last evaluation returns. :class:`TickMeter` adds, for a CFD run, the progress inside its
episodes.
"""

from __future__ import annotations

import time

import numpy as np

from aerorl.training.observer import Observer


def evaluation_postfix(returns: np.ndarray, won: np.ndarray) -> dict:
    """What the bar shows of the members' last evaluations (NaN: none yet)."""
    seen = np.isfinite(returns)
    if not seen.any():
        return {}
    if len(returns) == 1:
        out = {"eval_return": f"{returns[0]:.1f}"}
        if np.isfinite(won[0]):
            out["won"] = "yes" if won[0] == 1.0 else "no"
        return out
    r, w = returns[seen], won[seen]
    out = {"won": f"{int((w == 1.0).sum())}/{len(returns)}"} if np.isfinite(w).any() else {}
    return {**out, "eval_mean": f"{r.mean():.1f}", "eval_min": f"{r.min():.1f}"}


class ProgressBar(Observer):
    """A tqdm bar of ``total`` units from ``initial``, advanced by each evaluation (``unit="ep"``)
    or each tick (``unit="step"``); ``last``: the members' last (return, won) before this process
    (a resumed run), NaN where none."""

    def __init__(self, total: int, initial: int, desc: str, unit: str, members: int, last=None):
        from tqdm import tqdm

        self.unit = unit
        self.last_eval, self.last_won = np.full(members, np.nan), np.full(members, np.nan)
        for e, (score, won) in enumerate(last or []):
            self.last_eval[e], self.last_won[e] = score, won
        self.bar = tqdm(total=int(total), initial=int(initial), desc=desc, unit=unit, dynamic_ncols=True)
        if members > 1:
            self.bar.set_postfix(self.postfix())

    def postfix(self) -> dict:
        return evaluation_postfix(self.last_eval, self.last_won)

    def ticked(self) -> None:
        if self.unit == "step":
            self.bar.update(1)

    def evaluation(self, e: int, steps: int, score: float, won: float | None) -> None:
        self.last_eval[e], self.last_won[e] = score, np.nan if won is None else won
        if self.unit == "ep":
            self.bar.update(1)
        self.bar.set_postfix(self.postfix())

    def close(self) -> None:
        self.bar.close()


class TickMeter(Observer):
    """A CFD run's progress inside its episodes, on ``progress``'s bar (every 2 s): the control step
    of member 0's training episode, the measured time per tick (every plate's control step, the
    gradient steps), and the time left at that cost (the episodes left at the mean length so far,
    or the task's max_steps before any)."""

    EVERY = 2.0  # seconds between updates

    def __init__(self, progress: ProgressBar, trainer):
        self.progress, self.tr = progress, trainer
        self.t0 = self.last = time.perf_counter()
        self.n = 0

    def ticked(self) -> None:
        self.n += 1
        now = time.perf_counter()
        if now - self.last < self.EVERY:
            return
        self.last = now
        tr = self.tr
        per = (now - self.t0) / self.n
        lengths = [row[3] for h in tr.records.history for row in h]
        mean_len = float(np.mean(lengths)) if lengths else float(tr.task.cfg.max_steps)
        left = max(int(tr.cfg.episodes) - int(tr.episode.min()), 0) * mean_len * per
        h, m = divmod(int(left) // 60, 60)
        shown = self.progress.postfix()
        if tr.E == 1:  # the ensemble's won k/E stays; one member's won (the last evaluation's) goes
            shown.pop("won", None)
        self.progress.bar.set_postfix({**shown, "step": int(tr.members.ep_length[0]), "s/tick": f"{per:.2f}",
                                       "left": f"~{h}:{m:02d}"})
