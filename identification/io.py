"""Every file the toolkit reads or writes: CSV tables, strict JSON, figures, checkpoints.

One rule for all of them: a result is written atomically (a reader sees the old file or the
whole new one), as strict JSON (no NaN or Infinity tokens) or not at all, and never over an
input or over another output of the same command (:func:`check_outputs`). Every error names
the file (and the column and row where there is one).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from robotau_jax._io import atomic_replace, atomic_write_text, unique_keys

from .progress import log

PathLike = str | os.PathLike


class DataError(ValueError):
    """Bad input data; the message names the file and what is wrong."""


def read_text(path: PathLike, what: str = "file") -> str:
    """The text of an input file (UTF-8, with or without a byte-order mark); every failure is
    one :class:`DataError` naming the file: missing, a directory, unreadable, not UTF-8."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{path}: is a directory, not a {what}")
    if not path.exists():
        raise DataError(f"{path}: {what} not found")
    try:
        return path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: not a UTF-8 text {what} (byte {e.start}: {e.reason})") from None
    except OSError as e:
        raise DataError(f"{path}: cannot read the {what} ({e.strerror or e})") from None


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number in strict JSON")


def _checked_int(text: str):
    v = int(text)
    if abs(v) > 1e300:
        raise ValueError(f"the integer {text[:12]}... ({len(text)} digits) is beyond the range of a float")
    return v


def read_json(path: PathLike, what: str = "JSON file"):
    """A strict JSON file (no NaN/Infinity tokens, no integer beyond a float's range, no key
    twice in one object); errors name the file."""
    text = read_text(path, what)
    try:
        return json.loads(text, parse_constant=_no_constant, parse_int=_checked_int,
                          object_pairs_hook=unique_keys)
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not valid JSON ({e})") from None
    except ValueError as e:
        raise DataError(f"{path}: {e}") from None


def read_table(path: str | os.PathLike, required: Sequence[str] = ("t",),
               optional: Sequence[str] = (), *, allow_other: bool = True) -> dict[str, np.ndarray]:
    """Read a CSV into ``{column: float array}``; check required columns, NaN and time.

    Columns not in ``required``/``optional`` are an error when ``allow_other`` is false
    (catches misspelt names, e.g. ``u_z`` for ``u_v``), listing the accepted ones.
    """
    path = Path(path)
    text = read_text(path, "CSV file")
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


def write_table(path: PathLike, columns: dict[str, np.ndarray], *,
                protect: Sequence[PathLike | None] = ()) -> None:
    """Write ``{name: 1-D array}`` as CSV atomically; never over a ``protect`` path."""
    check_outputs([path], protect)
    names = list(columns)
    arr = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    buf = io.StringIO()
    buf.write(",".join(names) + "\n")
    np.savetxt(buf, arr, delimiter=",", fmt="%.10g")
    atomic_write_text(path, buf.getvalue())


def check_outputs(outputs: Sequence[PathLike | None], inputs: Sequence[PathLike | None] = (),
                  *, figures: Sequence[PathLike | None] = ()) -> None:
    """The one overwrite guard, run before any work: every output (``figures`` included) differs
    from every other output and from every input (after resolving symbolic links), is not a
    directory, can be created where it is to go, and a figure's suffix is a format matplotlib
    writes."""
    figs = [Path(o) for o in figures if o is not None and str(o) != ""]
    outs = [Path(o) for o in outputs if o is not None and str(o) != ""] + figs
    resolved = [o.resolve() for o in outs]
    for k, (o, ro) in enumerate(zip(outs, resolved)):
        if ro in resolved[:k]:
            raise DataError(f"{o}: given as two different outputs of one command; output files must differ")
        if ro.is_dir():
            raise DataError(f"{o}: is a directory; give a file name")
        _check_writable(o, ro)
    for f in figs:
        _check_figure_format(f)
    ins = [Path(q).resolve() for q in inputs if q is not None and str(q) != "" and Path(q).exists()]
    for o, ro in zip(outs, resolved):
        if ro in ins:
            raise DataError(f"{o}: refusing to overwrite an input file")


