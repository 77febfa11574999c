import os
import subprocess
import sys

import pytest
import torch

torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")

CONF_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")


def compose_config(*overrides):
    """The Hydra configuration of conf/ with overrides, as `python -m aerorl.train` composes it (with
    the dataclasses' defaults and the named CFD grids registered, as the command line does)."""
    from hydra import compose, initialize_config_dir

    import aerorl.train  # noqa: F401  (registers the dataclasses' defaults and the named CFD grids)

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides))


@pytest.fixture
def compose_cfg():
    """:func:`compose_config`, as a fixture."""
    return compose_config


SIGNAL_AT_TICK = """
import os, signal, sys
from aerorl.trainer import Trainer
tick, n = Trainer._train_tick, [0]
def train_tick(self, *a):
    n[0] += 1
    if n[0] == {tick}:
        {kill}
    return tick(self, *a)
Trainer._train_tick = train_tick
sys.argv = ["aerorl.train", *{overrides!r}]
from aerorl.train import main
main()
"""


@pytest.fixture
def train_signalled_at_tick():
    """Run ``python -m aerorl.train OVERRIDES`` in a subprocess (a session of its own) whose trainer
    executes the statement ``kill`` (e.g. sends itself SIGTERM) before its tick number ``tick``."""

    def _run(tick: int, kill: str, overrides: list, timeout: float = 600):
        code = SIGNAL_AT_TICK.format(tick=int(tick), kill=kill, overrides=list(overrides))
        return subprocess.run([sys.executable, "-c", code], cwd=os.path.dirname(CONF_DIR), capture_output=True,
                              text=True, timeout=timeout, start_new_session=True)

    return _run


def pids_running(text: str) -> list:
    """Process ids whose command line contains ``text`` (Linux /proc; no pgrep needed)."""
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if text in cmd and int(d) != os.getpid():
                pids.append(int(d))
    return pids


@pytest.fixture
def running():
    return pids_running
