"""Stopping a training run from outside: SIGTERM is treated like Ctrl-C.

``timeout``, ``kill``, ``docker stop`` and cluster schedulers (SLURM before its kill) send SIGTERM,
whose default action ends Python at once, losing everything since the last checkpoint. Inside
:func:`sigterm_as_interrupt` it raises :class:`KeyboardInterrupt` instead, so the trainers' Ctrl-C
path runs: the last completed step is checkpointed and ``--resume`` continues from it.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM raises KeyboardInterrupt in the main thread; the previous handler is
    restored on exit. Outside the main thread (where Python cannot install handlers) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
