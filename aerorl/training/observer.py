"""What a training loop tells whoever watches it (TensorBoard, the progress bar): :class:`Observer`.

Both loops (the CLI trainer, :mod:`aerorl.training.loop`, and ``agent.learn()``,
:mod:`aerorl.training.learner`) call the same hooks with the same arguments; an observer changes no
number of the run. Every hook does nothing by default.
"""

from __future__ import annotations


class Observer:
    """The hooks, in the order a loop calls them in."""

    def ticked(self) -> None:
        """After every tick (:func:`aerorl.training.tick.tick`)."""

    def updated(self, metrics: dict, learn, steps) -> None:
        """After a gradient step: its metrics ({name: tensor (E,)}), who learned (bool (E,)) and
        each member's environment steps so far."""

    def episode(self, e: int, stats: dict) -> None:
        """Member e's training episode: ``stats`` has ``steps`` (its environment steps at the episode's
        end), ``return``, ``length`` and ``metrics`` (the episode's means of the update metrics)."""

    def evaluation(self, e: int, steps: int, score: float, won: float | None) -> None:
        """Member e's evaluation after ``steps`` environment steps: its return and the fraction of
        its episodes won (None: the env does not say)."""

    def speed(self, e: int, steps: int, steps_per_second: float) -> None:
        """Member e's environment steps per second of wall time, at ``steps``."""

    def close(self) -> None:
        """The loop is over (also when it stopped on a signal)."""


def notify(observers, hook: str, *args) -> None:
    """Call ``hook`` of every observer."""
    for o in observers:
        getattr(o, hook)(*args)
