"""The one exception type that means "the user's input is wrong"."""

from __future__ import annotations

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
