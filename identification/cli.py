"""The ``robotau`` command line.

Each subcommand lives in ``identification/commands/<topic>.py`` and exposes
``register(subparsers, parent)``; this file only assembles them and turns errors into
one clear line (and, with ``--json``, one JSON object ``{"error": …}``) instead of a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import sys
from pathlib import Path

# topic modules, in the order their subcommands appear in ``robotau --help``
COMMAND_MODULES = (
    "kinematics",   # fk, ik, workspace, trajectory
    "dynamics",     # simulate, poles, figure22
    "control",      # place, tune, track
    "identify",     # record, identify, validate
    "experiment",   # design
    "emps",         # emps
    "sweep",        # sweep
    "demo",         # demo
)


class CLIError(ValueError):
    """A user-facing error: printed as one line, exit status 2."""


class _UsageError(Exception):
    """argparse's complaint about the command line, raised instead of exiting."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser that raises on a usage error (so that ``--json`` still gets its one
    JSON object) instead of printing and exiting."""

    def error(self, message):
        raise _UsageError(message, self.format_usage().strip())


# Options that name files: every output must differ from every other output and every input
# (checked for every command before it starts, :func:`identification.io.check_outputs`).
OUTPUT_OPTIONS = ("out",)
FIGURE_OPTIONS = ("plot",)
INPUT_OPTIONS = ("recording", "input", "params", "init", "gains", "excitation", "given")
FIGURE_COMMANDS = ("figure22", "workspace")          # whose --out is a figure
DIRECTORY_OPTIONS = ("plot_dir",)                    # folders of figures


def _check_files(args) -> None:
    from pathlib import Path

    from identification.io import check_outputs

    def given(names):
        vals = [getattr(args, n, None) for n in names]
        # an option given several times (identify's recordings) is each of its values
        return [x for v in vals for x in (v if isinstance(v, list) else [v]) if x not in (None, "")]

    inputs = given(INPUT_OPTIONS)
    # a recording's sidecar (same stem, .json) is an input too
    inputs += [Path(q).with_suffix(".json") for q in given(("recording", "excitation", "given")) if Path(q).name]
    outputs = given(OUTPUT_OPTIONS) if args.command != "demo" else []    # demo: a folder
    figures = given(FIGURE_OPTIONS) if args.command != "emps" else []     # emps: a folder
    if args.command in FIGURE_COMMANDS:
        figures, outputs = figures + outputs, []
    if args.command in ("record", "design"):          # REC.csv and its sidecar REC.json
        outputs += [Path(q).with_suffix(".json") for q in outputs]
    check_outputs(outputs, inputs, figures=figures)
    for d in given(DIRECTORY_OPTIONS) + (given(("plot",)) if args.command == "emps" else []):
        if Path(d).exists() and not Path(d).is_dir():
            raise CLIError(f"{d}: is a file; give a folder for the figures")


def emit(args, obj: dict, text: str | None = None) -> None:
    """Print the result: exactly one JSON object with ``--json``, else readable text."""
    from identification.io import json_text

    if getattr(args, "json", False):
        print(json_text(obj, indent=None))
    else:
        print(text if text is not None else json_text(obj))


def build_parser() -> argparse.ArgumentParser:
    parent = _Parser(add_help=False)
    parent.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    parser = _Parser(
        prog="robotau",
        description="Differentiable simulation and identification of the ROBOTAU cylindrical arm.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"identification.commands.{name}").register(sub, parent)
    return parser


def run_guarded(prog: str, func, args) -> int:
    """``func(args)`` with every user-facing error as one line on stderr (and, with ``--json``,
    one JSON object ``{"error": …}`` on stdout), exit status 2; Ctrl-C is status 130."""
    as_json = getattr(args, "json", False)
    try:
        return int(func(args) or 0)
    except MemoryError:
        _error(prog, "the request needs more memory than this machine has; ask for fewer samples, "
                     "members or a shorter run", as_json)
        return 2
    except (CLIError, ValueError, RuntimeError, OSError) as e:
        if isinstance(e, OSError) and e.filename is not None:
            msg = f"{e.filename}: {e.strerror or e}"
        else:
            msg = str(e) or e.__class__.__name__
        _error(prog, msg, as_json)
        return 2
    except KeyboardInterrupt:
        _error(prog, "interrupted", as_json, label="")
        return 130


def _error(prog: str, msg: str, as_json: bool, label: str = "error: ") -> None:
    # the library's messages name their function ("design: …") for callers from Python; on the
    # command line the program's name says it already
    cmd = prog.split()[-1] + ": "
    if msg.startswith(cmd):
        msg = msg[len(cmd):]
    if as_json:
        print(json.dumps({"error": msg}), flush=True)
    print(f"{prog}: {label}{msg}", file=sys.stderr, flush=True)


CACHE_ENV = "ROBOTAU_CACHE_DIR"


def compilation_cache() -> Path | None:
    """Keep compiled XLA programs between runs (JAX's persistent compilation cache), so that a
    second ``identify``, ``validate`` or ``design`` of the same recording skips most of its
    compilation. The folder is ``$ROBOTAU_CACHE_DIR``, by default
    ``$XDG_CACHE_HOME/robotau_jax`` (``~/.cache/robotau_jax``); ``ROBOTAU_CACHE_DIR=off``
    turns it off. A folder that cannot be created means no cache, not an error."""
    import jax

    d = os.environ.get(CACHE_ENV)
    if d is not None and d.strip().lower() in ("", "0", "off", "no", "none", "false"):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    path = Path(d) if d else Path(base) / "robotau_jax"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


def main(argv: list[str] | None = None) -> int:
    import jax

    # identification and gradient checks need float64; everything here is SI and double precision
    jax.config.update("jax_enable_x64", True)
    compilation_cache()
    from identification.progress import show_log_messages

    show_log_messages()
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
    except _UsageError as e:
        message, usage = e.args
        if any(a == "--json" or a.startswith("--json=") for a in argv):
            print(json.dumps({"error": message}), flush=True)
        print(f"{usage}\nrobotau: error: {message}", file=sys.stderr, flush=True)
        return 2

    def checked(a):
        _check_files(a)
        return a.func(a)

    return run_guarded(f"robotau {args.command}", checked, args)


def console() -> None:
    """The ``robotau`` program: :func:`main` with Ctrl-C stopping long work at its next step
    (:func:`identification.progress.catch_interrupts`), and ignored once the command has
    returned, its results written: while the interpreter shuts down Python would only print it
    as an ignored exception, with a traceback."""
    from identification.progress import catch_interrupts

    catch_interrupts()
    try:
        rc = main()
    except KeyboardInterrupt:            # before a command started (importing JAX)
        print("robotau: interrupted", file=sys.stderr, flush=True)
        rc = 130
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(rc)


if __name__ == "__main__":
    # ``python -m identification.cli``: run the package's own module, whose classes the
    # commands import (this file runs as a second module, ``__main__``)
    from identification.cli import console as _console

    _console()
