"""What the trainer keeps of its members' evaluations: :class:`EvalRecords`, the rows of each
member's eval.csv (:data:`aerorl.run_format.EVAL_COLUMNS`) and its best policy by evaluation score
(Task 2 tests that one: ``env.test_best_policy``)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from aerorl import run_format as rf


class EvalRecords:
    """``history[e]``: member e's rows of eval.csv; ``best[e]``: (score, episode, actor state) of its
    best evaluation so far (a later one replaces it only with a higher score)."""

    def __init__(self, members: int):
        self.E = int(members)
        self.history: list[list] = [[] for _ in range(self.E)]
        self.best: list[tuple] = [(-np.inf, -1, None) for _ in range(self.E)]

    def add(self, e: int, stats: dict, score: float, won: float, actor_state: Callable[[], dict]) -> None:
        """Member e's evaluation of the training episode ``stats`` (episode, steps, return, length);
        ``actor_state()`` is called for the snapshot's actor only where it is the best so far."""
        ep = stats["episode"]
        self.history[e].append([ep, stats["steps"], stats["return"], stats["length"], score, won])
        if score > self.best[e][0]:
            self.best[e] = (score, ep, actor_state())

    def rows(self, e: int) -> np.ndarray:
        """Member e's eval.csv as an array (episodes, len(EVAL_COLUMNS))."""
        return np.array(self.history[e]) if self.history[e] else np.zeros((0, len(rf.EVAL_COLUMNS)))

    def slowest(self) -> int:
        """The evaluations of the member that has the fewest."""
        return min(len(h) for h in self.history)

    def last(self) -> list[tuple[float, float]]:
        """Each member's last (evaluation return, fraction won); NaN where it has none."""
        return [(h[-1][4], h[-1][5]) if h else (np.nan, np.nan) for h in self.history]

    def state_dict(self) -> dict:
        return {"history": self.history, "best": [[b[0], b[1]] for b in self.best], "best_actors": [b[2] for b in self.best]}

    def load_state_dict(self, state: dict) -> None:
        history = [list(h) for h in state["history"]]
        best = [(s, ep, st) for (s, ep), st in zip(state["best"], state["best_actors"], strict=True)]
        if len(history) != self.E or len(best) != self.E:
            raise ValueError(f"records of {len(history)} members, expected {self.E}")
        self.history, self.best = history, best
