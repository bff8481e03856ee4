"""The exceptions that end a stage with one line instead of a traceback, and the interruption
handling every stage shares.

- ``InputError``: the user's input is wrong (missing, unreadable, inconsistent, implausible).
- ``OutputError``: the machine could not write an output (no space, no permission, a read-only
  file system, a file in the way). ``artefacts`` raises it for every writer and rename.
- ``Interrupted``: SIGINT, SIGTERM or SIGHUP arrived (raised by the handler the CLI installs).

The CLI prints the first two as ``error: PATH: PROBLEM`` and exits 2; an interruption exits
128 + the signal number (130, 143, 129). Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from collections.abc import Callable, Iterator
from pathlib import Path


class InputError(Exception):
    """Bad input: a file that is missing, unreadable, inconsistent or implausible.

    The CLI prints it as one line, ``error: PATH: PROBLEM``, and exits non-zero; any other
    exception is a bug and keeps its traceback.
    """

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)

    def __reduce__(self):       # picklable: raised in a worker process, reported by the parent
        return type(self), (self.path, self.problem)


class OutputError(Exception):
    """An output could not be written: ``path`` is the file or folder as the user will look for
    it (never a temporary name), ``problem`` says why, with the operating system's words."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class Interrupted(BaseException):
    """A signal stopped the stage. A BaseException, like KeyboardInterrupt, so that an
    ``except Exception`` in a library does not swallow it; ``outputs`` lists the outputs whose
    temporary files were removed on the way out (filled in by ``artefacts.atomic_dir``)."""

    def __init__(self, signum: int):
        self.signum = signum
        self.outputs: list[Path] = []
        super().__init__(signal.Signals(signum).name)


INTERRUPT_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_deferring = 0
_pending: int | None = None
_main_pid = os.getpid()


def _raise_interrupted(signum: int, frame) -> None:
    global _pending
    if os.getpid() != _main_pid:
        # a forked pool worker: die as the signal would, so that the pool breaks at once
        # instead of finishing every queued task while the stage waits to clean up
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
        return
    mp = sys.modules.get("multiprocessing")
    # SIGTERM, not SIGINT, to workers: a spawned one turns SIGINT into one task's KeyboardInterrupt
    for child in mp.active_children() if mp else ():
        with contextlib.suppress(OSError):
            os.kill(child.pid, signal.SIGTERM)
    if _deferring:
        _pending = signum
        return
    raise Interrupted(signum)


def install_interrupt_handlers() -> Callable[[], None]:
    """Make SIGINT/SIGTERM/SIGHUP raise :class:`Interrupted` in the main thread, so that
    ``finally`` blocks (the cleanup of atomic outputs) run; returns a function restoring the
    previous handlers. Does nothing outside the main thread. Worker processes of a pool get the
    signal too and end at once."""
    global _main_pid
    _main_pid = os.getpid()
    try:
        # a signal ignored on purpose stays ignored (nohup, `cmd &` in a script)
        previous = {s: signal.signal(s, _raise_interrupted) for s in INTERRUPT_SIGNALS
                    if signal.getsignal(s) != signal.SIG_IGN}
    except ValueError:                          # not the main thread: signals cannot be handled
        return lambda: None

    def restore() -> None:
        for s, handler in previous.items():
            signal.signal(s, handler)

    return restore


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold an interruption until the block ends (a rename pair, a cleanup), then raise it,
    unless another exception is already on its way out."""
    global _deferring, _pending
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
        if not _deferring and _pending is not None:
            signum, _pending = _pending, None
            if sys.exc_info()[1] is None:
                raise Interrupted(signum)
