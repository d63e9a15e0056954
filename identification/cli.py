"""The ``robotau`` command line.

Each subcommand lives in ``identification/commands/<topic>.py`` and exposes
``register(subparsers, parent)``; this file only assembles them and turns errors into
one clear line (and, with ``--json``, one JSON object ``{"error": …}``) instead of a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

# topic modules, in the order their subcommands appear in ``robotau --help``
COMMAND_MODULES = (
    "kinematics",   # fk, ik, workspace, trajectory
    "dynamics",     # simulate, poles, figure22
    "control",      # place, tune, track
    "identify",     # record, identify, validate
    "emps",         # emps
    "sweep",        # sweep
    "demo",         # demo
)


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def emit(args, obj: dict, text: str | None = None) -> None:
    """Print the result: exactly one JSON object with ``--json``, else readable text."""
    from identification.io import json_text

    if getattr(args, "json", False):
        print(json_text(obj, indent=None))
    else:
        print(text if text is not None else json_text(obj))


def build_parser() -> argparse.ArgumentParser:
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    parser = argparse.ArgumentParser(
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
    try:
        return int(func(args) or 0)
    except (CLIError, ValueError, FileNotFoundError, RuntimeError) as e:
        msg = str(e) or e.__class__.__name__
        if getattr(args, "json", False):
            print(json.dumps({"error": msg}))
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def main(argv: list[str] | None = None) -> int:
    import jax

    # identification and gradient checks need float64; everything here is SI and double precision
    jax.config.update("jax_enable_x64", True)
    from identification.progress import show_log_messages

    show_log_messages()
    args = build_parser().parse_args(argv)
    return run_guarded(f"robotau {args.command}", args.func, args)


if __name__ == "__main__":
    sys.exit(main())
