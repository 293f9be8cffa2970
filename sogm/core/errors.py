"""The one error type the package raises for bad input; the CLI turns it into exit code 2."""

from __future__ import annotations

from pathlib import Path


class SogmError(Exception):
    """Bad input or an impossible request. The message names the file (if any) and the problem."""

    def __init__(self, problem: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)
