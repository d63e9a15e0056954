#!/usr/bin/env python
"""Bad inputs and faults against every ``robotau`` command, tried as a new user would.

    python benchmarks/reliability_cases.py [--out docs/reliability.md] [--only SUBSTRING]
                                           [--entry module|script] [--timeout S]

Every case runs in a fresh temporary folder (the files it needs are made or copied there
first), as ``python -m identification.cli ARGS`` (``--entry script``: the ``robotau`` console
script beside this Python) with that folder as the working directory, and is judged on:

* exit status, and the first line of the error message on stderr (the line with ``error``;
  argparse prints its usage before it);
* with ``--json``: stdout is exactly one JSON object (strict JSON, no NaN);
* input intact: every file that was in the folder before and is not a result of the command
  is byte-identical afterwards (sha256; a symbolic link still points where it pointed);
* result intact: a result file that existed before is unchanged or replaced by a complete,
  valid file (PNG to its IEND chunk, strict JSON object, CSV with a header, equal rows, numbers
  and a final newline, loadable ``.npz``); no invalid new file and no hidden or ``*.tmp`` file
  is left in the folder;
* traceback: stderr contains ``Traceback``;
* where the case says so: the message names the culprit (file, option or parameter), the
  command fails within a few seconds, a new file has the mode of a plain ``open()``.

Writes the Markdown table (``--out``), prints a summary and exits 1 if any case showed a
traceback or damaged a file.
"""

from __future__ import annotations

import argparse
import csv
import fnmatch
import hashlib
import io
import json
import os
import platform
import resource
import shlex
import shutil
import signal
import stat
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data"
REC_ROWS = 150                      # a cheap recording: the first 150 samples (0.745 s)
IDENT = "--starts 1 --max-iter 2 --no-progress"
TIMEOUT = 300.0
FAST_S = 10.0                       # "fails within a few seconds" (JAX import included)
CKPT = "R.json.ckpt.npz"            # identify --out R.json checkpoints here
DES_CKPT = "E.csv.ckpt.npz"         # design --out E.csv checkpoints here
SW_CKPT = "W.csv.ckpt.npz"          # sweep --out W.csv checkpoints here
TU_CKPT = "T.json.ckpt.npz"         # tune --out T.json checkpoints here
WIN_CKPT = "R.json.ckpt.window.npz"  # identify --out R.json --window S keeps its window's start here

CLASSES = {
    "1": "an output equal to another output or to an input (also through a symlink)",
    "2": "file-system faults",
    "3": "checkpoints of identify (its window start too), design, sweep and tune --resume",
    "4": "valid JSON of the wrong shape",
    "5": "non-finite or out-of-range numbers",
    "6": "options that can be checked up front (timed)",
    "7": "argparse errors with --json",
    "8": "the mode of a new result file",
}

# options whose value is a file the command reads / writes (for telling inputs from results)
INPUT_OPTS = {"--params", "--input", "--init", "--gains", "--data", "--validate", "--excitation",
              "--given", "--first"}
OUTPUT_OPTS = {"--out", "--plot"}
FOLDER_OUTPUT = {("demo", "--out"), ("emps", "--plot")}
FLAGS = {"--json", "--resume", "--no-progress", "--inductance", "--coulomb", "--voltage-limit",
         "--reduced", "--log", "-h", "--help"}


# ---------------------------------------------------------------------------------------------
# files a case starts with
def _cut_recording(rows: int = REC_ROWS) -> tuple[str, dict]:
    lines = (DATA / "robotau_synthetic_01.csv").read_text().splitlines(keepends=True)
    meta = json.loads((DATA / "robotau_synthetic_01.json").read_text())
    meta["n_samples"] = rows
    return "".join(lines[: rows + 1]), meta


def _png() -> bytes:
    """A valid 1x1 PNG (a previous figure)."""
    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    ihdr = struct.pack(">IIBBBBB", 1, 1, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(b"\x00\xff\xff\xff")) + chunk(b"IEND", b""))


def _write(d: Path, name: str, content: str | bytes) -> None:
    p = d / name
    p.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, str):
        p.write_text(content)
    else:
        p.write_bytes(content)


def REC(name: str = "rec", *, meta: Callable[[dict], dict | None] | None = None,
        sidecar_text: Callable[[dict], str | bytes] | None = None,
        csv_text: Callable[[str], str | bytes] | None = None, sidecar: bool = True,
        rows: int = REC_ROWS):
    """The cut recording (its first ``rows`` samples) as NAME.csv + NAME.json; ``meta`` edits
    the sidecar dict, ``sidecar_text``/``csv_text`` write raw text or bytes instead."""
    def f(d: Path):
        text, m = _cut_recording(rows)
        _write(d, f"{name}.csv", csv_text(text) if csv_text else text)
        if not sidecar:
            return
        if meta:
            m = meta(m) or m
        _write(d, f"{name}.json", sidecar_text(m) if sidecar_text else json.dumps(m, indent=1) + "\n")
    return f


def PARAMS(name: str = "P.json", text: str | bytes | None = None):
    """The true parameters of the synthetic recording, or ``text``."""
    def f(d: Path):
        _write(d, name, text if text is not None else
               (DATA / "robotau_synthetic_01_true_params.json").read_text())
    return f


def VOLTS(name: str = "U.csv", *, bom: bool = False, crlf: bool = False, rows=None):
    """A short open-loop voltage table t, u_b, u_h, u_v (0.1 s, 14.6 V on z holds gravity)."""
    def f(d: Path):
        body = rows if rows is not None else [
            f"{0.01 * k:.2f},0,0,14.6" for k in range(11)]
        nl = "\r\n" if crlf else "\n"
        text = nl.join(["t,u_b,u_h,u_v", *body]) + nl
        _write(d, name, (b"\xef\xbb\xbf" if bom else b"") + text.encode())
    return f


GAINS_OK = {"gains": {"kp": [1458.95, 11577.0, 21135.4], "ki": [5471.07, 43413.8, 79257.7],
                      "kd": [0.0973, 0.7718, 1.409]}}


def FILE(name: str, content: str | bytes):
    return lambda d: _write(d, name, content)


def RANDOM(name: str, n: int = 4096, seed: int = 1):
    import random
    rng = random.Random(seed)
    return FILE(name, bytes(rng.randrange(256) for _ in range(n)))


def DIR(name: str):
    return lambda d: (d / name).mkdir(parents=True, exist_ok=True)


def LINK(name: str, target: str):
    return lambda d: os.symlink(target, d / name)


def CHMOD(name: str, mode: int):
    return lambda d: os.chmod(d / name, mode)


def PRIOR(name: str):
    """A previous, valid result at ``name`` (by its suffix)."""
    suffix = Path(name).suffix.lower()
    content = {".json": '{"previous": "result"}\n', ".csv": "t,x\n0,1\n0.01,2\n",
               ".png": _png()}[suffix]
    return FILE(name, content)


_CKPT_CACHE: dict[str, bytes] = {}


def _interrupt_run_args(out: str = "R.json") -> list[str]:
    return ["identify", "rec.csv", "--out", out, "--starts", "1", "--max-iter", "20",
            "--no-progress"]


def _design_run_args(out: str = "E.csv") -> list[str]:
    return ["design", "--params", "P.json", "--duration", "1", "--iterations", "40", "--repeats", "0",
            "--no-progress", "--out", out]


def _sweep_run_args(out: str = "W.csv") -> list[str]:
    # 12 000 members: some 30 s on a fast 2-core machine, so that its first checkpoint (written
    # after 10 s of members) comes well before the end
    return ["sweep", "--step", "vertical=10", "--param", "KT2v=1e4:2e4:1500", "--param", "c3v=1:3:8",
            "--t-final", "0.5", "--chunk", "4", "--no-progress", "--out", out]


def _window_run_args(out: str = "R.json") -> list[str]:
    # the window's fits (some 30 s), then the whole recording's, long enough to stop in
    return ["identify", "rec.csv", "--out", out, "--starts", "2", "--window", "0.3", "--max-iter", "20",
            "--no-progress"]


def _tune_run_args(out: str = "T.json") -> list[str]:
    # its first checkpoint comes after the first iteration, the rest some 10 s later
    return ["tune", "--steps", "200", "--out", out]


# what makes a genuine checkpoint: the files the run needs, its arguments, where it checkpoints
_CKPT_RUNS = {"identify": (lambda d: REC()(d), _interrupt_run_args, CKPT),
              "design": (lambda d: PARAMS()(d), _design_run_args, DES_CKPT),
              "sweep": (lambda d: None, _sweep_run_args, SW_CKPT),
              "tune": (lambda d: None, _tune_run_args, TU_CKPT),
              "identify --window": (lambda d: REC()(d), _window_run_args, WIN_CKPT)}


