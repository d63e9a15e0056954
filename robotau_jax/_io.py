"""Files: atomic writes (a reader sees the old file or the whole new one, never a part) and
JSON objects read strictly."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def _plain_open_mode(path: Path) -> int:
    """The mode ``open(path, "w")`` would leave: an existing file's own, else 0o666 less the
    umask."""
    if path.exists():
        return path.stat().st_mode & 0o7777
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_replace(path: str | os.PathLike, write: Callable[[object], None], *,
                   binary: bool = False) -> None:
    """Create ``path`` by ``write(f)`` on a temporary file beside it, then rename it into place.

    The file gets the mode a plain ``open()`` would give it; temporary files a killed run
    left for the same path are removed first.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.name}."
    for stale in path.parent.glob(prefix + "*.tmp"):
        stale.unlink(missing_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _plain_open_mode(path))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` so that a reader sees the old file or the whole new one."""
    atomic_replace(path, lambda f: f.write(text))


def unique_keys(pairs: list[tuple[str, object]]) -> dict:
    """``json.loads``' ``object_pairs_hook``: an object whose key appears twice is an error, not
    its last value silently (which of the two did the writer mean?)."""
    out: dict = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"key {k!r} appears twice in one object")
        out[k] = v
    return out
