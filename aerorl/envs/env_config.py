"""The ``env`` node of the training configuration, besides its task and its physics.

``env.task`` holds :class:`~aerorl.envs.task.TaskConfig`'s fields, ``env.physics`` the low-order
model's (:class:`~aerorl.quasi_steady.PlateParams`), ``env.cfd`` the CFD client's
(:class:`~aerorl.cfd.client.CfdConnection`) and ``env.cfd.solver`` the solver's
(:class:`~aerorl.cfd.solver.CfdParams`). :class:`EnvConfig` declares the rest: which physics, the
noise on the actions, and the target sets of the evaluations and the final tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from aerorl.envs.physics import PHYSICS_MODELS
from aerorl.envs.task import EVAL_SETS
from aerorl.kinds import Boolean, Choice, ListOf, Number, Text, check_fields, setting

TARGET_SETS = ("fixed", "random100", *sorted(EVAL_SETS))  # the names env.eval_set and env.test_sets take
_SET = Choice(*TARGET_SETS)


@dataclass
class EnvConfig:
    """The keys of the ``env`` node besides ``task``, ``physics`` and ``cfd``. Defaults: Task 1 on the low-order model.

    Attributes:
        name: a label of the environment (``conf/env/NAME.yaml`` sets its own).
        physics_model: ``low_order`` (reads ``env.physics``) or ``cfd`` (reads ``env.cfd``).
        action_noise: std of the Gaussian noise on the pitch rate, a fraction of ``pitch_rate_max``.
        eval_set: the target set of the evaluation after each training episode.
        test_sets: the target sets of the final tests; the first decides won or lost.
        test_best_policy: test the best policy by evaluation score (Task 2) instead of the final one.
    """

    name: str = setting("low_order", Text("a label"))
    physics_model: str = setting("low_order", Choice(*PHYSICS_MODELS))
    action_noise: float = setting(0.0, Number(0.0, what="a standard deviation, fraction of pitch_rate_max"))
    eval_set: str = setting("fixed", Choice(*TARGET_SETS, what="the eval set of the evaluation after each episode"))
    test_sets: Sequence[str] = setting(("fixed",), ListOf(_SET, what="a non-empty list of target sets among "
                                                          f"{', '.join(TARGET_SETS)} (the first decides won/lost)"))
    test_best_policy: bool = setting(False, Boolean())

    def __post_init__(self):
        check_fields(self, "env.")
