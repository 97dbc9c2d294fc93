"""Exceptions the engine raises to its callers (the Blender operator, the CLI, scripts)."""


class BakeError(ValueError):
    """The bake cannot run or failed; the message says what is wrong and what to do."""


class WorkerError(BakeError):
    """A worker process died or raised; the message carries its exit code and the end of its error output.
    ``worker`` is the index of the worker that failed, ``exit_code`` its exit code (negative: killed by that
    signal)."""

    worker: int = -1
    exit_code: int | None = None


class BakeCancelled(Exception):
    """The user cancelled the bake; nothing was changed."""
