"""The trainer's public names, kept where they have always been imported from.

The training protocol lives in :mod:`aerorl.training` (loop, snapshot evaluator, rollout,
checkpoint, recorder, signals); the run directory's files in :mod:`aerorl.run_format`. This module
re-exports them (``from aerorl.trainer import Trainer, test_policy, agent_kwargs, ...``) and holds
:func:`validate`, the check of a run's configuration.
"""

from __future__ import annotations

from aerorl.agents.base import OffPolicyAgent
from aerorl.run_format import CHECKPOINT, TRAINING_PATHS
from aerorl.training import (DONE, TRAIN, TRAINED, WAIT, CheckpointOnSignal, TrainingRecorder, agent_kwargs, key_settings,
                             load_training_paths, test_policy)
from aerorl.training.loop import Trainer

member_seed = OffPolicyAgent.member_seed

__all__ = ["CHECKPOINT", "DONE", "TRAIN", "TRAINED", "TRAINING_PATHS", "WAIT", "CheckpointOnSignal",
           "Trainer", "TrainingRecorder", "agent_kwargs", "key_settings", "load_training_paths", "member_seed",
           "test_policy", "validate"]


def validate(cfg) -> None:
    """Fail before training on bad input, naming the key (as typed) and what is allowed: the checks
    of :mod:`aerorl.config_schema`, one per kind of key."""
    from aerorl.config_schema import validate as check_config

    check_config(cfg)
