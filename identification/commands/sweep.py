"""``robotau sweep``: jit-batched parameter sweeps."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from identification.cli import CLIError, emit
from identification.commands import options as O

MODES = ("pid-track", "pid-step")


def register(subparsers, parent) -> None:
    p = subparsers.add_parser(
        "sweep", parents=[parent],
        help="evaluate a grid (or random draws) of parameter sets in one jit-batched simulation",
        description="Sweep parameters over a grid (--param NAME=LO:HI:N, factorial) or random "
                    "draws (--samples N, --param NAME=LO:HI[:N]). All sets run in one "
                    "jit-compiled, vmapped simulation, chunked, sharded over every JAX device. "
                    "A member that diverges or hits the step limit gets ok=0 and NaN metrics.")
    p.add_argument("--model", default="lagrange", help="model name (default lagrange)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=LO:HI:N",
                   help="swept parameter (repeat for several)")
    p.add_argument("--log", action="store_true", help="log-spaced grid / log-uniform draws")
    p.add_argument("--samples", type=O.count, metavar="N", help="N random draws instead of a grid")
    p.add_argument("--seed", type=O.integer, default=0, help="seed of --samples (default 0)")
    p.add_argument("--params", metavar="F.json", help="base parameters (default thesis_tables)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--input", metavar="F.csv",
                     help="open-loop voltages: columns t, u_b, u_h, u_v (missing = 0 V); "
                          "optional measured theta, r, z give the RMS error per joint")
    src.add_argument("--step", metavar="JOINT=VOLTS",
                     help="open-loop voltage step (gravity held on z); metrics of the link speed")
    src.add_argument("--controller", choices=MODES,
                     help="pid-track: PID tracking of the 16 s out-and-back reference (tracking "
                          "error); pid-step: PID position step --ref JOINT=DELTA (step metrics)")
    p.add_argument("--ref", default="vertical=0.01", metavar="JOINT=DELTA",
                   help="position step for --controller pid-step, rad or m (default vertical=0.01)")
    for g, default in (("kp", "1000,20000,20000"), ("ki", "500,5000,20000"), ("kd", "50,500,500")):
        p.add_argument(f"--{g}", default=default, metavar="B,H,V",
                       help=f"PID gains per joint, V/rad and V/m (default {default})")
    p.add_argument("--t-final", type=O.positive, metavar="S",
                   help="run length (default 16 s for pid-track, 2 s for steps; --input: its t)")
    p.add_argument("--rate", type=O.positive, default=1000.0, help="sample rate of the metrics [Hz]")
    p.add_argument("--max-steps", type=O.count, default=50_000,
                   help="solver step limit per member (a member hitting it is marked)")
    p.add_argument("--chunk", type=O.count, default=64, help="members per compiled batch (memory bound)")
    p.add_argument("--out", required=True, metavar="F.csv", help="output table")
    p.add_argument("--plot", metavar="F.png", help="heat map (two parameters) or metric plot")
    p.add_argument("--metric", help="metric to plot (default the first)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted sweep from F.csv.ckpt.npz (every finished member; "
                        "one process only)")
    p.add_argument("--coordinator", metavar="HOST:PORT",
                   help="multi-host: jax.distributed coordinator (with --num-processes/--process-id)")
    p.add_argument("--num-processes", type=O.count)
    p.add_argument("--process-id", type=O.nonnegative_int)
    p.set_defaults(func=run_sweep)


def _floats3(text: str, what: str) -> tuple[float, float, float]:
    import math

    try:
        v = [float(s) for s in text.split(",")]
    except ValueError:
        raise CLIError(f"--{what} {text!r}: expected three numbers B,H,V") from None
    if not all(math.isfinite(x) for x in v):
        raise CLIError(f"--{what} {text!r}: the gains must be finite")
    if len(v) == 1:
        v = v * 3
    if len(v) != 3:
        raise CLIError(f"--{what} {text!r}: expected three numbers B,H,V")
    return tuple(v)


def _joint_value(text: str, flag: str) -> tuple[str, float]:
    try:
        return O.joint_value(text)
    except ValueError as e:
        raise CLIError(f"{flag}: {e}") from None


def _table(args):
    from identification import sweep as S

    if not args.param:
        raise CLIError("give at least one --param NAME=LO:HI:N")
    try:
        specs = [S.parse_param(t, need_n=args.samples is None) for t in args.param]
        if args.samples is not None:
            return specs, S.random_samples(specs, args.samples, args.log, args.seed)
        return specs, S.grid(specs, args.log)
    except ValueError as e:
        raise CLIError(f"--param: {e}") from None


def _member_fn(args, model):
    from identification import sweep as S

    gains = dict(kp=_floats3(args.kp, "kp"), ki=_floats3(args.ki, "ki"), kd=_floats3(args.kd, "kd"))
    if args.input:
        from identification.io import read_table

        tab = read_table(args.input, ("t",), ("u_b", "u_h", "u_v", "theta", "r", "z"),
                         allow_other=False)
        ts = tab["t"]
        if len(ts) < 2:
            raise CLIError(f"{args.input}: need at least two samples")
        us = np.column_stack([tab.get(c, np.zeros_like(ts)) for c in ("u_b", "u_h", "u_v")])
        meas = None
        if any(c in tab for c in ("theta", "r", "z")):
            meas = np.column_stack([tab.get(c, np.full_like(ts, np.nan)) for c in ("theta", "r", "z")])
        fn = S.input_member(model, ts, us, meas, max_steps=args.max_steps)
        if meas is not None:
            missing = [c for c in ("theta", "r", "z") if c not in tab]
            if missing:
                print(f"robotau sweep: no measured {missing}: their rms_error is NaN", file=sys.stderr)
        return fn, "input"
    t_final = args.t_final if args.t_final is not None else (16.0 if args.controller == "pid-track" else 2.0)
    if t_final <= 0:
        raise CLIError("--t-final must be positive")
    try:
        n = max(2, O.check_samples(round(t_final * args.rate) + 1,
                                   f"--t-final {t_final:g} s × --rate {args.rate:g} Hz"))
    except ValueError as e:
        raise CLIError(str(e)) from None
    ts = np.linspace(0.0, t_final, n)
    if args.step:
        j, volts = _joint_value(args.step, "--step")
        return S.voltage_step_member(model, ts, j, volts, max_steps=args.max_steps), "step"
    if args.controller == "pid-track":
        return S.tracking_member(model, ts, max_steps=args.max_steps, **gains), "track"
    j, delta = _joint_value(args.ref, "--ref")
    return S.pid_step_member(model, ts, j, delta, max_steps=args.max_steps, **gains), "pid-step"


def _fingerprint(args, base, values) -> str:
    """What a sweep's checkpoint must have been made from: the members (base parameters and
    table), what each simulates and scores, and the voltages of --input."""
    import hashlib
    import json

    h = hashlib.sha256()
    h.update(json.dumps({k: float(v) for k, v in base.to_dict().items()}, sort_keys=True).encode())
    for k in sorted(values):
        h.update(k.encode() + np.ascontiguousarray(values[k], dtype=np.float64).tobytes())
    keys = ("model", "input", "step", "controller", "ref", "kp", "ki", "kd", "t_final", "rate",
            "max_steps", "chunk")
    h.update(json.dumps({k: getattr(args, k) for k in keys}, sort_keys=True, default=str).encode())
    if args.input:
        h.update(Path(args.input).read_bytes())
    return h.hexdigest()[:16]


def run_sweep(args) -> int:
    import contextlib

    if args.coordinator and (args.num_processes is None or args.process_id is None):
        raise CLIError("--coordinator needs --num-processes and --process-id")
    if args.coordinator and args.resume:
        raise CLIError("--resume with --coordinator: a sweep over several processes keeps no checkpoint")
    # the collectives' C++ library prints on the process's stdout: keep stdout for our JSON
    with _StdoutToStderr() if args.coordinator else contextlib.nullcontext():
        obj, text = _sweep(args)
    emit(args, obj, text)
    return 0


class _StdoutToStderr:
    """File descriptor 1 sent to 2 inside the block (output of C++ libraries included)."""

    def __enter__(self):
        sys.stdout.flush()
        self._saved = os.dup(1)
        os.dup2(2, 1)
        return self

    def __exit__(self, *exc):
        sys.stdout.flush()
        os.dup2(self._saved, 1)
        os.close(self._saved)
        return False


def _sweep(args) -> tuple[dict, str]:
    """The sweep itself: its JSON object and its text."""
    import jax

    if args.coordinator:
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)

    from identification import sweep as S
    from identification.io import check_outputs, write_table
    from robotau_jax.models import get_model
    from robotau_jax.params import load_params, preset, validate

    if args.chunk < 1:
        raise CLIError("--chunk must be at least 1")
    model = get_model(args.model)
    base = load_params(args.params) if args.params else preset()
    specs, values = _table(args)
    batched = validate(S.stack_params(base, values), "sweep")    # every member physical
    fn, kind = _member_fn(args, model)
    total = S.batch_size(values)
    if args.metric:                     # known before the work: the member's outputs
        names = [k for k in jax.eval_shape(fn, S.member(batched, 0)) if k not in ("ok", "num_steps")]
        if args.metric not in names:
            raise CLIError(f"--metric {args.metric!r}: not a metric of this sweep; one of {names}")
    main = jax.process_index() == 0
    progress = None if (args.no_progress or not main) else S.progress_bar("robotau sweep")
    ck = Path(str(args.out) + ".ckpt.npz")
    check_outputs([ck], [args.input, args.params])
    res = S.evaluate(fn, batched, chunk_size=args.chunk, progress=progress, checkpoint=ck,
                     resume=args.resume, fingerprint=_fingerprint(args, base, values))

    columns = {"index": np.arange(total)}
    columns.update({k: np.asarray(v) for k, v in values.items()})
    metric_names = [k for k in res if k not in ("ok", "num_steps")]
    columns.update({k: res[k] for k in metric_names})
    columns["ok"] = res["ok"]
    columns["num_steps"] = res["num_steps"]
    n_bad = int(total - np.sum(res["ok"]))
    out = {"out": args.out, "members": total, "failed": n_bad, "devices": jax.device_count(),
           "metrics": metric_names, "kind": kind}
    if main:
        protect = [args.input] if args.input else []
        write_table(args.out, columns, protect=protect)
        ck.unlink(missing_ok=True)          # the table on disk is the finished sweep
        if args.plot:
            metric = args.metric or metric_names[0]
            if metric not in res:
                raise CLIError(f"--metric {metric!r}: not a metric of this sweep; one of {metric_names}")
            from identification.plots import plot_sweep

            plot_sweep(args.plot, specs, values, res, metric, grid=args.samples is None, log=args.log)
            out["plot"] = args.plot
        good = res["ok"].astype(bool)
        summary = {k: (float(np.nanmin(res[k][good])), float(np.nanmax(res[k][good])))
                   for k in metric_names if good.any()}
        out["range"] = summary
        lines = [f"sweep of {total} parameter sets on {jax.device_count()} device(s) -> {args.out}",
                 f"failed members (ok=0): {n_bad}"]
        lines += [f"  {k:>20s}: {lo:.4g} .. {hi:.4g}" for k, (lo, hi) in summary.items()]
        return out, "\n".join(lines)
    return ({"process_id": jax.process_index(), "members": total, "out": None},
            f"process {jax.process_index()}: computed its shards; process 0 writes {args.out}")


__all__ = ["register"]
del argparse