def real_checkpoint(run: str = "identify") -> bytes | None:
    """A genuine checkpoint of ``run`` (``_CKPT_RUNS``: ``identify rec.csv --out R.json
    --starts 1 ...``, ``design --out E.csv ...`` or ``sweep --out W.csv ...``): made by its
    Ctrl-C case (or here, the same way, when that case was not run)."""
    if run not in _CKPT_CACHE:
        setup, args, name = _CKPT_RUNS[run]
        with tempfile.TemporaryDirectory(prefix="robotau-ckpt-") as tmp:
            d = Path(tmp)
            setup(d)
            proc = subprocess.Popen(_command(args()), cwd=d, env=_env(),
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            _interrupt_when(proc, d / name, TIMEOUT)
            try:
                proc.wait(timeout=TIMEOUT)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            if run not in _CKPT_CACHE and (d / name).is_file():
                _CKPT_CACHE[run] = (d / name).read_bytes()
    return _CKPT_CACHE.get(run)


def _stash_checkpoint(run: str = "identify"):
    def stash(d: Path) -> None:
        name = _CKPT_RUNS[run][2]
        if (d / name).is_file() and run not in _CKPT_CACHE:
            _CKPT_CACHE[run] = (d / name).read_bytes()
    return stash


def CKPT_FILE(kind: str, name: str = CKPT, run: str = "identify"):
    """A checkpoint for --resume: empty, truncated, random, missing-key, missing-state,
    pickled, wrong-shape, or the genuine one (``real``) of ``run``."""
    def f(d: Path):
        import numpy as np

        p = d / name
        if kind == "empty":
            p.write_bytes(b"")
            return
        if kind == "random":
            RANDOM(name, 8192)(d)
            return
        if kind == "pickle":
            np.savez(p, Z=np.array([{"a": 1}], dtype=object))     # p ends in .npz
            return
        real = real_checkpoint(run)
        if real is None:
            raise RuntimeError("no genuine checkpoint could be made (the Ctrl-C run finished "
                               "before its first checkpoint)")
        if kind == "real":
            p.write_bytes(real)
        elif kind == "truncated":
            p.write_bytes(real[: len(real) // 2])
        else:
            with np.load(io.BytesIO(real)) as z:
                arrays = {k: z[k] for k in z.files}
            if kind == "missing-key":
                arrays.pop("fingerprint")
            elif kind == "missing-state":
                arrays.pop("s0")
            elif kind == "wrong-shape":
                arrays["Z"] = np.concatenate([arrays["Z"], arrays["Z"]])
            else:
                raise ValueError(kind)
            buf = io.BytesIO()
            np.savez(buf, **arrays)
            p.write_bytes(buf.getvalue())
    return f


# ---------------------------------------------------------------------------------------------
@dataclass
class Case:
    klass: str
    what: str
    cmd: str                                   # what the user types after ``robotau``
    setup: tuple = ()
    expect: str = "fail"                       # "fail" | "ok" | "any"
    culprit: tuple[str, ...] = ()              # substrings the error line must contain (all)
    stderr_has: str | None = None              # for successes: a note stderr must contain
    max_wall: float | None = None
    modes: dict = field(default_factory=dict)  # glob -> expected mode (None: a plain open())
    umask: int = 0o022
    interrupt: str | None = None               # SIGINT once this file exists
    may_delete: tuple[str, ...] = ()           # inputs the command may consume
    after: Callable | None = None
    memlimit: bool = False                     # run under RLIMIT_AS (huge allocations)
    verify: Callable | None = None             # f(folder) -> a problem, or None
    note: str = ""
    index: int = 0

    @property
    def argv(self) -> list[str]:
        return shlex.split(self.cmd)

    @property
    def line(self) -> str:
        return "robotau " + self.cmd


@dataclass
class Outcome:
    case: Case
    rc: int | str
    wall: float
    stdout: str
    stderr: str
    message: str
    json_ok: str                # "—", "yes", "NO: ..."
    input_ok: str               # "yes" / "NO: ..."
    result_ok: str
    traceback: bool
    problems: list[str]
    notes: list[str]
    index: int = 0


def C(klass, what, cmd, *setup, **kw) -> Case:
    return Case(klass, what, cmd, tuple(setup), **kw)


def _identify(extra: str, rec: str = "rec.csv", out: str = "R.json") -> str:
    return f"identify {rec} --out {out} {IDENT} {extra}".strip()


SWEEP = "sweep --step vertical=10 --param KT2v=1e4:2e4:2 --t-final 0.1 --no-progress"
SIM = "simulate --step vertical=10 --duration 0.1"
RECORD = "record --params P.json"
PARAMS_SHAPE = '{"parameters": {"KT2v": {"val": 2e4}}}\n'
BIG_INT = "1" + "0" * 399


def _resumed(d: Path) -> str | None:
    try:
        it = json.loads((d / "R.json").read_text()).get("resumed_from_iteration")
    except (OSError, ValueError):
        return "no readable R.json"
    return None if isinstance(it, int) else f"R.json says resumed_from_iteration = {it!r}"


def _design_resumed(d: Path) -> str | None:
    try:
        side = json.loads((d / "E.json").read_text())
    except (OSError, ValueError):
        return "no readable E.json"
    if (d / DES_CKPT).exists():
        return f"{DES_CKPT} left after the design was written"
    it = side.get("resumed_from_iteration")
    return None if isinstance(it, int) and it > 0 else f"E.json says resumed_from_iteration = {it!r}"


def _damaged_checkpoints(add, k: str, cmd: str, name: str, run: str, *setup, state: bool = True) -> None:
    """The cases every checkpointing command shares: ``cmd --resume`` with ``run``'s genuine
    checkpoint at ``name`` empty, truncated, without its fingerprint and (``state``) without the
    first array of its optimiser's state."""
    kinds = [("empty", "checkpoint empty"), ("truncated", "checkpoint truncated"),
             ("missing-key", "checkpoint without 'fingerprint'")]
    kinds += [("missing-state", "checkpoint without state s0")] if state else []
    for kind, what in kinds:
        add(C(k, f"{run} --resume, {what}", cmd + " --resume --json", *setup,
              CKPT_FILE(kind, name, run), culprit=(name,), max_wall=FAST_S))


def _window_resumed(d: Path) -> str | None:
    try:
        res = json.loads((d / "R.json").read_text())
    except (OSError, ValueError):
        return "no readable R.json"
    left = [c for c in (CKPT, WIN_CKPT) if (d / c).exists()]
    if left:
        return f"{', '.join(left)} left after the result was written"
    return None if isinstance(res.get("window_start"), dict) else "R.json has no window_start"


def _tune_resumed(d: Path) -> str | None:
    try:
        gains = json.loads((d / "T.json").read_text()).get("gains")
    except (OSError, ValueError, AttributeError):
        return "no readable T.json"
    if (d / TU_CKPT).exists():
        return f"{TU_CKPT} left after the result was written"
    return None if isinstance(gains, dict) and gains else f"T.json holds no gains ({gains!r})"


def _sweep_resumed(d: Path) -> str | None:
    try:
        rows = (d / "W.csv").read_text().strip().splitlines()
    except OSError:
        return "no readable W.csv"
    if (d / SW_CKPT).exists():
        return f"{SW_CKPT} left after the table was written"
    members = 1500 * 8      # the grid of _sweep_run_args
    return None if len(rows) == members + 1 else f"W.csv has {len(rows) - 1} members, expected {members}"


def _sidecar_edit(**kv):
    def edit(m):
        m.update(kv)
    return edit


def _sidecar_raw(key: str, token: str):
    """The sidecar with ``"key": token`` written verbatim (NaN, Infinity, a 400-digit integer)."""
    def text(m):
        m = dict(m)
        m[key] = "__TOKEN__"
        return json.dumps(m, indent=1).replace('"__TOKEN__"', token) + "\n"
    return text


def cases() -> list[Case]:
    P, R, U = PARAMS(), REC(), VOLTS()
    R2 = REC("rec2", rows=REC_ROWS - 10)          # a second recording (other data) of the same arm
    G = FILE("G.json", json.dumps(GAINS_OK) + "\n")
    L = []
    add = L.append

    # 1 -------------------------------------------------------------------------------------
    k = "1"
    # design / record --excitation: an experiment's CSV and sidecar, the recordings it is designed with
    DES = "design --params P.json --duration 1 --iterations 1 --no-progress"
    add(C(k, "design --out equal to --given", f"{DES} --out rec.csv --given rec.csv --json", P, R,
          culprit=("rec.csv",), max_wall=FAST_S))
    add(C(k, "design --out a symlink to --given", f"{DES} --out link.csv --given rec.csv --json", P, R,
          LINK("link.csv", "rec.csv"), culprit=("link.csv",), max_wall=FAST_S))
    add(C(k, "design --out P.csv: its sidecar P.json is --params", f"{DES} --out P.csv --json", P,
          culprit=("P.json",), max_wall=FAST_S))
    add(C(k, "record --out equal to --excitation", "record --params P.json --excitation E.csv --out E.csv --json",
          P, FILE("E.csv", "t,theta_ref,r_ref,z_ref\n0,1.5,0.45,0.5\n"), FILE("E.json", "{}\n"),
          culprit=("E.csv",), max_wall=FAST_S))
    add(C(k, "--out equal to --plot", "trajectory line --out R.png --plot R.png --json",
          culprit=("R.png",)))
    add(C(k, "--plot the same file as --out, spelt ./S.png", f"{SIM} --out S.png --plot ./S.png --json",
          culprit=("S.png",)))
    add(C(k, "--plot a symlink to the --out file", f"{SIM} --out S.csv --plot alias.png --json",
          LINK("alias.png", "S.csv"), culprit=("alias.png",)))
    add(C(k, "sweep --out equal to --params", f"{SWEEP} --params P.json --out P.json --json", P,
          culprit=("P.json",)))
    add(C(k, "sweep --out a symlink to --input", "sweep --input U.csv --param KT2v=1e4:2e4:2 "
          "--no-progress --out link.csv --json", U, LINK("link.csv", "U.csv"), culprit=("link.csv",)))
    add(C(k, "simulate --out equal to --input", "simulate --input U.csv --out U.csv --json", U,
          culprit=("U.csv",)))
    add(C(k, "identify --out equal to the recording", _identify("--json", out="rec.csv"), R,
          culprit=("rec.csv",)))
    add(C(k, "identify --out equal to the recording's sidecar", _identify("--json", out="rec.json"), R,
          culprit=("rec.json",)))
    add(C(k, "identify A.csv B.csv --out equal to B's sidecar", _identify("--json", rec="rec.csv rec2.csv",
          out="rec2.json"), R, R2, culprit=("rec2.json",)))
    add(C(k, "identify A.csv B.csv --out equal to B", _identify("--json", rec="rec.csv rec2.csv",
          out="rec2.csv"), R, R2, culprit=("rec2.csv",)))
    add(C(k, "identify A.csv B.csv --out equal to --first", "identify rec.csv rec2.csv --out RA.json "
          "--first RA.json --max-iter 2 --no-progress --json", R, R2, FILE("RA.json", '{"KT2v": 20000}\n'),
          culprit=("RA.json",)))
    add(C(k, "identify --out the sidecar, spelt sub/../rec.json",
          _identify("--json", out="sub/../rec.json"), R, DIR("sub"), culprit=("rec.json",)))
    add(C(k, "identify --out a symlink to the sidecar", _identify("--json", out="link.json"), R,
          LINK("link.json", "rec.json"), culprit=("link.json",)))
    add(C(k, "identify --plot equal to --out", _identify("--plot R.json --json"), R,
          culprit=("R.json",)))
    add(C(k, "identify --out equal to --init", _identify("--init P.json --json", out="P.json"), R, P,
          culprit=("P.json",)))
    add(C(k, "identify --out whose checkpoint is a symlink to --init",
          _identify("--init P.json --json"), R, P, LINK(CKPT, "P.json"), culprit=(CKPT,)))
    add(C(k, "record --out P.csv: its sidecar P.json is --params", f"{RECORD} --out P.csv --json", P,
          culprit=("P.json",)))
    add(C(k, "record --out a symlink to --params (sidecar elsewhere)",
          f"{RECORD} --out link.csv --json", P, LINK("link.csv", "P.json"), culprit=("link.csv",)))
    add(C(k, "validate --plot equal to --params", "validate rec.csv --params P.json --plot P.json --json",
          R, P, culprit=("P.json",)))
    add(C(k, "track --plot equal to --gains", "track --gains G.json --plot G.json --json", G,
          culprit=("G.json",)))
    add(C(k, "workspace --out equal to --params", "workspace --params P.json --out P.json --json", P,
          culprit=("P.json",)))
    add(C(k, "demo: a file in the output folder is a symlink to an input",
          "demo --out D --only line --json", P, DIR("D"), LINK("D/line.csv", "../P.json"),
          expect="any", note="the symlink may be replaced; P.json must not change"))

    # 2 -------------------------------------------------------------------------------------
    k = "2"
    # a directory where an input file is expected
    add(C(k, "--input is a directory", "simulate --input adir --out S.csv --json", DIR("adir"),
          culprit=("adir",)))
    add(C(k, "the recording is a directory", _identify("--json", rec="adir"), DIR("adir"),
          culprit=("adir",)))
    add(C(k, "the recording's sidecar is a directory", _identify("--json"), REC(sidecar=False),
          DIR("rec.json"), culprit=("rec.json",)))
    add(C(k, "--params is a directory", "validate rec.csv --params adir --json", R, DIR("adir"),
          culprit=("adir",)))
    add(C(k, "--params is a directory", "ik 0.5 0.2 0.3 --params adir --json", DIR("adir"),
          culprit=("adir",)))
    add(C(k, "--gains is a directory", "track --gains adir --json", DIR("adir"), culprit=("adir",)))
    add(C(k, "--data is a directory", "emps --data adir --json", DIR("adir"), culprit=("adir",)))
    # a directory where an output file is expected
    add(C(k, "--out is a directory", "trajectory line --out adir --json", DIR("adir"),
          culprit=("adir",)))
    add(C(k, "--out is a directory (figure)", "figure22 --out adir.png --json", DIR("adir.png"),
          culprit=("adir.png",)))
    add(C(k, "--out is a directory", _identify("--json", out="adir"), R, DIR("adir"),
          culprit=("adir",)))
    add(C(k, "--out is a directory", f"{SWEEP} --out adir --json", DIR("adir"), culprit=("adir",)))
    add(C(k, "--out is a directory", "tune --out adir --json", DIR("adir"), culprit=("adir",)))
    add(C(k, "--out is a directory", f"{RECORD} --out adir.csv --json", P, DIR("adir.csv"),
          culprit=("adir.csv",)))
    add(C(k, "--plot is a directory", f"{SIM} --out S.csv --plot adir.png --json", DIR("adir.png"),
          culprit=("adir.png",)))
    add(C(k, "the checkpoint path OUT.ckpt.npz is a directory", _identify("--json"), R, DIR(CKPT),
          culprit=(CKPT,)))
    # a file where a folder is expected
    add(C(k, "demo --out is a file", "demo --out afile --only workspace --json", FILE("afile", "x\n"),
          culprit=("afile",)))
    add(C(k, "emps --plot DIR is a file", "emps --models rigid --plot afile --json",
          FILE("afile", "x\n"), culprit=("afile",), max_wall=FAST_S,
          note="the figures are written after the whole study"))
    add(C(k, "place --plot-dir is a file", "place --plot-dir afile --json", FILE("afile", "x\n"),
          culprit=("afile",)))
    # a path under an existing file
    add(C(k, "--out under a file", "trajectory line --out afile/x.csv --json", FILE("afile", "x\n"),
          culprit=("afile",)))
    add(C(k, "--out under a file", f"{SIM} --out afile/x.csv --json", FILE("afile", "x\n"),
          culprit=("afile",)))
    add(C(k, "--out under a file", "workspace --out afile/w.png --json", FILE("afile", "x\n"),
          culprit=("afile",)))
    add(C(k, "--out under a file", _identify("--json", out="afile/r.json"), R, FILE("afile", "x\n"),
          culprit=("afile",)))
    add(C(k, "--out under a file", f"{SWEEP} --out afile/x.csv --json", FILE("afile", "x\n"),
          culprit=("afile",)))
    add(C(k, "--out under a file", "tune --out afile/t.json --json", FILE("afile", "x\n"),
          culprit=("afile",)))
    add(C(k, "demo --out under a file", "demo --out afile/sub --only workspace --json",
          FILE("afile", "x\n"), culprit=("afile",)))
    add(C(k, "place --plot-dir under a file", "place --plot-dir afile/sub --json",
          FILE("afile", "x\n"), culprit=("afile",)))
    # a missing input
    add(C(k, "missing --input", "simulate --input nothere.csv --out S.csv --json",
          culprit=("nothere.csv",)))
    add(C(k, "missing recording", _identify("--json", rec="nothere.csv"), culprit=("nothere.csv",)))
    add(C(k, "missing sidecar", _identify("--json"), REC(sidecar=False), culprit=("rec.json",)))
    add(C(k, "identify A.csv B.csv, B missing", _identify("--json", rec="rec.csv nothere.csv"), R,
          culprit=("nothere.csv",)))
    add(C(k, "identify A.csv B.csv, B's sidecar missing", _identify("--json", rec="rec.csv rec2.csv"), R,
          REC("rec2", rows=REC_ROWS - 10, sidecar=False), culprit=("rec2.json",)))
    add(C(k, "missing --init", _identify("--init nothere.json --json"), R, culprit=("nothere.json",)))
    add(C(k, "missing --params", "validate rec.csv --params nothere.json --json", R,
          culprit=("nothere.json",)))
    add(C(k, "missing --params", "record --params nothere.json --out X.csv --json",
          culprit=("nothere.json",)))
    add(C(k, "missing --params", "ik 0.5 0.2 0.3 --params nothere.json --json",
          culprit=("nothere.json",)))
    add(C(k, "missing --params", "poles --params nothere.json --json", culprit=("nothere.json",)))
    add(C(k, "missing --params", f"{SWEEP} --params nothere.json --out W.csv --json",
          culprit=("nothere.json",)))
    add(C(k, "missing --input", "sweep --input nothere.csv --param KT2v=1e4:2e4:2 --out W.csv --json",
          culprit=("nothere.csv",)))
    add(C(k, "missing --gains", "track --gains nothere.json --json", culprit=("nothere.json",)))
    add(C(k, "missing --data", "emps --data nothere.mat --json", culprit=("nothere.mat",)))
    add(C(k, "missing --validate", "emps --validate nothere.mat --json", culprit=("nothere.mat",)))
    # read-only folder / file, unreadable file (root ignores permissions: recorded as is)
    add(C(k, "--out in a read-only folder (0555)", "trajectory line --out ro/T.csv --json",
          DIR("ro"), CHMOD("ro", 0o555), expect="any", culprit=("ro",),
          note="as root the folder is writable anyway"))
    add(C(k, "--out in a read-only folder (0555)", f"{SWEEP} --out ro/W.csv --json",
          DIR("ro"), CHMOD("ro", 0o555), expect="any", culprit=("ro",),
          note="as root the folder is writable anyway"))
    add(C(k, "--out an existing read-only file (0444)", "trajectory line --out T.csv --json",
          PRIOR("T.csv"), CHMOD("T.csv", 0o444), expect="any", culprit=("T.csv",),
          note="plain open() would fail for a normal user; root may replace it"))
    add(C(k, "--params unreadable (0000)", "ik 0.5 0.2 0.3 --params P.json --json", P,
          CHMOD("P.json", 0), expect="any", culprit=("P.json",), note="root reads it anyway"))
    # binary, not UTF-8, empty, truncated, malformed
    add(C(k, "--input random bytes", "simulate --input bin.csv --out S.csv --json", RANDOM("bin.csv"),
          culprit=("bin.csv",)))
    add(C(k, "recording random bytes (sidecar fine)", _identify("--json", rec="bin.csv"),
          RANDOM("bin.csv"), FILE("bin.json", json.dumps(_cut_recording()[1]) + "\n"),
          culprit=("bin.csv",)))
    add(C(k, "--params random bytes", f"{SWEEP} --params bin.json --out W.csv --json",
          RANDOM("bin.json"), culprit=("bin.json",)))
    add(C(k, "--gains random bytes", "track --gains bin.json --json", RANDOM("bin.json"),
          culprit=("bin.json",)))
    add(C(k, "--data random bytes", "emps --data bin.mat --json", RANDOM("bin.mat"),
          culprit=("bin.mat",)))
    add(C(k, "--data an empty file", "emps --data empty.mat --json", FILE("empty.mat", b""),
          culprit=("empty.mat",)))
    add(C(k, "--data a JSON file, not MAT", "emps --data P.json --json", P, culprit=("P.json",)))
    add(C(k, "--validate a recording without pulses", "emps --validate DATA_EMPS.mat --json",
          lambda d: shutil.copy(_emps_dir() / "DATA_EMPS.mat", d / "DATA_EMPS.mat"),
          culprit=("DATA_EMPS.mat",)))
    add(C(k, "--input with a Latin-1 byte", "simulate --input latin1.csv --out S.csv --json",
          FILE("latin1.csv", "t,u_b,u_h,u_v\n0,0,0,14.6\n0.1,0,0,14.6\n# tensão\n".encode("latin-1")),
          culprit=("latin1.csv",)))
    add(C(k, "sidecar with a Latin-1 byte", _identify("--json"),
          REC(sidecar_text=lambda m: (json.dumps({**m, "notes": "tensão"}, ensure_ascii=False)
                                      + "\n").encode("latin-1")),
          culprit=("rec.json",)))
    add(C(k, "--params in UTF-16", "validate rec.csv --params P16.json --json", R,
          FILE("P16.json", (DATA / "robotau_synthetic_01_true_params.json").read_text().encode("utf-16")),
          culprit=("P16.json",)))
    add(C(k, "--input empty", "simulate --input empty.csv --out S.csv --json", FILE("empty.csv", b""),
          culprit=("empty.csv",)))
    add(C(k, "--input header only", "simulate --input hdr.csv --out S.csv --json",
          FILE("hdr.csv", "t,u_b,u_h,u_v\n"), culprit=("hdr.csv",)))
    add(C(k, "--input with a non-number cell", "simulate --input U.csv --out S.csv --json",
          VOLTS(rows=["0,0,0,14.6", "0.01,0,abc,14.6", "0.02,0,0,14.6"]), culprit=("U.csv",)))
    add(C(k, "--input with a ragged row", "simulate --input U.csv --out S.csv --json",
          VOLTS(rows=["0,0,0,14.6", "0.01,0,0", "0.02,0,0,14.6"]), culprit=("U.csv",)))
    add(C(k, "--params empty", "ik 0.5 0.2 0.3 --params empty.json --json", FILE("empty.json", b""),
          culprit=("empty.json",)))
    add(C(k, "recording cut mid-row", _identify("--json"),
          REC(csv_text=lambda t: t[: t.rstrip().rfind(",") - 3]), culprit=("rec",)))
    add(C(k, "recording with a NaN cell", "validate rec.csv --params P.json --json", P,
          REC(csv_text=lambda t: t.replace("0.510695", "nan", 1)), culprit=("rec.csv",)))
    add(C(k, "recording with a misspelt column", "validate rec.csv --params P.json --json", P,
          REC(csv_text=lambda t: t.replace(",z_ref", ",zref", 1)), culprit=("rec.csv", "zref")))
    # accepted encodings
    add(C(k, "--input with a UTF-8 BOM (accepted)", "simulate --input bom.csv --out S.csv --json",
          VOLTS("bom.csv", bom=True), expect="ok"))
    add(C(k, "--input with CRLF line ends (accepted)", "simulate --input crlf.csv --out S.csv --json",
          VOLTS("crlf.csv", crlf=True), expect="ok"))
    add(C(k, "--input with a UTF-8 BOM (accepted)",
          "sweep --input bom.csv --param KT2v=1e4:2e4:2 --no-progress --out W.csv --json",
          VOLTS("bom.csv", bom=True), expect="ok"))
    add(C(k, "recording CSV with a UTF-8 BOM (accepted)", "validate bom.csv --params P.json --json", P,
          REC("bom", csv_text=lambda t: b"\xef\xbb\xbf" + t.encode()), expect="ok"))
    add(C(k, "sidecar with a UTF-8 BOM (accepted)", "validate rec.csv --params P.json --json", P,
          REC(sidecar_text=lambda m: b"\xef\xbb\xbf" + json.dumps(m).encode()), expect="ok"))
    add(C(k, "--params with a UTF-8 BOM (accepted)", "ik 0.5 0.2 0.3 --params Pb.json --json",
          FILE("Pb.json", b"\xef\xbb\xbf" + (DATA / "robotau_synthetic_01_true_params.json").read_bytes()),
          expect="ok"))

    # 3 -------------------------------------------------------------------------------------
    k = "3"
    add(C(k, "Ctrl-C after the first checkpoint (a previous R.json exists)",
          shlex.join(_interrupt_run_args()) + " --json", R, PRIOR("R.json"), interrupt=CKPT,
          expect="any", after=_stash_checkpoint(),
          note="SIGINT once R.json.ckpt.npz appears; exit 130 expected, R.json kept"))
    add(C(k, "--resume from the genuine checkpoint of that run", _identify("--resume --json"), R,
          PRIOR("R.json"), CKPT_FILE("real"), expect="ok", may_delete=(CKPT,),
          modes={"R.json": None}, verify=_resumed, note="continues the interrupted run"))
    add(C(k, "--resume, checkpoint empty", _identify("--resume --json"), R, PRIOR("R.json"),
          CKPT_FILE("empty"), culprit=(CKPT,)))
    add(C(k, "--resume, checkpoint truncated", _identify("--resume --json"), R, PRIOR("R.json"),
          CKPT_FILE("truncated"), culprit=(CKPT,)))
    add(C(k, "--resume, checkpoint random bytes", _identify("--resume --json"), R, PRIOR("R.json"),
          CKPT_FILE("random"), culprit=(CKPT,)))
    add(C(k, "--resume, checkpoint without 'fingerprint'", _identify("--resume --json"), R,
          PRIOR("R.json"), CKPT_FILE("missing-key"), culprit=(CKPT,)))
    add(C(k, "--resume, checkpoint without solver state s0", _identify("--resume --json"), R,
          PRIOR("R.json"), CKPT_FILE("missing-state"), culprit=(CKPT,)))
    add(C(k, "--resume, checkpoint holding a pickled object array", _identify("--resume --json"), R,
          PRIOR("R.json"), CKPT_FILE("pickle"), culprit=(CKPT,)))
    add(C(k, "--resume, checkpoint of a different run (--seed 1)", _identify("--seed 1 --resume --json"),
          R, PRIOR("R.json"), CKPT_FILE("real"), culprit=(CKPT,)))
    add(C(k, "--resume, checkpoint with Z of another number of starts", _identify("--resume --json"), R,
          PRIOR("R.json"), CKPT_FILE("wrong-shape"), culprit=(CKPT,)))
    add(C(k, "--resume, checkpoint path is a directory", _identify("--resume --json"), R,
          DIR(CKPT), culprit=(CKPT,)))
    add(C(k, "--resume with no checkpoint (must say so and run)", _identify("--resume --json"), R,
          expect="ok", stderr_has="no checkpoint", modes={"R.json": None}))
    # identify with a window start: the window's start, kept beside the fit's checkpoint
    WIN = shlex.join(_window_run_args())
    add(C(k, "identify --window: Ctrl-C after the window's checkpoint (a previous R.json exists)",
          WIN + " --json", R, PRIOR("R.json"), interrupt=WIN_CKPT, expect="any",
          after=_stash_checkpoint("identify --window"),
          note="SIGINT once R.json.ckpt.window.npz appears; exit 130 expected, R.json kept"))
    add(C(k, "identify --window --resume from the genuine window checkpoint of that run",
          WIN + " --resume --json", R, CKPT_FILE("real", WIN_CKPT, "identify --window"), expect="ok",
          may_delete=(WIN_CKPT,), modes={"R.json": None}, stderr_has="resuming from R.json.ckpt.window.npz",
          verify=_window_resumed, note="the whole recording's fit, without the window's fits"))
    _damaged_checkpoints(add, k, WIN, WIN_CKPT, "identify --window", R, state=False)
    add(C(k, "identify --window --resume, window checkpoint of a different run (--seed 1)",
          WIN + " --seed 1 --resume --json", R, CKPT_FILE("real", WIN_CKPT, "identify --window"),
          culprit=(WIN_CKPT, "different run"), max_wall=FAST_S))
    # design: the same, for its optimisation's checkpoint
    DRUN = shlex.join(_design_run_args())
    add(C(k, "design: Ctrl-C after the first checkpoint (a previous E.csv exists)", DRUN + " --json", P,
          PRIOR("E.csv"), interrupt=DES_CKPT, expect="any", after=_stash_checkpoint("design"),
          note="SIGINT once E.csv.ckpt.npz appears; exit 130 expected, E.csv kept"))
    add(C(k, "design --resume from the genuine checkpoint of that run", DRUN + " --resume --json", P,
          CKPT_FILE("real", DES_CKPT, "design"), expect="ok", may_delete=(DES_CKPT,),
          modes={"E.csv": None, "E.json": None}, verify=_design_resumed, note="continues the interrupted run"))
    _damaged_checkpoints(add, k, DRUN, DES_CKPT, "design", P, state=True)
    add(C(k, "design --resume, checkpoint of a different design (--seed 1)",
          DRUN + " --seed 1 --resume --json", P, CKPT_FILE("real", DES_CKPT, "design"),
          culprit=(DES_CKPT, "different design"), max_wall=FAST_S))
    add(C(k, "design --resume, checkpoint path is a directory", DRUN + " --resume --json", P,
          DIR(DES_CKPT), culprit=(DES_CKPT,), max_wall=FAST_S))
    add(C(k, "design --resume, checkpoint identify's (not a design's)", DRUN + " --resume --json", P,
          CKPT_FILE("real", DES_CKPT), culprit=(DES_CKPT,), max_wall=FAST_S))
    add(C(k, "design --resume with no checkpoint (must say so and run)", DRUN + " --resume --json", P,
          expect="ok", stderr_has="no checkpoint", modes={"E.csv": None}))
    # sweep: the finished members
    WRUN = shlex.join(_sweep_run_args())
    add(C(k, "sweep: Ctrl-C after the first checkpoint (a previous W.csv exists)", WRUN + " --json",
          PRIOR("W.csv"), interrupt=SW_CKPT, expect="any", after=_stash_checkpoint("sweep"),
          note="SIGINT once W.csv.ckpt.npz appears; exit 130 expected, W.csv kept"))
    add(C(k, "sweep --resume from the genuine checkpoint of that run", WRUN + " --resume --json",
          CKPT_FILE("real", SW_CKPT, "sweep"), expect="ok", may_delete=(SW_CKPT,),
          modes={"W.csv": None}, verify=_sweep_resumed, note="continues the interrupted run"))
    _damaged_checkpoints(add, k, WRUN, SW_CKPT, "sweep", state=False)
    add(C(k, "sweep --resume, checkpoint of a different sweep (--t-final 0.4)",
          WRUN.replace("--t-final 0.5", "--t-final 0.4") + " --resume --json",
          CKPT_FILE("real", SW_CKPT, "sweep"), culprit=(SW_CKPT, "different sweep"), max_wall=FAST_S))
    add(C(k, "sweep --resume, checkpoint identify's (not a sweep's)", WRUN + " --resume --json",
          CKPT_FILE("real", SW_CKPT), culprit=(SW_CKPT,), max_wall=FAST_S))
    add(C(k, "sweep --resume with --coordinator (several processes keep no checkpoint)",
          WRUN + " --resume --coordinator 127.0.0.1:1 --num-processes 2 --process-id 0 --json",
          culprit=("--resume", "--coordinator"), max_wall=FAST_S))
    # tune: the optimiser's state
    TRUN = shlex.join(_tune_run_args())
    add(C(k, "tune: Ctrl-C after the first checkpoint (a previous T.json exists)", TRUN + " --json",
          PRIOR("T.json"), interrupt=TU_CKPT, expect="any", after=_stash_checkpoint("tune"),
          note="SIGINT once T.json.ckpt.npz appears; exit 130 expected, T.json kept"))
    add(C(k, "tune --resume from the genuine checkpoint of that run", TRUN + " --resume --json",
          CKPT_FILE("real", TU_CKPT, "tune"), expect="ok", may_delete=(TU_CKPT,),
          modes={"T.json": None}, stderr_has="resuming from", verify=_tune_resumed,
          note="continues the interrupted run"))
    _damaged_checkpoints(add, k, TRUN, TU_CKPT, "tune", state=True)
    add(C(k, "tune --resume, checkpoint of a different tuning (--lr 0.1)",
          TRUN + " --lr 0.1 --resume --json", CKPT_FILE("real", TU_CKPT, "tune"),
          culprit=(TU_CKPT, "different tuning"), max_wall=FAST_S))
    add(C(k, "tune --resume, checkpoint identify's (not a tuning's)", TRUN + " --resume --json",
          CKPT_FILE("real", TU_CKPT), culprit=(TU_CKPT,), max_wall=FAST_S))
    add(C(k, "tune --resume without --out", "tune --steps 2 --resume --json",
          culprit=("--resume", "--out"), max_wall=FAST_S))
    add(C(k, "tune --resume with no checkpoint (must say so and run)", "tune --steps 2 --out T.json --resume --json",
          expect="ok", stderr_has="no checkpoint", modes={"T.json": None}))

    # 4 -------------------------------------------------------------------------------------
    k = "4"
    add(C(k, 'sidecar "n_samples": null', _identify("--json"), REC(meta=_sidecar_edit(n_samples=None)),
          culprit=("rec.json", "n_samples")))
    add(C(k, 'sidecar "columns": 5', _identify("--json"), REC(meta=_sidecar_edit(columns=5)),
          culprit=("rec.json", "columns")))
    add(C(k, 'sidecar "voltage_noise_std": NaN', "validate rec.csv --params P.json --json", P,
          REC(sidecar_text=_sidecar_raw("voltage_noise_std", "NaN")), culprit=("rec.json", "NaN")))
    add(C(k, 'sidecar "sample_rate_hz": Infinity', "validate rec.csv --params P.json --json", P,
          REC(sidecar_text=_sidecar_raw("sample_rate_hz", "Infinity")), culprit=("rec.json", "Infinity")))
    add(C(k, 'sidecar "sample_rate_hz": a 400-digit integer', "validate rec.csv --params P.json --json",
          P, REC(sidecar_text=_sidecar_raw("sample_rate_hz", BIG_INT)), culprit=("rec.json",)))
    add(C(k, 'sidecar "sample_rate_hz": "200" (a string)', "validate rec.csv --params P.json --json", P,
          REC(meta=_sidecar_edit(sample_rate_hz="200")), culprit=("rec.json", "sample_rate_hz")))
    add(C(k, 'sidecar "n_samples": 149 (CSV has 150)', "validate rec.csv --params P.json --json", P,
          REC(meta=_sidecar_edit(n_samples=149)), culprit=("rec.json", "n_samples")))
    add(C(k, 'sidecar "voltage_noise_std": -1', "validate rec.csv --params P.json --json", P,
          REC(meta=_sidecar_edit(voltage_noise_std=-1)), culprit=("rec.json", "voltage_noise_std")))
    add(C(k, "sidecar is a JSON array", "validate rec.csv --params P.json --json", P,
          REC(sidecar_text=lambda m: "[1, 2]\n"), culprit=("rec.json",)))
    add(C(k, "sidecar without 'controller'", "validate rec.csv --params P.json --json", P,
          REC(meta=lambda m: {k2: v for k2, v in m.items() if k2 != "controller"}),
          culprit=("rec", "controller")))
    add(C(k, "sidecar controller kp with 2 values", "validate rec.csv --params P.json --json", P,
          REC(meta=lambda m: m["controller"].update(kp=[1, 2])), culprit=("rec.json", "kp")))
    add(C(k, 'sidecar "voltage_limit": "high"', "validate rec.csv --params P.json --json", P,
          REC(meta=_sidecar_edit(voltage_limit="high")), culprit=("rec.json", "voltage_limit")))
    add(C(k, "sidecar 'columns' lists a column the CSV lacks", "validate rec.csv --params P.json --json",
          P, REC(meta=lambda m: m["columns"].append("extra")), culprit=("rec.json", "columns")))
    PS = FILE("P.json", PARAMS_SHAPE)
    add(C(k, '--params {"parameters":{"KT2v":{"val":2e4}}}', "ik 0.5 0.2 0.3 --params P.json --json", PS,
          culprit=("P.json", "KT2v")))
    add(C(k, '--params {"parameters":{"KT2v":{"val":2e4}}}', f"{SIM} --params P.json --out S.csv --json",
          PS, culprit=("P.json", "KT2v")))
    add(C(k, '--params {"parameters":{"KT2v":{"val":2e4}}}', f"{SWEEP} --params P.json --out W.csv --json",
          PS, culprit=("P.json", "KT2v")))
    add(C(k, '--params {"parameters":{"KT2v":{"val":2e4}}}', f"{RECORD} --out X.csv --json", PS,
          culprit=("P.json", "KT2v")))
    add(C(k, '--params {"parameters":{"KT2v":{"val":2e4}}}', "validate rec.csv --params P.json --json",
          R, PS, culprit=("P.json", "KT2v")))
    add(C(k, '--init {"parameters":{"KT2v":{"val":2e4}}}', _identify("--init P.json --json"), R, PS,
          culprit=("P.json", "KT2v")))
    add(C(k, "--params a 400-digit integer", "poles --params P.json --json",
          FILE("P.json", '{"KT2v": %s}\n' % BIG_INT), culprit=("P.json",)))
    add(C(k, "--params NaN token", "poles --params P.json --json", FILE("P.json", '{"KT2v": NaN}\n'),
          culprit=("P.json",)))
    add(C(k, "--params an unknown name", f"{SIM} --params P.json --out S.csv --json",
          FILE("P.json", '{"KT2vv": 2e4}\n'), culprit=("P.json", "KT2vv")))
    add(C(k, '--params a string value "2e4"', "poles --params P.json --json",
          FILE("P.json", '{"KT2v": "2e4"}\n'), culprit=("P.json", "KT2v")))
    add(C(k, "--params a null value", "poles --params P.json --json", FILE("P.json", '{"KT2v": null}\n'),
          culprit=("P.json", "KT2v")))
    add(C(k, "--params a boolean value", "poles --params P.json --json",
          FILE("P.json", '{"KT2v": true}\n'), culprit=("P.json", "KT2v")))
    add(C(k, "--params a negative stiffness", f"{SIM} --params P.json --out S.csv --json",
          FILE("P.json", '{"KT2v": -2e4}\n'), culprit=("P.json", "KT2v")))
    add(C(k, "--params a zero inertia", "poles --params P.json --json",
          FILE("P.json", '{"Jp4v": 0}\n'), culprit=("P.json", "Jp4v")))
    add(C(k, "--params a JSON array", "ik 0.5 0.2 0.3 --params P.json --json", FILE("P.json", "[1, 2]\n"),
          culprit=("P.json",)))
    add(C(k, '--params {"parameters": [1, 2]}', "ik 0.5 0.2 0.3 --params P.json --json",
          FILE("P.json", '{"parameters": [1, 2]}\n'), culprit=("P.json", "parameters")))
    add(C(k, "--params duplicate key", "poles --params P.json --json",
          FILE("P.json", '{"KT2v": 2e4, "KT2v": 3e4}\n'), culprit=("P.json", "KT2v")))
    add(C(k, "--params a parameter beside 'parameters'", "poles --params P.json --json",
          FILE("P.json", '{"parameters": {"KT2v": 2e4}, "m2": 3.0}\n'), culprit=("P.json", "m2")))
    add(C(k, "identify, a key twice in the sidecar", _identify("--json"),
          REC(sidecar_text=lambda m: json.dumps(m)[:-1] + ', "sample_rate_hz": 100.0}\n'),
          culprit=("rec.json", "sample_rate_hz")))
    add(C(k, "track --gains [1,2]", "track --gains G.json --json", FILE("G.json", "[1, 2]\n"),
          culprit=("G.json",)))
    add(C(k, 'track --gains {"gains":{"foo":1}}', "track --gains G.json --json",
          FILE("G.json", '{"gains": {"foo": 1}}\n'), culprit=("G.json", "foo")))
    add(C(k, "track --gains kp with a string", "track --gains G.json --json",
          FILE("G.json", json.dumps({"gains": {**GAINS_OK["gains"], "kp": [1, "x", 3]}})),
          culprit=("G.json", "kp")))
    add(C(k, "track --gains kp of 2 values", "track --gains G.json --json",
          FILE("G.json", json.dumps({"gains": {**GAINS_OK["gains"], "kp": [1, 2]}})),
          culprit=("G.json", "kp")))
    add(C(k, "track --gains for another controller (--controller ctc)",
          "track --controller ctc --gains G.json --json", G, culprit=("G.json",)))
    add(C(k, "validate --params: an identify result whose value is null",
          "validate rec.csv --params Rp.json --json", R,
          FILE("Rp.json", '{"parameters": {"KT2v": {"value": null, "std": 1}}}\n'),
          culprit=("Rp.json", "KT2v")))

    # 5 -------------------------------------------------------------------------------------
    k = "5"
    for opt, val in (("--duration", "inf"), ("--duration", "-1"), ("--duration", "0"),
                     ("--rate", "inf"), ("--rate", "0"), ("--rate", "-5"), ("--rate", "nan")):
        add(C(k, f"simulate {opt} {val}", f"simulate --step vertical=10 {opt} {val} --out S.csv --json",
              culprit=(opt,)))
    for opt, val in (("--duration", "nan"), ("--duration", "0"), ("--rate", "inf"), ("--rate", "-1"),
                     ("--controller-period", "0"), ("--max-speed", "1 nan 1"), ("--margin", "-0.1")):
        add(C(k, f"design {opt} {val}", f"design --params P.json {opt} {val} --out E.csv --json", P,
              culprit=(opt,)))
    add(C(k, "simulate --step vertical=nan", "simulate --step vertical=nan --out S.csv --json",
          culprit=("--step",)))
    add(C(k, "simulate --step vertical=1e400", "simulate --step vertical=1e400 --out S.csv --json",
          culprit=("--step",)))
    add(C(k, "simulate --step unknown joint", "simulate --step sideways=10 --out S.csv --json",
          culprit=("sideways",)))
    add(C(k, "simulate --step without =", "simulate --step 10 --out S.csv --json", culprit=("--step",)))
    add(C(k, "simulate --start nan,0.5,0.5", f"{SIM} --start nan,0.5,0.5 --out S.csv --json",
          culprit=("--start",)))
    add(C(k, "simulate --start with two values", f"{SIM} --start 0,0.5 --out S.csv --json",
          culprit=("--start",)))
    add(C(k, "simulate --start outside the joint limits", f"{SIM} --start 0,5,5 --out S.csv --json",
          expect="any", culprit=("--start",)))
    add(C(k, "simulate --rate 1e12 (10^12 samples)", "simulate --step vertical=10 --rate 1e12 --out S.csv --json",
          culprit=("--rate",), memlimit=True))
    add(C(k, "--input time not increasing", "simulate --input U.csv --out S.csv --json",
          VOLTS(rows=["0,0,0,14.6", "0.02,0,0,14.6", "0.01,0,0,14.6"]), culprit=("U.csv", "t")))
    add(C(k, "--input an infinite voltage", "simulate --input U.csv --out S.csv --json",
          VOLTS(rows=["0,0,0,14.6", "0.01,0,inf,14.6", "0.02,0,0,14.6"]), culprit=("U.csv",)))
    for val in ("-1", "inf", "0"):
        add(C(k, f"figure22 --duration {val}", f"figure22 --out F.png --duration {val} --json",
              culprit=("--duration",)))
    for opt, val in (("--duration", "-1"), ("--duration", "inf"), ("--rate", "0"),
                     ("--voltage-noise", "-1"), ("--voltage-noise", "nan")):
        add(C(k, f"record {opt} {val}", f"{RECORD} --out X.csv {opt} {val} --json", P, culprit=(opt,)))
    add(C(k, "record --duration 0.5 (short)", f"{RECORD} --out X.csv --duration 0.5 --json", P,
          expect="any", note="a short recording saturates"))
    add(C(k, "sweep --t-final 0", f"{SWEEP} --t-final 0 --out W.csv --json", culprit=("--t-final",)))
    add(C(k, "sweep --t-final inf", f"{SWEEP} --t-final inf --out W.csv --json", culprit=("--t-final",)))
    add(C(k, "sweep negative stiffness KT2v=-2e4:2e4:3",
          "sweep --step vertical=10 --param KT2v=-2e4:2e4:3 --t-final 0.1 --no-progress --out W.csv --json",
          culprit=("KT2v",)))
    add(C(k, "sweep zero inertia Jp4v=0:1e-3:2",
          "sweep --step vertical=10 --param Jp4v=0:1e-3:2 --t-final 0.1 --no-progress --out W.csv --json",
          culprit=("Jp4v",)))
    add(C(k, "sweep --log from 0", "sweep --step vertical=10 --param KT2v=0:2e4:3 --log --t-final 0.1 "
          "--no-progress --out W.csv --json", culprit=("KT2v",)))
    for spec in ("KT2v=nan:2e4:3", "KT2v=1e4:2e4:0", "KT2v=1e4:2e4:2.5", "KT2v=1e4:2e4:-3",
                 "Bogus=1:2:2", "KT2v", "KT2v=1e4:inf:3"):
        add(C(k, f"sweep --param {spec}", f"sweep --step vertical=10 --param {spec} --t-final 0.1 "
              "--no-progress --out W.csv --json", culprit=(spec.split("=")[0],)))
    add(C(k, "sweep --param KT2v=1:2:1e9 (a billion members)",
          "sweep --step vertical=10 --param KT2v=1:2:1000000000 --t-final 0.1 --no-progress --out W.csv --json",
          expect="any", culprit=("KT2v",), memlimit=True, max_wall=60,
          note="a grid too large to evaluate should be refused, not attempted"))
    add(C(k, "sweep --samples 0", "sweep --step vertical=10 --param KT2v=1e4:2e4 --samples 0 "
          "--out W.csv --json", culprit=("--samples",)))
    add(C(k, "sweep --kp nan,1,1", "sweep --controller pid-step --kp nan,1,1 --param KT2v=1e4:2e4:2 "
          "--t-final 0.1 --no-progress --out W.csv --json", culprit=("--kp",)))
    add(C(k, "sweep --kp 1,2", "sweep --controller pid-step --kp 1,2 --param KT2v=1e4:2e4:2 "
          "--t-final 0.1 --no-progress --out W.csv --json", culprit=("--kp",)))
    add(C(k, "sweep --ref vertical=nan", "sweep --controller pid-step --ref vertical=nan "
          "--param KT2v=1e4:2e4:2 --t-final 0.1 --no-progress --out W.csv --json", culprit=("--ref",)))
    add(C(k, "sweep --chunk 0", f"{SWEEP} --chunk 0 --out W.csv --json", culprit=("--chunk",)))
    add(C(k, "sweep --rate 0", f"{SWEEP} --rate 0 --out W.csv --json", culprit=("--rate",)))
    add(C(k, "sweep --max-steps 0", f"{SWEEP} --max-steps 0 --out W.csv --json", culprit=("--max-steps",)))
    for opt, val in (("--spread", "0"), ("--spread", "nan"), ("--starts", "0"), ("--max-iter", "0"),
                     ("--seed", "1.5")):
        add(C(k, f"identify {opt} {val}", f"identify rec.csv --out R.json --no-progress {opt} {val} --json",
              R, culprit=(opt,)))
    add(C(k, "identify --optimizer optax --lr inf", _identify("--optimizer optax --lr inf --json"), R,
          culprit=("--lr",)))
    add(C(k, "identify --estimate KT2v,KT2v (twice)", _identify("--estimate KT2v,KT2v --json"), R,
          culprit=("KT2v",), max_wall=FAST_S * 2))
    for opt, val in (("--duration", "inf"), ("--duration", "0"), ("--dt", "0"), ("--dt", "nan"),
                     ("--blend", "100"), ("--speed", "1e-9")):
        add(C(k, f"trajectory {opt} {val}", f"trajectory line {opt} {val} --out T.csv --json",
              culprit=(opt,)))
    add(C(k, "trajectory --dt 1e-12 (10^13 samples)", "trajectory line --dt 1e-12 --out T.csv --json",
          culprit=("--dt",), memlimit=True))
    add(C(k, "trajectory --start nan 0 0", "trajectory line --start nan 0 0 --out T.csv --json",
          culprit=("--start",)))
    add(C(k, "trajectory beyond the reach", "trajectory line --start 5 5 5 --end 6 6 6 --out T.csv --json",
          expect="any", culprit=("--start",)))
    add(C(k, "fk theta nan", "fk nan 0.5 0.3 --json", culprit=("theta",)))
    add(C(k, "fk r inf", "fk 0 inf 0.3 --json", culprit=("r",)))
    add(C(k, "fk --offset nan", "fk 0 0.5 0.3 --offset nan --json", culprit=("--offset",)))
    add(C(k, "ik x 1e400", "ik 1e400 0 0 --json", culprit=("x",)))
    add(C(k, "ik x nan", "ik nan 0 0.3 --json", culprit=("x",)))
    add(C(k, "poles --at theta=nan", "poles --at theta=nan,r=0.5,z=0.5 --json", culprit=("--at",)))
    add(C(k, "poles --at r=abc", "poles --at r=abc --json", culprit=("--at",)))
    add(C(k, "poles --at q=1 (unknown)", "poles --at q=1 --json", culprit=("q",)))
    add(C(k, "place --poles nan -6 -31", "place --poles nan -6 -31 --json", culprit=("--poles",)))
    add(C(k, "place --poles -3 -6 (two)", "place --poles -3 -6 --json", culprit=("--poles",)))
    add(C(k, "place --poles -3 -3 -3 (repeated)", "place --poles -3 -3 -3 --json", expect="any",
          culprit=("pole",)))
    for opt, val in (("--steps", "0"), ("--lr", "inf"), ("--spread", "1.5"), ("--robust", "-1"),
                     ("--clip", "0")):
        add(C(k, f"tune {opt} {val}", f"tune {opt} {val} --json", culprit=(opt,)))
    add(C(k, "tune --step nan 0 0", "tune --step nan 0 0 --json", culprit=("--step",)))
    add(C(k, "workspace --offset inf", "workspace --out W.png --offset inf --json", culprit=("--offset",)))

    # 6 -------------------------------------------------------------------------------------
    k = "6"
    add(C(k, "identify --plot R.txt (not a figure format)", _identify("--plot R.txt --json"), R,
          culprit=("R.txt",), max_wall=FAST_S))
    add(C(k, "identify A.csv A.csv (a recording twice)", _identify("--json", rec="rec.csv rec.csv"), R,
          culprit=("rec.csv",), max_wall=FAST_S))
    add(C(k, "identify A.csv sub/../A.csv", _identify("--json", rec="rec.csv sub/../rec.csv"), R,
          DIR("sub"), culprit=("rec.csv",), max_wall=FAST_S))
    add(C(k, "identify A.csv B.csv, B a copy of A", _identify("--json", rec="rec.csv rec2.csv"), R,
          REC("rec2"), culprit=("rec2.csv", "rec.csv"), max_wall=FAST_S))
    add(C(k, "identify A.csv B.csv --optimizer optax", _identify("--optimizer optax --json",
          rec="rec.csv rec2.csv"), R, R2, culprit=("--optimizer",), max_wall=FAST_S))
    add(C(k, "identify A.csv B.csv --first a parameter file, not a result",
          "identify rec.csv rec2.csv --out R.json --first G1.json --max-iter 2 --no-progress --json", R, R2,
          FILE("G1.json", '{"KT2v": 20000}\n'), culprit=("G1.json",), max_wall=FAST_S))
    add(C(k, "identify A.csv --first (one recording)", _identify("--first G1.json --json"), R,
          FILE("G1.json", '{"KT2v": 20000}\n'), culprit=("--first",), max_wall=FAST_S))
    add(C(k, "identify A.csv B.csv --first with --window", _identify("--first G1.json --window 0 --json",
          rec="rec.csv rec2.csv"), R, R2, FILE("G1.json", '{"KT2v": 20000}\n'), culprit=("--window",),
          max_wall=FAST_S))
    add(C(k, "design --out E.txt (not a CSV)", f"{DES} --out E.txt --json", P, culprit=("E.txt",), max_wall=FAST_S))
    add(C(k, "design --margin 0.6", f"{DES} --out E.csv --margin 0.6 --json", P, culprit=("--margin",),
          max_wall=FAST_S))
    add(C(k, "design --target bogus", f"{DES} --out E.csv --target KT9b --json", P, culprit=("KT9b",),
          max_wall=FAST_S))
    add(C(k, "design --target with --criterion count", f"{DES} --out E.csv --target c2h --criterion count --json",
          P, culprit=("--target", "--criterion"), max_wall=FAST_S))
    add(C(k, "design --duration × --rate too many samples", "design --params P.json --duration 1e6 --rate 1e6 "
          "--out E.csv --json", P, culprit=("--duration",), max_wall=FAST_S))
    add(C(k, "design --given A.csv A.csv (a recording twice)", f"{DES} --out E.csv --given rec.csv rec.csv --json",
          P, R, culprit=("rec.csv", "twice"), max_wall=FAST_S))
    add(C(k, "design --given A.csv B.csv, B a copy of A", f"{DES} --out E.csv --given rec.csv rec2.csv --json",
          P, R, REC("rec2"), culprit=("rec2.csv", "rec.csv"), max_wall=FAST_S))
    add(C(k, "design --given a missing file", f"{DES} --out E.csv --given none.csv --json", P,
          culprit=("none.csv",), max_wall=FAST_S))
    add(C(k, "design --given a voltage table (no sidecar)", f"{DES} --out E.csv --given U.csv --json", P, U,
          culprit=("U",), max_wall=FAST_S))
    add(C(k, "record --excitation a missing file", "record --params P.json --excitation none.csv --out R.csv --json",
          P, culprit=("none.csv",), max_wall=FAST_S))
    add(C(k, "record --excitation without its sidecar", "record --params P.json --excitation E.csv --out R.csv "
          "--json", P, FILE("E.csv", "t,theta_ref,r_ref,z_ref\n0,1.5,0.45,0.5\n"), culprit=("E.json",),
          max_wall=FAST_S))
    add(C(k, "record --excitation a recording's sidecar, not an experiment's",
          "record --params P.json --excitation rec.csv --out R.csv --json", P, R, culprit=("rec.json",),
          max_wall=FAST_S))
    add(C(k, "sweep --metric bogus", f"{SWEEP} --out W.csv --plot W.png --metric bogus --json",
          culprit=("bogus",), max_wall=FAST_S))
    add(C(k, "sweep --metric bogus without --plot", f"{SWEEP} --out W.csv --metric bogus --json",
          expect="any", culprit=("bogus",), max_wall=FAST_S,
          note="--metric only matters with --plot"))
    add(C(k, "sweep --plot W.txt", f"{SWEEP} --out W.csv --plot W.txt --json", culprit=("W.txt",),
          max_wall=FAST_S))
    add(C(k, "sweep --model bogus", f"{SWEEP} --model bogus --out W.csv --json", culprit=("bogus",),
          max_wall=FAST_S))
    add(C(k, "identify --estimate bogus", _identify("--estimate bogus --json"), R, culprit=("bogus",),
          max_wall=FAST_S))
    add(C(k, "identify --model bogus", _identify("--model bogus --json"), R, culprit=("bogus",),
          max_wall=FAST_S))
    add(C(k, "identify --preset bogus", _identify("--preset bogus --json"), R, culprit=("bogus",),
          max_wall=FAST_S))
    add(C(k, "validate --plot V.txt", "validate rec.csv --params P.json --plot V.txt --json", R, P,
          culprit=("V.txt",), max_wall=FAST_S))
    add(C(k, "validate --model bogus", "validate rec.csv --params P.json --model bogus --json", R, P,
          culprit=("bogus",), max_wall=FAST_S))
    add(C(k, "simulate --plot S.txt", f"{SIM} --out S.csv --plot S.txt --json", culprit=("S.txt",),
          max_wall=FAST_S))
    add(C(k, "simulate --preset bogus", f"{SIM} --preset bogus --out S.csv --json", culprit=("bogus",),
          max_wall=FAST_S))
    add(C(k, "trajectory --plot T.txt", "trajectory line --out T.csv --plot T.txt --json",
          culprit=("T.txt",), max_wall=FAST_S))
    add(C(k, "workspace --out W.txt", "workspace --out W.txt --json", culprit=("W.txt",), max_wall=FAST_S))
    add(C(k, "figure22 --out F.csv", "figure22 --out F.csv --json", culprit=("F.csv",), max_wall=FAST_S))
    add(C(k, "track --plot T.txt", "track --plot T.txt --json", culprit=("T.txt",), max_wall=FAST_S))
    add(C(k, "emps --models bogus", "emps --models bogus --json", culprit=("bogus",), max_wall=FAST_S))
    add(C(k, "place --preset bogus", "place --preset bogus --json", culprit=("bogus",), max_wall=FAST_S))
    add(C(k, "tune --preset bogus", "tune --preset bogus --json", culprit=("bogus",), max_wall=FAST_S))
    add(C(k, "record --out X.txt (not .csv)", f"{RECORD} --out X.txt --json", P, culprit=("X.txt",),
          max_wall=FAST_S))
    add(C(k, "record --preset bogus", f"{RECORD} --out X.csv --preset bogus --json", P,
          culprit=("bogus",), max_wall=FAST_S))
    add(C(k, "demo --only bogus", "demo --out D --only bogus --json", culprit=("bogus",), max_wall=FAST_S))
    add(C(k, "demo --only workspace,bogus", "demo --out D --only workspace,bogus --json",
          culprit=("bogus",), max_wall=FAST_S))

    # 7 -------------------------------------------------------------------------------------
    k = "7"
    for what, cmd, culprit in (
            ("unknown option", "fk 0 0.5 0.3 --bogus --json", "--bogus"),
            ("missing argument", "fk 0 0.5 --json", "z"),
            ("bad choice", "ik 0.5 0.2 0.3 --branch 2 --json", "--branch"),
            ("unknown command", "--json bogus", "bogus"),
            ("unknown command, --json after", "bogus --json", "bogus"),
            ("no command", "--json", "COMMAND"),
            ("required options missing", "identify --json", "recording"),
            ("required group missing", "sweep --out W.csv --json", "--input"),
            ("mutually exclusive options", "simulate --input U.csv --step vertical=1 --out S.csv --json",
             "--step"),
            ("option without its value", "record --params P.json --out X.csv --rate --json", "--rate"),
            ("bad choice", "tune --joint bogus --json", "--joint"),
            ("mutually exclusive options", "trajectory line --out T.csv --blend 1 --speed 1 --json",
             "--speed"),
            ("nargs + with no value", "place --poles --json", "--poles"),
            ("bad type", "fk 0 0.5 0.3 --offset abc --json", "--offset"),
            ("bad type", "identify rec.csv --out R.json --starts 1.5 --json", "--starts"),
            ("bad choice", "simulate --model bogus --step vertical=10 --out S.csv --json", "--model"),
            ("--json=yes", "fk 0 0.5 0.3 --json=yes", "--json")):
        add(C(k, what, cmd, culprit=(culprit,)))

    # 8 -------------------------------------------------------------------------------------
    k = "8"
    add(C(k, "new CSV, umask 022", "trajectory line --out T.csv --json", expect="ok", modes={"T.csv": None}))
    add(C(k, "new CSV, umask 027", "trajectory line --out T.csv --json", expect="ok", modes={"T.csv": None},
          umask=0o027))
    add(C(k, "replacing a 0600 result (plain open() keeps the mode)", "trajectory line --out T.csv --json",
          PRIOR("T.csv"), CHMOD("T.csv", 0o600), expect="ok", modes={"T.csv": 0o600},
          note="a judgement call: open('w') on an existing file keeps its mode"))
    add(C(k, "new CSV and PNG", f"{SIM} --out S.csv --plot S.png --json", expect="ok",
          modes={"S.csv": None, "S.png": None}))
    add(C(k, "new PNG", "figure22 --out F.png --json", expect="ok", modes={"F.png": None}))
    add(C(k, "new PNG", "workspace --out W.png --json", expect="ok", modes={"W.png": None}))
    add(C(k, "new CSV and PNG", f"{SWEEP} --out W.csv --plot W.png --json", expect="ok",
          modes={"W.csv": None, "W.png": None}))
    add(C(k, "new PNGs in a new folder", "place --plot-dir figs --json", expect="ok", modes={"figs/*": None}))
    add(C(k, "new files in a new folder", "demo --out D --only workspace,line --json", expect="ok",
          modes={"D/*": None}))
    add(C(k, "new validate figure", "validate rec.csv --params P.json --plot V.png --json", R, P,
          expect="ok", modes={"V.png": None}))
    add(C(k, "new recording CSV and sidecar", f"{RECORD} --out X.csv --seed 1 --json", P, expect="ok",
          modes={"X.csv": None, "X.json": None}))
    add(C(k, "new tune result", "tune --steps 1 --out TU.json --json", expect="ok", modes={"TU.json": None}))
    add(C(k, "new result and a figure per recording, two recordings together",
          _identify("--plot F.png --json", rec="rec.csv rec2.csv"), R, R2, expect="ok",
          modes={"R.json": None, "F.png": None, "F-1.png": None, "F-2.png": None}))
    add(C(k, "new track figure", "track --plot TR.png --json", expect="ok", modes={"TR.png": None}))
    return L


# ---------------------------------------------------------------------------------------------
def _emps_dir() -> Path:
    env = os.environ.get("ROBOTAU_EMPS_DIR")
    return Path(env) if env else REPO.parent / "shared" / "data" / "emps"


ENTRY = "module"


def _command(argv: list[str]) -> list[str]:
    if ENTRY == "script":
        return [str(Path(sys.executable).with_name("robotau")), *argv]
    return [sys.executable, "-m", "identification.cli", *argv]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in [env.get("PYTHONPATH")] if p])
    env.setdefault("MPLBACKEND", "Agg")
    return env


def _interrupt_when(proc: subprocess.Popen, path: Path, timeout: float) -> str:
    """SIGINT ``proc`` as soon as ``path`` appears (a checkpoint: kept as the genuine one).
    Returns what happened: "sent", "finished first" or "never appeared"."""
    t0 = time.monotonic()
    while proc.poll() is None and time.monotonic() - t0 < timeout:
        if path.is_file():
            try:
                data = path.read_bytes()
            except OSError:
                data = b""
            if data:
                if path.name == CKPT:
                    _CKPT_CACHE.setdefault("real", data)
                if proc.poll() is not None:
                    return "finished first"
                proc.send_signal(signal.SIGINT)
                return "sent"
        time.sleep(0.02)
    return "finished first" if path.exists() else "never appeared"


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def snapshot(d: Path) -> dict[str, tuple]:
    out: dict[str, tuple] = {}
    for root, dirs, files in os.walk(d):
        for name in dirs + files:
            p = Path(root) / name
            rel = str(p.relative_to(d))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_dir():
                out[rel] = ("dir",)
            else:
                try:
                    out[rel] = ("file", _sha(p), stat.S_IMODE(p.stat().st_mode))
                except OSError as e:
                    out[rel] = ("file", f"unreadable: {e}", None)
    return out


def check_file(p: Path) -> str | None:
    """None if ``p`` is a complete, valid file of its kind; else what is wrong."""
    data = p.read_bytes()
    if not data:
        return "empty"
    suffix = p.suffix.lower()
    if suffix == ".png":
        if not data.startswith(b"\x89PNG\r\n\x1a\n"):
            return "not a PNG"
        if not data.endswith(b"IEND\xaeB`\x82"):
            return "PNG without its IEND chunk (truncated)"
        return None
    if suffix == ".json":
        try:
            obj = json.loads(data.decode("utf-8"), parse_constant=lambda c: (_ for _ in ()).throw(
                ValueError(f"{c} token")))
        except (ValueError, UnicodeDecodeError) as e:
            return f"not strict JSON ({e})"
        return None if isinstance(obj, dict) else "JSON but not an object"
    if suffix == ".csv":
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError:
            return "CSV not UTF-8"
        if not text.endswith("\n"):
            return "CSV without a final newline (truncated)"
        rows = list(csv.reader(io.StringIO(text)))
        if len(rows) < 2 or not all(rows[0]):
            return "CSV without a header and data"
        width = len(rows[0])
        for i, row in enumerate(rows[1:], 2):
            if len(row) != width:
                return f"CSV row {i} has {len(row)} fields, the header {width}"
            try:
                [float(x) for x in row]
            except ValueError:
                return f"CSV row {i} has a non-number"
        return None
    if suffix == ".npz":
        import numpy as np
        try:
            with np.load(p, allow_pickle=False) as z:
                if not z.files:
                    return "npz without arrays"
                for key in z.files:
                    z[key]
        except Exception as e:  # noqa: BLE001
            return f"npz unreadable ({e.__class__.__name__})"
        return None
    if suffix == ".pdf":
        return None if data.startswith(b"%PDF") and b"%%EOF" in data[-1024:] else "PDF truncated"
    if suffix == ".svg":
        return None if data.rstrip().endswith(b"</svg>") else "SVG truncated"
    return "unknown file type (cannot tell complete)"


def _files_of(argv: list[str]) -> tuple[set[str], set[str], set[str]]:
    """(inputs, results, result folders) named on the command line, relative to the folder."""
    cmd = next((a for a in argv if not a.startswith("-")), "")
    inputs, outputs, outs, folders = set(), set(), [], set()
    positional = []
    i = argv.index(cmd) + 1 if cmd in argv else len(argv)
    while i < len(argv):
        a = argv[i]
        opt, eq, val = a.partition("=")
        if a.startswith("--") and a not in FLAGS and not (eq and opt in FLAGS):
            if not eq:
                i += 1
                val = argv[i] if i < len(argv) else ""
            if opt in INPUT_OPTS:
                inputs.add(os.path.normpath(val))
            elif (cmd, opt) in FOLDER_OUTPUT or opt == "--plot-dir":
                folders.add(os.path.normpath(val))
            elif opt in OUTPUT_OPTS:
                outputs.add(os.path.normpath(val))
                if opt == "--out":
                    outs.append(val)
        elif not a.startswith("-"):
            positional.append(a)
        i += 1
    if cmd in ("identify", "validate") and positional:
        rec = os.path.normpath(positional[0])
        inputs |= {rec, str(Path(rec).with_suffix(".json"))}
    if cmd == "identify":
        outputs |= {o + ".ckpt.npz" for o in outs}
    if cmd in ("record", "design"):                # REC.csv / EXC.csv and its sidecar
        outputs |= {str(Path(o).with_suffix(".json")) for o in outputs}
    return inputs, outputs - inputs, folders


def _message(stderr: str) -> str:
    """The line a user reads: ``robotau CMD: error: ...`` (after argparse's usage and any
    progress lines), else the last line of a traceback, else the first line."""
    import re
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    if not lines:
        return ""
    for pattern in (r"^robotau( [\w-]+)?: error: ", r"^robotau( [\w-]+)?: interrupted"):
        hit = next((ln for ln in lines if re.match(pattern, ln)), None)
        if hit:
            return hit
    if "Traceback" in stderr:
        tail = [ln for ln in lines if not ln.startswith(("File ", "^", "~"))]
        return tail[-1]
    hit = next((ln for ln in lines if "error:" in ln.lower()), None)
    return hit or lines[0]


def _json_check(argv: list[str], stdout: str, rc) -> str:
    if not any(a.startswith("--json") for a in argv):
        return "—"
    text = stdout.strip()
    if not text:
        return "NO: stdout empty"
    try:
        obj = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    except ValueError as e:
        return f"NO: not one JSON object ({str(e)[:60]})"
    if not isinstance(obj, dict):
        return "NO: not an object"
    if rc not in (0, "timeout") and "error" not in obj:
        return "NO: no 'error' key"
    return "yes"


def run_case(case: Case, timeout: float) -> Outcome:
    problems: list[str] = []
    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="robotau-case-") as tmp, \
            tempfile.TemporaryDirectory(prefix="robotau-log-") as logdir:
        d = Path(tmp)
        try:
            for f in case.setup:
                f(d)
        except Exception as e:  # noqa: BLE001  (a fixture that could not be made)
            return Outcome(case, "—", 0.0, "", "", "", "—", "—", "—", False,
                           [f"setup failed: {e}"], [])
        before = snapshot(d)
        interrupted = False
        argv = case.argv
        named_inputs, named_results, folders = _files_of(argv)
        results = set(named_results) | {r for r in before if any(
            r.startswith(f.rstrip("/") + "/") for f in folders)}
        out_p, err_p = Path(logdir) / "out", Path(logdir) / "err"
        mask = case.umask

        def pre():
            os.umask(mask)
            if case.memlimit:
                lim = 16 << 30
                resource.setrlimit(resource.RLIMIT_AS, (lim, lim))

        t0 = time.monotonic()
        with open(out_p, "wb") as fo, open(err_p, "wb") as fe:
            proc = subprocess.Popen(_command(argv), cwd=d, env=_env(), stdout=fo, stderr=fe,
                                    stdin=subprocess.DEVNULL, preexec_fn=pre)
            if case.interrupt:
                how = _interrupt_when(proc, d / case.interrupt, timeout)
                interrupted = how == "sent"
                if not interrupted:
                    notes.append(f"not interrupted: {case.interrupt} {how}")
                else:
                    notes.append(f"SIGINT sent {time.monotonic() - t0:.1f} s in")
            try:
                rc: int | str = proc.wait(timeout=max(1.0, timeout - (time.monotonic() - t0)))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                rc = "timeout"
        wall = time.monotonic() - t0
        stdout = out_p.read_text(errors="replace")
        stderr = err_p.read_text(errors="replace")
        for root, dirs, _ in os.walk(d):          # undo chmods before reading and cleaning up
            for n in dirs:
                os.chmod(Path(root) / n, 0o755)
        after = snapshot(d)
        if case.after:
            case.after(d)
        if case.verify:
            why = case.verify(d)
            if why:
                problems.append(why)

        # inputs: everything that was there and is not a result of the command
        bad_in = []
        for rel, b in before.items():
            if rel in results:
                continue
            a = after.get(rel)
            if a is None:
                if rel not in case.may_delete:
                    bad_in.append(f"{rel} deleted")
            elif b[0] == "file" and (a[0] != "file" or a[1] != b[1]):
                if rel in case.may_delete and a[0] == "file" and check_file(d / rel) is None:
                    continue
                bad_in.append(f"{rel} changed")
            elif b[0] != a[0] or (b[0] == "link" and a[1] != b[1]):
                bad_in.append(f"{rel} became a {a[0]}")
        # results named on the command line, and every new file
        bad_res = []
        for rel in sorted(results | (set(after) - set(before))):
            a, b = after.get(rel), before.get(rel)
            name = Path(rel).name
            if a is None:
                if b is not None and rel not in case.may_delete:
                    bad_res.append(f"{rel} deleted")
                continue
            if b is None and (name.startswith(".") or name.endswith(".tmp")):
                bad_res.append(f"stray {rel}")
                continue
            if a[0] == "dir":
                if b is None and rel in results:
                    notes.append(f"{rel} created as a folder")
                continue
            if b is not None and a[0] == b[0] == "file" and a[2] != b[2]:
                notes.append(f"{rel}: mode {b[2]:04o} -> {a[2]:04o}")
            if b is not None and a == b:
                continue
            p = d / rel
            if a[0] == "link":
                continue
            why = check_file(p)
            if why is not None and why.startswith("unknown") and rc == 0:
                why = None           # a success wrote a file type we do not check
            if why is not None:
                bad_res.append(f"{rel}: {why}")
            elif b is None and rc not in (0,):
                notes.append(f"left {rel} (valid) although the command failed")
        input_ok = "yes" if not bad_in else "NO: " + "; ".join(bad_in)
        result_ok = "yes" if not bad_res else "NO: " + "; ".join(bad_res)

        # file modes
        for pattern, want in case.modes.items():
            want = (0o666 & ~case.umask) if want is None else want
            hits = [r for r in after if fnmatch.fnmatch(r, pattern) and after[r][0] == "file"]
            if not hits:
                problems.append(f"no file {pattern} to check the mode of")
            for r in hits:
                if after[r][2] != want:
                    problems.append(f"mode of {r} is {after[r][2]:04o}, expected {want:04o}")

    tb = "Traceback" in stderr
    msg = _message(stderr)
    json_ok = _json_check(argv, stdout, rc)
    if tb:
        problems.insert(0, "traceback")
    if bad_in:
        problems.append("input damaged")
    if bad_res:
        problems.append("result damaged")
    if json_ok.startswith("NO"):
        problems.append("no JSON object")
    if rc == "timeout":
        problems.append(f"timeout after {timeout:.0f} s")
    elif case.interrupt and interrupted:
        if rc != 130:
            problems.append(f"exit {rc} after Ctrl-C, expected 130")
    elif case.expect == "fail" and rc == 0:
        problems.append("exit 0, expected a failure")
    elif case.expect == "ok" and rc != 0:
        problems.append(f"exit {rc}, expected success")
    if rc not in (0, 2, 130, "timeout"):
        problems.append(f"exit status {rc}")
    if rc not in (0, "timeout") and not case.interrupt:
        missing = [c for c in case.culprit if c.lower() not in msg.lower()]
        if missing:
            problems.append("message does not name " + ", ".join(repr(m) for m in missing))
    if case.stderr_has and case.stderr_has not in stderr:
        problems.append(f"stderr does not say {case.stderr_has!r}")
    if case.max_wall is not None and wall > case.max_wall:
        problems.append(f"slow: {wall:.1f} s > {case.max_wall:.0f} s")
    return Outcome(case, rc, wall, stdout, stderr, msg, json_ok, input_ok, result_ok, tb,
                   problems, notes)


