"""Progress of long work, on stderr: one bar implementation (tqdm) for every loop, and the
toolkit's log messages (``logging``, shown by the command line, silent in a library call)."""

from __future__ import annotations

import logging
import signal
import sys

from tqdm import tqdm

logger = logging.getLogger("robotau")


_interrupted = False


class _Bar(tqdm):
    def update(self, n=1):
        # every long loop steps a bar (shown or not): where a lost Ctrl-C is noticed
        check_interrupt()
        return super().update(n)


def progress_bar(total: int | None, desc: str, *, enabled: bool = True, unit: str = "it") -> tqdm:
    """A progress bar on stderr; ``bar.set_postfix_str(...)`` shows the loss or the state.
    Each ``update`` stops the loop with ``KeyboardInterrupt`` once Ctrl-C was pressed
    (:func:`catch_interrupts`)."""
    return _Bar(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr,
                dynamic_ncols=True, leave=True)


def catch_interrupts() -> None:
    """Ctrl-C raises ``KeyboardInterrupt`` as usual and is also remembered: Python drops an
    exception raised while it runs a finaliser (an array's ``__del__``, a callback), so a
    Ctrl-C that lands there would be lost and the run go on; the next step of a long loop
    raises it again (:func:`check_interrupt`). For the command line, not for a library."""
    def handler(signum, frame):
        global _interrupted
        _interrupted = True
        signal.default_int_handler(signum, frame)
    signal.signal(signal.SIGINT, handler)


def check_interrupt() -> None:
    """``KeyboardInterrupt`` if Ctrl-C was pressed since :func:`catch_interrupts`."""
    if _interrupted:
        raise KeyboardInterrupt


def log(msg: str) -> None:
    """A progress message (stderr when the command line runs; a library caller configures
    the ``robotau`` logger as it likes)."""
    logger.info(msg)


def show_log_messages() -> None:
    """Send the ``robotau`` logger's messages to stderr, one line each (the command line)."""
    if not logger.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(h)
    logger.setLevel(logging.INFO)
    logger.propagate = False


__all__ = ["catch_interrupts", "check_interrupt", "log", "progress_bar", "show_log_messages"]
