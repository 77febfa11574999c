"""TensorBoard logging shared by the trainer and ``learn``: :class:`TensorBoard`, the loops' observer
(training episodes, evaluations, the agents' metrics every N gradient steps, speed), the run's
configuration as text, and its hyper-parameters with its final metrics for the HParams tab.

Scalar names (docs/outputs.md): the per-episode means keep :data:`aerorl.run_format.TENSORBOARD_NAMES`
(``loss/critic``, ...); the means over every N gradient steps are logged as ``updates/<metric>``
(``updates/critic_loss``, ``updates/actor_loss``, ``updates/q``, ``updates/alpha``,
``updates/entropy``); the final metrics as ``final/<name>`` (``final/won``, ``final/test_return``).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from aerorl import run_format as rf
from aerorl.training.metrics import EpisodeMetrics
from aerorl.training.observer import Observer

UPDATES_PREFIX = "updates/"
FINAL_PREFIX = "final/"


def updates_name(metric: str) -> str:
    """The TensorBoard name of an agent metric's mean over N gradient steps."""
    return UPDATES_PREFIX + metric


class StepMetrics(EpisodeMetrics):
    """Sums of the agents' metrics over windows of ``every`` gradient steps, per member.

    :meth:`add` returns the members whose window just completed; :meth:`pop` gives their means.
    Host-side sums (see :class:`EpisodeMetrics`), read when a window completes. Not part of a
    checkpoint: a resumed run starts new windows."""

    def __init__(self, members: int, every: int, device):
        super().__init__(members, device)
        self.every = int(every)
        self.steps = np.zeros(members, dtype=np.int64)

    def add(self, metrics: dict, mask) -> np.ndarray:
        super().add(metrics, mask)
        self.steps += np.asarray(mask, dtype=bool)
        return np.flatnonzero(self.steps >= self.every)

    def pop(self, e: int) -> dict:
        self.steps[e] = 0
        return super().pop(e)


def log_updates(writer, means: dict, step: int) -> None:
    for k, v in means.items():
        writer.add_scalar(updates_name(k), v, step)


def _hparam_value(v):
    if isinstance(v, (bool, int, float, str)):
        return v
    if v is None:
        return "none"
    if isinstance(v, (list, tuple)):
        return ",".join(str(x) for x in v)
    return str(v)


def flat_hparams(d: dict, prefix: str = "") -> dict:
    """A nested dict as TensorBoard hyper-parameters: ``a.b`` keys, values bool/int/float/str."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flat_hparams(v, key + "."))
        else:
            out[key] = _hparam_value(v)
    return out


def log_hparams(writer, hparams: dict, metrics: dict, step: int) -> None:
    """Write ``hparams`` and ``metrics`` ({name: number}, logged as ``final/<name>`` scalars at
    ``step``) to ``writer``'s own run, so that TensorBoard's HParams tab lists this run with them
    (``SummaryWriter.add_hparams`` would write them to a separate sub-run)."""
    from torch.utils.tensorboard.summary import hparams as hparams_summary

    named = {FINAL_PREFIX + k: float(v) for k, v in metrics.items()}
    exp, ssi, sei = hparams_summary(flat_hparams(hparams), named)
    fw = writer._get_file_writer()  # noqa: SLF001 - the writer's own event file
    for s in (exp, ssi, sei):
        fw.add_summary(s)
    for k, v in named.items():
        writer.add_scalar(k, v, step)


def log_config_text(writer, text: str) -> None:
    """The resolved configuration (YAML) as TensorBoard text (tab TEXT, tag ``config``)."""
    writer.add_text("config", "\n".join("    " + line for line in text.splitlines()))


class TensorBoard(Observer):
    """One event file per member (``dirs[e]``), written lazily: ``purge(e)`` gives the step from which
    events already in member e's file are dropped (a resumed run: those after its checkpoint; None:
    none), asked when the member's writer is opened. ``every`` > 0: the means of the agents'
    metrics over every ``every`` gradient steps as ``updates/*`` (``device``: the metrics')."""

    def __init__(self, dirs: list, purge: Callable[[int], int | None], every: int = 0, device="cpu"):
        self.dirs, self.purge = list(dirs), purge
        self.windows = StepMetrics(len(self.dirs), every, device) if every else None
        self._writers = None

    def writer(self, e: int):
        if self._writers is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writers = [SummaryWriter(str(d), purge_step=self.purge(i)) for i, d in enumerate(self.dirs)]
        return self._writers[e]

    def opened(self) -> bool:
        return self._writers is not None

    def updated(self, metrics: dict, learn, steps) -> None:
        if self.windows is not None:
            for e in self.windows.add(metrics, learn):
                log_updates(self.writer(e), self.windows.pop(e), int(steps[e]))

    def episode(self, e: int, stats: dict) -> None:
        w, step = self.writer(e), stats["steps"]
        w.add_scalar(rf.TB_TRAIN_RETURN, stats["return"], step)
        w.add_scalar(rf.TB_TRAIN_LENGTH, stats["length"], step)
        for k, v in stats["metrics"].items():
            w.add_scalar(rf.TENSORBOARD_NAMES.get(k, k), v, step)

    def evaluation(self, e: int, steps: int, score: float, won: float | None) -> None:
        w = self.writer(e)
        w.add_scalar(rf.TB_EVAL_RETURN, score, steps)
        if won is not None:
            w.add_scalar(rf.TB_EVAL_WON, won, steps)

    def speed(self, e: int, steps: int, steps_per_second: float) -> None:
        self.writer(e).add_scalar(rf.TB_STEPS_PER_SECOND, steps_per_second, steps)

    def text(self, e: int, yaml: str) -> None:
        log_config_text(self.writer(e), yaml)

    def hparams(self, e: int, hparams: dict, metrics: dict, step: int) -> None:
        log_hparams(self.writer(e), hparams, metrics, step)

    def close(self) -> None:
        for w in self._writers or []:
            w.close()
