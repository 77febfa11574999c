"""The snapshot evaluation of the training protocol: after each training episode of a member, a
copy of its policy at that instant (a *snapshot*) runs one deterministic episode per evaluation
target on plates of its own, one control step per tick, while the member goes on training.

Each member moves through the phases TRAIN -> (WAIT ->) TRAIN ... -> TRAINED -> DONE: a member that
ends a training episode while its previous snapshot is still being evaluated WAITs (no step, no
update) until that evaluation is over; TRAINED: all its episodes are trained, its last evaluation
runs; DONE: nothing left.
"""

from __future__ import annotations

import numpy as np

from aerorl.envs.batch import GliderBatch
from aerorl.envs.task import WON
from aerorl.training.rollout import Rollout

# member phases: training; waiting for its evaluation slot; all episodes trained (evaluations may
# still run); finished.
TRAIN, WAIT, TRAINED, DONE = 0, 1, 2, 3


class SnapshotEvaluator:
    """Evaluates snapshots of the E members of ``agent`` on K targets each (``env``: E * K plates).

    ``phase`` (E,): each member's phase; ``busy`` (E,): a snapshot of the member is being
    evaluated, of the training episode ``of[e]`` (its statistics); ``pending[e]``: the statistics
    of an episode whose snapshot waits for the slot.
    """

    def __init__(self, agent, env: GliderBatch, targets: np.ndarray):
        self.agent, self.env, self.targets = agent, env, targets
        self.E, self.K = agent.members, len(targets)
        self.rollout = Rollout(env, self.E)
        self.snapshot = agent.actor_snapshot()  # member e's rows: its snapshot under evaluation
        self.phase = np.full(self.E, TRAIN)
        self.busy = np.zeros(self.E, dtype=bool)
        self.of = [None] * self.E
        self.pending = [None] * self.E

    def plates(self, e: int) -> np.ndarray:
        return np.arange(e * self.K, (e + 1) * self.K)

    # ------------------------------------------------------------------ the phase machine
    def episode_ended(self, e: int, stats: dict, trained: bool) -> None:
        """Member e ended a training episode (``trained``: its last one): evaluate a snapshot now,
        or make the member wait for its evaluation slot."""
        if self.busy[e]:
            self.pending[e] = stats
            self.phase[e] = WAIT
        else:
            self._start(e, stats)
            self.phase[e] = TRAINED if trained else TRAIN

    def release(self, e: int, trained: bool) -> None:
        """After member e's finished evaluation was read: start the waiting one, or end the member."""
        self.busy[e] = False
        self.of[e] = None
        if self.phase[e] == WAIT:
            self._start(e, self.pending[e])
            self.pending[e] = None
            self.phase[e] = TRAINED if trained else TRAIN
        elif self.phase[e] == TRAINED:
            self.phase[e] = DONE

    def _start(self, e: int, stats: dict) -> None:
        self.agent.copy_member(self.snapshot, self.agent.actor, e)
        self.rollout.start(self.plates(e), self.targets)
        self.busy[e] = True
        self.of[e] = stats

    # ------------------------------------------------------------------ stepping
    def tick(self) -> list[int]:
        """One control step of every running evaluation; returns the members whose evaluation ended."""
        self.rollout.step(self.agent, self.snapshot)
        return [e for e in np.flatnonzero(self.busy) if not self.rollout.active[self.plates(e)].any()]

    def result(self, e: int) -> tuple[dict, float, float]:
        """(statistics of the evaluated training episode, evaluation return: the mean over the K
        targets, fraction of targets reached) of member e's ended evaluation."""
        sl = self.plates(e)
        return self.of[e], float(self.rollout.ret[sl].mean()), float(np.mean(self.rollout.code[sl] == WON))

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        r = self.rollout
        return {"snapshot": self.snapshot.state_dict(), "env": self.env.state_dict(), "phase": self.phase,
                "busy": self.busy, "active": r.active, "return": r.ret.reshape(self.E, self.K),
                "code": r.code.reshape(self.E, self.K), "of": self.of, "pending": self.pending}

    def load_state_dict(self, state: dict) -> None:
        self.env.load_state_dict(state["env"])
        r = self.rollout
        r.obs = self.env.observe()
        r.active, r.ret, r.code = state["active"].copy(), state["return"].reshape(-1).copy(), state["code"].reshape(-1).copy()
        self.phase, self.busy = state["phase"].copy(), state["busy"].copy()
        self.snapshot.load_state_dict(state["snapshot"])
        self.of, self.pending = list(state["of"]), list(state["pending"])
