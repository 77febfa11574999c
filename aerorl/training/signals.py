"""Signals during training: a kill (SIGTERM) or Ctrl-C (SIGINT) first gets a checkpoint written."""

from __future__ import annotations

import signal
import threading


class CheckpointOnSignal:
    """While a run trains, SIGTERM or SIGINT (a scheduler's or a shell's kill, Ctrl-C) first lets the
    tick in progress end and a checkpoint be written, then acts as it would have (``pass_on``).

    Only in the main thread, and not for a signal that is ignored (nor when ``enabled`` is false:
    no checkpoints). The first signal restores the handlers found, so a second one acts at once.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.received = None
        self._found = {}

    def __enter__(self):
        if self.enabled and threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                if signal.getsignal(s) not in (signal.SIG_IGN, None):
                    self._found[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        self.received = signum
        self._restore()

    def _restore(self):
        for s, h in self._found.items():
            signal.signal(s, h)
        self._found = {}

    def pass_on(self):
        """Deliver the signal received to the handler it was meant for (SIGTERM's default ends the process)."""
        signum, self.received = self.received, None
        signal.raise_signal(signum)

    def __exit__(self, *exc):
        self._restore()
