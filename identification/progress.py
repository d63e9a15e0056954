"""Progress of long work, on stderr: one bar implementation (tqdm) for every loop, and the
toolkit's log messages (``logging``, shown by the command line, silent in a library call)."""

from __future__ import annotations

import logging
import sys

from tqdm import tqdm

logger = logging.getLogger("robotau")


def progress_bar(total: int | None, desc: str, *, enabled: bool = True, unit: str = "it") -> tqdm:
    """A progress bar on stderr; ``bar.set_postfix_str(...)`` shows the loss or the state."""
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr,
                dynamic_ncols=True, leave=True)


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


__all__ = ["log", "progress_bar", "show_log_messages"]
