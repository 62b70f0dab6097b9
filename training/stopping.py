"""A clean stop on SIGINT or SIGTERM: the loop that asked finishes the step it is in, checkpoints, and ends.

`swarm train` (``training.trainer.Trainer.run``) polls ``requested`` between environment steps. The first SIGINT
(Ctrl-C) or SIGTERM (``swarm sweep`` stopping its trials, a batch system's pre-emption) sets it; the run then
takes a checkpoint at the step it reached and raises ``KeyboardInterrupt`` (the command exits with status 130),
so that ``--resume`` continues from exactly there. A second SIGINT interrupts at once, as Python's default SIGINT
does (the last complete checkpoint is still whole: every checkpoint is committed by one atomic rename); further
SIGTERMs change nothing (a parent-death signal, ``PR_SET_PDEATHSIG``, comes once for every thread of the parent
that exits).

Only the main thread can take signals; elsewhere nothing is installed and ``requested`` stays False.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from typing import Any

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopOnSignal:
    """Installed when made (in the main thread), removed by ``restore``."""

    def __init__(self) -> None:
        self.requested: str | None = None
        """The name of the first signal received (``SIGINT``, ``SIGTERM``), or None."""
        self._previous: dict[int, Any] = {}
        if threading.current_thread() is not threading.main_thread():
            return
        for signum in SIGNALS:
            with contextlib.suppress(ValueError, OSError):  # not the main interpreter, or a signal missing here
                self._previous[signum] = signal.signal(signum, self._handle)

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested is None:
            self.requested = signal.Signals(signum).name
        elif signum == signal.SIGINT:
            raise KeyboardInterrupt("a second SIGINT")

    def restore(self) -> None:
        """Put back the handlers that were there before."""
        for signum, previous in self._previous.items():
            signal.signal(signum, previous if previous is not None else signal.SIG_DFL)
        self._previous.clear()

    def raise_if_requested(self, what: str) -> None:
        """If a signal came: say ``what`` (e.g. where the run stopped) on stderr and raise KeyboardInterrupt."""
        if self.requested is not None:
            print(f"{self.requested}: {what}", file=sys.stderr, flush=True)
            raise KeyboardInterrupt(self.requested)
