"""Interrupts of a headless bake: SIGINT (Ctrl-C) and SIGTERM (what a farm's job scheduler sends) stop the bake
as a cancel does — the workers stopped, the job folder removed, nothing written — instead of being ignored or
leaving the workers and their files behind (``interruptible``). The caller then ends the process as the signal
would have (``BakeInterrupted.resignal``) or returns an exit code that says so."""

from __future__ import annotations

import os
import signal
import threading
from contextlib import contextmanager
from typing import Callable, Iterator

from .errors import BakeCancelled

SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM") if hasattr(signal, name))
"""The signals a headless bake stops on."""


class BakeInterrupted(BakeCancelled):
    """A signal stopped the bake; nothing was changed. ``signum``: the signal."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(f"interrupted by {signal.Signals(signum).name}; nothing was changed")

    @property
    def exit_code(self) -> int:
        """The shell's exit status of a process that a signal ended: 128 + its number."""
        return 128 + self.signum

    def resignal(self) -> None:
        """End this process by the signal, with its default action, as it would have ended without the bake."""
        signal.signal(self.signum, signal.SIG_DFL)
        os.kill(os.getpid(), self.signum)


@contextmanager
def interruptible() -> Iterator[Callable[[], bool]]:
    """Within the block SIGINT and SIGTERM only set a flag: yields ``interrupted()``, which turns true when one
    came, for the bake's ``cancel``. When the block ends after one came, it raises ``BakeInterrupted``, whatever
    the block raised meanwhile (a worker that got the terminal's Ctrl-C too may have failed first). The handlers
    it replaced are back afterwards (those Python cannot restore: the default action). Signals can only be caught in the main thread: elsewhere it yields a
    ``interrupted()`` that stays false."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    caught: list[int] = []

    def on_signal(signum, frame) -> None:
        caught.append(signum)

    previous = {signum: signal.signal(signum, on_signal) for signum in SIGNALS}
    try:
        yield lambda: bool(caught)
    except BaseException:
        if not caught:
            raise
    finally:
        for signum, handler in previous.items():
            # None: a handler installed outside Python (Blender's own, in its binary), which Python cannot put
            # back; the signal's default action takes its place
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
    if caught:
        raise BakeInterrupted(caught[0])
