"""``interrupts.interruptible``: SIGINT and SIGTERM turn into a cancel check and a ``BakeInterrupted`` at the end
of the block, whatever the block raised meanwhile; the handlers are restored; off the main thread it does
nothing."""

from __future__ import annotations

import os
import signal
import threading

import pytest

from photon_bake.engine.errors import BakeCancelled, WorkerError
from photon_bake.engine.interrupts import BakeInterrupted, interruptible


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_becomes_a_cancel_and_an_interruption(signum):
    before = signal.getsignal(signum)
    with pytest.raises(BakeInterrupted) as caught:
        with interruptible() as interrupted:
            assert not interrupted()
            os.kill(os.getpid(), signum)
            assert interrupted()
            raise WorkerError("a worker that got the terminal's Ctrl-C died first")
    assert caught.value.signum == signum and caught.value.exit_code == 128 + signum
    assert isinstance(caught.value, BakeCancelled)
    assert str(caught.value) == f"interrupted by {signal.Signals(signum).name}; nothing was changed"
    assert signal.getsignal(signum) is before


def test_without_a_signal_the_block_runs_and_raises_as_it_would():
    with interruptible() as interrupted:
        assert not interrupted()
    with pytest.raises(ValueError):
        with interruptible():
            raise ValueError("kept")


def test_off_the_main_thread_it_changes_nothing():
    seen = []

    def run():
        before = signal.getsignal(signal.SIGINT)
        with interruptible() as interrupted:
            seen.append((interrupted(), signal.getsignal(signal.SIGINT) is before))

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    assert seen == [(False, True)]
