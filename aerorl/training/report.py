"""What a run tells its user besides its files: its place in a multirun (job k of N) and its
summary in the job's log file (Hydra's ``<job name>.log``, e.g. ``train.log``)."""

from __future__ import annotations

import logging
from pathlib import Path

log = logging.getLogger("aerorl.train")


def job_position() -> tuple[int, int | None] | None:
    """(k, N) of this Hydra multirun job (k from 1; N None when the sweep's size cannot be told),
    or None outside a multirun. N counts the jobs of the basic sweeper's overrides, read from the
    sweep directory's ``multirun.yaml``."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode
    except ImportError:  # pragma: no cover
        return None
    if not HydraConfig.initialized():
        return None
    hc = HydraConfig.get()
    if hc.mode != RunMode.MULTIRUN or hc.job.get("num") is None:
        return None
    k = int(hc.job.num) + 1
    try:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser
        from omegaconf import OmegaConf

        sweep = OmegaConf.load(Path(hc.sweep.dir) / "multirun.yaml")
        parsed = OverridesParser.create().parse_overrides(list(sweep.hydra.overrides.task))
        n = sum(len(batch) for batch in BasicSweeper.split_arguments(parsed, None))
    except Exception:  # noqa: BLE001 - another sweeper, a missing file: the count is only informative
        n = None
    return k, (n if n is not None and n >= k else None)


def job_label() -> str:
    """``job k/N`` in a multirun (``job k`` when N is unknown), else an empty string."""
    pos = job_position()
    if pos is None:
        return ""
    k, n = pos
    return f"job {k}/{n}" if n else f"job {k}"


def to_log_files(text: str) -> None:
    """Append ``text`` to the log files of the root logger's file handlers (Hydra's job log),
    not to its console handlers (the caller prints it)."""
    handlers = [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]
    for line in text.splitlines():
        record = log.makeRecord(log.name, logging.INFO, __file__, 0, line, None, None)
        for h in handlers:
            if record.levelno >= h.level:
                h.handle(record)


def summary(results: list[dict]) -> str:
    """One line per member: won or lost, its test return and tests, steps, episodes and wall time."""
    lines = []
    for r in results:
        verdict = "WON" if r["won"] else "LOST"
        tests = ", ".join(f"{k}: {v['won']}/{v['total']}" for k, v in r["tests"].items())
        lines.append(f"{verdict}  {r['agent']} seed {r['member_seed']}: test return {r['test_return']:.2f} "
                     f"({tests}); {r['steps']} steps, {r['episodes']} episode{'s' if r['episodes'] != 1 else ''}, "
                     f"{r['wall_time']:.0f} s")
    return "\n".join(lines)
