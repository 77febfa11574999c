"""Training: the loop of the paper's protocol and its parts.

=================  ===========================================================================
``loop``           :class:`Trainer`: the protocol's loop and the outputs of a run
``tick``           :func:`tick`: one control step of every member, shared by the loop and ``learn``
``observer``       :class:`Observer`: what both loops tell TensorBoard and the progress bar
``progress``       :class:`ProgressBar`, :class:`TickMeter`: the progress bar, an observer
``tblog``          :class:`TensorBoard`: the TensorBoard observer and hyper-parameters
``evaluator``      :class:`SnapshotEvaluator`: snapshot evaluation and the members' phases
``rollout``        the deterministic rollout (evaluation, final test, re-tests): :func:`test_policy`
``checkpoint``     the composed state of a trainer written to and read from ``checkpoint/``
``recorder``       :class:`TrainingRecorder`: member 0's training episodes (``record_training``)
``records``        :class:`EvalRecords`: each member's eval.csv rows and best policy
``metrics``        the agents' per-step metrics averaged over each episode
``signals``        :class:`CheckpointOnSignal`: SIGTERM / Ctrl-C write a checkpoint first
``settings``       what the configuration means to the agent, results.json and a resume
=================  ===========================================================================

The files a run writes are defined in :mod:`aerorl.run_format`. The package imports the parts
below the loop only (``aerorl.training.loop.Trainer``, re-exported by :mod:`aerorl.trainer`, is
the top of the training stack): an agent's ``learn`` (:mod:`aerorl.training.learner`) uses
these parts without importing the loop, so that the import graph has no cycle.
"""

from aerorl.training.evaluator import DONE, TRAIN, TRAINED, WAIT, SnapshotEvaluator
from aerorl.training.recorder import TrainingRecorder, load_training_paths
from aerorl.training.rollout import Rollout, deterministic_actions, test_policy
from aerorl.training.settings import agent_kwargs, key_settings, run_config
from aerorl.training.signals import CheckpointOnSignal

__all__ = ["DONE", "TRAIN", "TRAINED", "WAIT", "CheckpointOnSignal", "Rollout", "SnapshotEvaluator",
           "TrainingRecorder", "agent_kwargs", "deterministic_actions", "key_settings", "load_training_paths",
           "run_config", "test_policy"]
