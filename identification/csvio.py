"""CSV tables in and out, with errors that name the file, the column and the row.

A table is a header row and numeric columns; ``t`` [s] must be present, finite and strictly
increasing. Every check happens here, before any array reaches JAX.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from robotau_jax._io import atomic_write_text


class DataError(ValueError):
    """Bad input data; the message names the file and what is wrong."""


def read_table(path: str | os.PathLike, required: Sequence[str] = ("t",),
               optional: Sequence[str] = (), *, allow_other: bool = True) -> dict[str, np.ndarray]:
    """Read a CSV into ``{column: float array}``; check required columns, NaN and time.

    Columns not in ``required``/``optional`` are an error when ``allow_other`` is false
    (catches misspelt names, e.g. ``u_z`` for ``u_v``), listing the accepted ones.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    text = path.read_text()
    rows = list(csv.reader(io.StringIO(text)))
    rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise DataError(f"{path}: empty file (expected a header row)")
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header):
        dup = sorted({h for h in header if header.count(h) > 1})
        raise DataError(f"{path}: duplicate column(s) {dup}")
    missing = [c for c in required if c not in header]
    if missing:
        hint = ""
        if not allow_other:
            extra = [c for c in header if c not in required and c not in optional]
            if extra:
                hint = f" (unknown column(s) {extra}: misnamed?)"
        raise DataError(f"{path}: missing column(s) {missing}{hint}; found {header}")
    if not allow_other:
        extra = [c for c in header if c not in required and c not in optional]
        if extra:
            raise DataError(f"{path}: unknown column(s) {extra}; accepted: "
                            f"{list(required) + list(optional)}")
    body = rows[1:]
    if not body:
        raise DataError(f"{path}: no data rows")
    data = np.empty((len(body), len(header)))
    for k, r in enumerate(body):
        if len(r) != len(header):
            raise DataError(f"{path}: row {k + 2} has {len(r)} fields, header has {len(header)}")
        for c, v in enumerate(r):
            try:
                data[k, c] = float(v)
            except ValueError:
                raise DataError(f"{path}: row {k + 2}, column {header[c]!r}: not a number ({v!r})") from None
    out = {h: data[:, c] for c, h in enumerate(header)}
    for h, col in out.items():
        bad = np.flatnonzero(~np.isfinite(col))
        if bad.size:
            raise DataError(f"{path}: column {h!r} has NaN/inf at row {bad[0] + 2} "
                            f"({bad.size} value(s) in all)")
    if "t" in out:
        dt = np.diff(out["t"])
        bad = np.flatnonzero(dt <= 0)
        if bad.size:
            raise DataError(f"{path}: time column 't' is not strictly increasing at row {bad[0] + 3} "
                            f"(t = {out['t'][bad[0]]:.6g} then {out['t'][bad[0] + 1]:.6g})")
    return out


def write_table(path: str | os.PathLike, columns: dict[str, np.ndarray], *,
                protect: Sequence[str | os.PathLike] = ()) -> None:
    """Write ``{name: 1-D array}`` as CSV atomically; refuse to overwrite any ``protect`` path."""
    path = Path(path)
    for q in protect:
        if Path(q).exists() and path.resolve() == Path(q).resolve():
            raise DataError(f"{path}: refusing to overwrite an input file")
    names = list(columns)
    arr = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    buf = io.StringIO()
    buf.write(",".join(names) + "\n")
    np.savetxt(buf, arr, delimiter=",", fmt="%.10g")
    atomic_write_text(path, buf.getvalue())
