"""Logging for the commands. Library modules log to ``logging.getLogger(__name__)`` and print
nothing themselves; a command shows the records of ``rgm_scene.*`` and ``kpconv.*`` on stderr
while it runs (:func:`command_logging`). A program that imports the library decides what it sees;
without any set-up Python still prints warnings and errors to stderr.
"""
from __future__ import annotations

import contextlib
import logging
import sys
from typing import Iterator, Optional

PACKAGES = ("rgm_scene", "kpconv")


class _StderrHandler(logging.Handler):
    """Writes to the sys.stderr of the moment, not the one at set-up (a test's capture, a
    redirect), through tqdm.write so that a progress bar on the terminal is redrawn below the line."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # noqa: BLE001 - logging must never stop the command
            self.handleError(record)


class _CommandFormatter(logging.Formatter):
    """INFO as the bare message (progress); other levels as '<prog>: warning: message', the
    style of the commands' one-line errors."""

    def __init__(self, prog: str):
        super().__init__("%(message)s")
        self.prog = prog

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if record.levelno == logging.INFO:
            return text
        return f"{self.prog}: {record.levelname.lower()}: {text}"


def bar_disable(progress: bool) -> Optional[bool]:
    """tqdm's ``disable`` for the library's progress bars: off when asked, and also when stderr is
    not a terminal (None), so a log file gets no bar lines."""
    return None if progress else True


def level_of(quiet: bool = False, verbose: bool = False) -> int:
    """The level of --quiet (warnings and errors only) / --verbose (debug too) / neither (INFO)."""
    if verbose:
        return logging.DEBUG
    return logging.WARNING if quiet else logging.INFO


@contextlib.contextmanager
def command_logging(prog: str, level: int = logging.INFO) -> Iterator[logging.Handler]:
    """Show the package loggers' records of ``level`` and above on stderr inside the block.

    Everything is undone on exit, so commands called in one process (the tests do) neither stack
    handlers nor leave a level behind. Records still propagate: a root handler (pytest's caplog)
    sees them too."""
    handler = _StderrHandler()
    handler.setFormatter(_CommandFormatter(prog))
    loggers = [logging.getLogger(name) for name in PACKAGES]
    saved: list[Optional[int]] = [lg.level for lg in loggers]
    for lg in loggers:
        lg.addHandler(handler)
        lg.setLevel(level)
    try:
        yield handler
    finally:
        for lg, old in zip(loggers, saved):
            lg.removeHandler(handler)
            lg.setLevel(old)
