"""The package's messages go through `logging` (logger "sogm.<module>"); `console_logging` shows them on a
terminal as the CLI wants them: one line each on stderr, warnings prefixed "warning: ". A program that uses sogm
as a library configures logging its own way (without it, Python shows warnings and drops the rest)."""

from __future__ import annotations

import logging
import sys


class _StderrNow(logging.StreamHandler):
    """A handler writing to whatever sys.stderr is at the time of the message (a test's capture, a redirect)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value):  # StreamHandler.__init__ sets it; the property always reads sys.stderr
        pass


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        return f"warning: {text}" if record.levelno >= logging.WARNING else text


def console_logging() -> None:
    """Show the package's info and warnings on stderr, once per process however often it is called."""
    logger = logging.getLogger("sogm")
    if not any(isinstance(h, _StderrNow) for h in logger.handlers):
        handler = _StderrNow()
        handler.setFormatter(_Formatter("%(message)s"))
        logger.addHandler(handler)
    logger.setLevel(logging.INFO)