def _check_writable(o: Path, ro: Path) -> None:
    parent = ro.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise DataError(f"{o}: cannot be created: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise DataError(f"{o}: cannot be created: the directory {parent} is not writable")
    if ro.exists() and not os.access(ro, os.W_OK) and not os.access(ro.parent, os.W_OK):
        raise DataError(f"{o}: cannot be replaced: it and its directory are read-only")


FIGURE_FORMATS = ("png", "pdf", "svg", "eps", "ps", "jpg", "jpeg", "tif", "tiff", "webp", "pgf",
                  "raw", "rgba", "svgz")


def _check_figure_format(path: Path) -> None:
    ext = path.suffix.lower().lstrip(".")
    if ext not in FIGURE_FORMATS:
        raise DataError(f"{path}: a figure needs a file suffix matplotlib writes "
                        f"({', '.join('.' + e for e in FIGURE_FORMATS[:5])}, ...); got {path.suffix or 'none'!r}")


def finite_or_none(o):
    """inf/NaN are not JSON: report them as null (e.g. a response that never settles)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: finite_or_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [finite_or_none(v) for v in o]
    if hasattr(o, "tolist") and not isinstance(o, (str, bytes)):
        return finite_or_none(o.tolist())
    return o


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def json_text(obj, *, indent: int | None = 2) -> str:
    """Strict JSON of ``obj`` (NumPy values converted, inf/NaN as null)."""
    return json.dumps(finite_or_none(obj), indent=indent, default=_jsonable, allow_nan=False)


def write_json(path: PathLike, obj) -> None:
    """``obj`` as strict JSON, atomically."""
    atomic_write_text(path, json_text(obj) + "\n")


def save_checkpoint(path: Path, **arrays) -> None:
    """NumPy arrays in one ``.npz``, atomically (a run interrupted while saving keeps the last)."""
    atomic_replace(path, lambda f: np.savez(f, **arrays), binary=True)


def load_checkpoint(path: Path, required: Sequence[str] = ()) -> dict:
    """The arrays of a checkpoint; an unreadable one (empty, truncated, corrupt, not ours, or
    missing one of ``required``) is one :class:`DataError` saying how to go on."""
    how = "delete it to start over, or run without --resume"
    try:
        with np.load(path, allow_pickle=False) as f:
            out = {k: f[k] for k in f.files}
    except Exception:   # zipfile, zlib, EOF, pickle, OS: all mean "cannot be read back"
        raise DataError(f"{path}: the checkpoint is unreadable (empty, truncated, corrupt or not "
                        f"written by robotau); {how}") from None
    missing = [k for k in required if k not in out]
    if missing:
        raise DataError(f"{path}: the checkpoint is incomplete (no {missing}); {how}")
    return out


def resume_checkpoint(path: Path | None, fingerprint: str, required: Sequence[str],
                      differs: str) -> dict | None:
    """The arrays of the checkpoint a ``--resume`` continues from (:func:`load_checkpoint`), or
    None, said so, where there is none; one made by another run (its ``fingerprint`` differs)
    is refused, ``differs`` saying what such a run is ("design (parameters, options … differ)")."""
    if path is None or not path.is_file():
        log(f"no checkpoint {path} to resume from: starting from the beginning")
        return None
    ck = load_checkpoint(path, required)
    if str(ck["fingerprint"]) != fingerprint:
        raise ValueError(f"{path}: checkpoint belongs to a different {differs}; delete it or drop --resume")
    return ck


def tree_arrays(tree) -> list[np.ndarray]:
    """The array leaves of a pytree (an optimiser's state), as a checkpoint stores them."""
    import equinox as eqx
    import jax

    return [np.asarray(x) for x in jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_array))]


def restore_tree(fresh, leaves: Sequence[np.ndarray], path: Path):
    """``fresh`` (a pytree of the run's own making) with its array leaves replaced by a
    checkpoint's ``leaves`` (:func:`tree_arrays`); a checkpoint whose arrays do not fit it is
    one :class:`DataError` naming ``path``."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    dyn, static = eqx.partition(fresh, eqx.is_array)
    old = jax.tree_util.tree_leaves(dyn)
    if len(old) != len(leaves) or any(o.shape != np.shape(x) for o, x in zip(old, leaves)):
        raise DataError(f"{path}: checkpoint does not match this run's state; delete it to start "
                        "over, or run without --resume")
    dyn = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(dyn),
                                       [jnp.asarray(x, dtype=o.dtype) for o, x in zip(old, leaves)])
    return eqx.combine(dyn, static)


CSV_COLUMNS = ("t",) + tuple(
    f"{d}{n}" for d in ("", "d", "dd") for n in ("x", "y", "z", "theta", "r", "z_joint")
)


def write_trajectory_csv(samples, path) -> None:
    """A sampled :mod:`robotau_jax.trajectory`: ``t, x, y, z, theta, r, z_joint, dx, …,
    dz_joint, ddx, …, ddz_joint`` (SI), atomically."""
    s = samples
    cols = [s.t[:, None]]
    for cart, joint in ((s.p, s.q), (s.pd, s.qd), (s.pdd, s.qdd)):
        cols += [cart, joint]
    table = np.concatenate([np.asarray(c) for c in cols], axis=1) + 0.0  # + 0.0: no "-0" cells
    buf = io.StringIO()
    np.savetxt(buf, table, delimiter=",", header=",".join(CSV_COLUMNS), comments="", fmt="%.12g")
    atomic_write_text(path, buf.getvalue())


def atomic_savefig(fig, path: str | os.PathLike, **kw) -> None:
    """Save a matplotlib figure atomically (same directory, then rename)."""
    fmt = Path(path).suffix.lower().lstrip(".") or "png"
    atomic_replace(path, lambda f: fig.savefig(f, **{"dpi": 120, "bbox_inches": "tight",
                                                    "format": fmt, **kw}), binary=True)


def pyplot():
    """matplotlib.pyplot on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