# ---------------------------------------------------------------------------------------------
def _md(s: str, limit: int = 200) -> str:
    s = s.replace("\n", " ")
    if len(s) > limit:
        s = s[: limit - 1] + "…"
    return s.replace("|", "\\|")


def _clean(s: str) -> str:
    """Scratch-folder paths made relative, for the report."""
    import re
    return re.sub(r"/tmp/robotau-case-[A-Za-z0-9_]+/?", "./", s)


def _git() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                              text=True, timeout=30).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=30).stdout.strip()
        return f"{head}{' + uncommitted changes' if dirty else ''}"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def write_report(path: Path, outcomes: list[Outcome], summary: dict, total_wall: float) -> None:
    entry = ("`python -m identification.cli`" if ENTRY == "module"
             else "the `robotau` console script")
    L = ["# Reliability: bad inputs and faults against every `robotau` command", "",
         "Written by `python benchmarks/reliability_cases.py` "
         f"(commit {_git()}, Python {platform.python_version()}, {platform.system()}, "
         f"uid {os.getuid()}{' (root: permission cases cannot fail)' if os.getuid() == 0 else ''}; "
         f"run through {entry}; {total_wall:.0f} s in all).", "",
         "Each case runs in a fresh temporary folder holding only the files it names (copies of "
         f"`data/robotau_synthetic_01*` cut to its first {REC_ROWS} samples as `rec.csv` + `rec.json`, "
         "`P.json` = the true parameters, `U.csv` a short voltage table, ...). File names are "
         f"relative to that folder; `identify` runs with `{IDENT}`.", "",
         "Columns: **exit** status; **message**: the first line of the error on stderr (the "
         "`robotau CMD: error: ...` line, after argparse's usage and any progress lines; else the "
         "last line of a traceback; else the first line of stderr); "
         "**JSON**: with `--json`, stdout was exactly one JSON object (`—`: no `--json`); "
         "**input intact**: every file that was there before and is not a result is byte-identical "
         "(sha256); **result intact**: a result that existed is unchanged or replaced by a complete "
         "valid file, no invalid, hidden or `*.tmp` file left; **tb**: stderr holds a traceback; "
         "**verdict**: `ok`, or what is wrong (expected outcome, the culprit not named in the "
         "message, too slow, wrong file mode). Cases that would allocate terabytes run under a "
         "16 GiB address-space limit (`RLIMIT_AS`), so that a missing bound fails instead of "
         "swapping the machine. The machine runs as root, so the permission cases (read-only "
         "folder or file, unreadable file) cannot fail; what happened is recorded.", "",
         "## Summary", "",
         f"- cases: {summary['cases']}",
         f"- tracebacks: {summary['tracebacks']}",
         f"- inputs damaged: {summary['inputs damaged']}",
         f"- results damaged: {summary['results damaged']}",
         f"- other problems (no JSON, exit status, culprit not named, slow, mode): {summary['other']}",
         "", "## Cases", ""]
    for k, title in CLASSES.items():
        rows = [o for o in outcomes if o.case.klass == k]
        if not rows:
            continue
        L += [f"### {k}. {title}", "",
              "| # | case | command | exit | message (stderr) | JSON | input intact | result intact "
              "| tb | s | verdict |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
        for o in rows:
            verdict = "ok" if not o.problems else "**" + "; ".join(o.problems) + "**"
            what = o.case.what + (f" ({o.case.note})" if o.case.note else "")
            if o.case.memlimit:
                what += " [16 GiB RLIMIT_AS]"
            if o.notes:
                what += " — " + "; ".join(o.notes)
            L.append(f"| {o.index} | {_md(what, 300)} | `{_md(o.case.line, 400)}` | {o.rc} | "
                     f"{_md(_clean(o.message))} | {_md(o.json_ok, 80)} | {_md(o.input_ok)} | "
                     f"{_md(_clean(o.result_ok))} | {'yes' if o.traceback else 'no'} | {o.wall:.1f} | "
                     f"{_md(verdict, 300)} |")
        L.append("")
    bad = [o for o in outcomes if o.problems]
    if bad:
        L += ["## Cases with a problem: command and stderr", ""]
        for o in bad:
            err = _clean(o.stderr.strip())
            lines = err.splitlines()
            if len(lines) > 25:
                lines = lines[:5] + ["..."] + lines[-18:]
            detail = [x for x in (o.input_ok, o.result_ok) if x != "yes"] + o.notes
            L += [f"**{o.index}. {o.case.what}** — {'; '.join(o.problems)}", ""]
            if detail:
                L += ["Files: " + _md(_clean("; ".join(detail)), 400), ""]
            L += ["```", "$ " + o.case.line, *lines, "```", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(L) + "\n")


def main(argv: list[str] | None = None) -> int:
    global ENTRY
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "docs" / "reliability.md"))
    ap.add_argument("--only", help="run only the cases whose command, description or class "
                                   "number contains this substring")
    ap.add_argument("--entry", choices=("module", "script"), default="module",
                    help="python -m identification.cli (default) or the robotau console script")
    ap.add_argument("--timeout", type=float, default=TIMEOUT, help="seconds per case")
    args = ap.parse_args(argv)
    ENTRY = args.entry
    os.umask(0o022)
    allc = cases()
    for i, c in enumerate(allc, 1):
        c.index = i
    chosen = [c for c in allc if not args.only or args.only in c.line or args.only in c.what
              or args.only == c.klass or args.only == str(c.index)]
    outcomes = []
    t_all = time.monotonic()
    for c in chosen:
        o = run_case(c, args.timeout)
        o.index = c.index
        outcomes.append(o)
        flag = "ok" if not o.problems else "; ".join(o.problems)
        print(f"[{c.index:3d}] {o.wall:6.1f}s rc={o.rc!s:>4} {c.line[:90]:<90} {flag}", flush=True)
        if o.problems:
            print(f"       {_clean(o.message)[:160]}", flush=True)
    total = time.monotonic() - t_all
    summary = {"cases": len(outcomes),
               "tracebacks": sum(o.traceback for o in outcomes),
               "inputs damaged": sum(o.input_ok != "yes" for o in outcomes),
               "results damaged": sum(o.result_ok != "yes" for o in outcomes),
               "other": sum(bool([p for p in o.problems if p not in
                                  ("traceback", "input damaged", "result damaged")])
                            for o in outcomes)}
    write_report(Path(args.out), outcomes, summary, total)
    print(f"\n{summary['cases']} cases in {total:.0f} s: {summary['tracebacks']} with a traceback, "
          f"{summary['inputs damaged']} damaged an input, {summary['results damaged']} damaged a "
          f"result, {summary['other']} with another problem; report: {args.out}")
    return 1 if (summary["tracebacks"] or summary["inputs damaged"] or summary["results damaged"]) else 0


if __name__ == "__main__":
    sys.exit(main())
