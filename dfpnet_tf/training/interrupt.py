"""Ctrl-C and SIGTERM during training: the first signal asks for a checkpoint and a clean stop, the
second ends the process at once.

Python runs a signal handler in the main thread between two bytecodes, so a signal that arrives
during a train step (one call into TensorFlow, tens of seconds on a CPU for the paper model) takes
effect when the step returns. The handler then restores the operating system's default action for
both signals, so that a second signal, even one sent during the checkpoint that follows, ends the
process without waiting.

Signals are handled only in the main thread of the process (Python allows handlers nowhere else) and
not under MultiWorkerMirroredStrategy, whose workers must all stop at the same step: one worker that
stopped alone would leave the others waiting in their all-reduce. There a signal keeps its default
action.
"""

import signal
import threading
from typing import Dict, Optional

from absl import logging

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_code(signal_name: str) -> int:
    """The shell's status of a process stopped by `signal_name`: 128 + its number (SIGINT 130,
    SIGTERM 143)."""
    return 128 + int(signal.Signals[signal_name])


class StopRequest:
    """Context manager that turns the first SIGINT or SIGTERM into a request to stop after the
    current step.

    Args:
      enabled: install the handlers (False leaves the process's handlers alone; `received` stays
        None).

    Attributes:
      received: name of the signal that asked for the stop ("SIGINT", "SIGTERM"), or None.
    """

    def __init__(self, enabled: bool = True):
        self._enabled = enabled and threading.current_thread() is threading.main_thread()
        self._previous: Dict[int, object] = {}
        self.received: Optional[str] = None

    def __enter__(self) -> "StopRequest":
        if self._enabled:
            for signum in SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum, frame):  # pylint: disable=unused-argument
        self.received = signal.Signals(signum).name
        for other in SIGNALS:
            signal.signal(other, signal.SIG_DFL)
        logging.warning(
            "%s received: stopping after this step with a checkpoint; a second Ctrl-C or SIGTERM ends "
            "the process at once, without one",
            self.received,
        )

    def __exit__(self, *exc_info):
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}
        return False
