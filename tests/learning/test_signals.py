"""SIGTERM inside a training run raises KeyboardInterrupt (qwm_newton.learning.signals)."""

from __future__ import annotations

import os
import signal
import threading

import pytest

from qwm_newton.learning.signals import sigterm_as_interrupt


def test_sigterm_raises_keyboard_interrupt_inside_the_block_only():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"), sigterm_as_interrupt():
        os.kill(os.getpid(), signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) is before


def test_outside_the_main_thread_it_leaves_the_handler_alone():
    before, seen = signal.getsignal(signal.SIGTERM), []

    def worker():
        with sigterm_as_interrupt():
            seen.append(signal.getsignal(signal.SIGTERM))

    thread = threading.Thread(target=worker)
    thread.start()
    thread.join()
    assert seen == [before]
