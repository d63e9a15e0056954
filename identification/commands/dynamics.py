"""``robotau simulate``, ``robotau poles`` and ``robotau figure22``."""

from __future__ import annotations

import sys

from identification.cli import CLIError, emit
from identification.commands import options as O

LINK_COLS = ("theta", "r", "z")
MOTOR_COLS = ("theta_mb", "theta_mh", "theta_mv")
INPUT_COLS = ("u_b", "u_h", "u_v")


def register(sub, parent):
    s = sub.add_parser("simulate", parents=[parent], help="integrate the model for a voltage input")
    _model_args(s)
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--input", metavar="F.csv", help="voltages: CSV with columns t, u_b, u_h, u_v [V]")
    src.add_argument("--step", metavar="JOINT=VOLTS", help="a voltage step, e.g. vertical=10")
    s.add_argument("--hold", choices=("zoh", "linear"), default="zoh",
                   help="how sampled voltages are held between samples (default zoh, as a DAC)")
    s.add_argument("--duration", type=O.positive, help="seconds (default: the input file's span; 1 s for --step)")
    s.add_argument("--rate", type=O.positive, default=1000.0, help="output sample rate [Hz] (default 1000)")
    s.add_argument("--start", metavar="THETA,R,Z", default="1.5707963267948966,0.5,0.5",
                   help="initial link positions [rad, m, m], at rest, belts unstretched")
    s.add_argument("--out", required=True, metavar="F.csv")
    s.add_argument("--plot", metavar="F.png")
    s.set_defaults(func=run_simulate)

    s = sub.add_parser("poles", parents=[parent], help="poles of the linearized model")
    _model_args(s, default_model="lagrange")
    s.add_argument("--joint", choices=("base", "horizontal", "vertical"),
                   help="only that joint's drive block (default: all states)")
    s.add_argument("--reduced", action="store_true",
                   help="the thesis's reduced vertical model (eqs. 88-95, Tabela 8)")
    s.add_argument("--at", metavar="theta=..,r=..,z=..", default="",
                   help="operating point (default theta=pi/2, r=0.5, z=0.5), at rest")
    s.set_defaults(func=run_poles)

    s = sub.add_parser("figure22", parents=[parent],
                       help="the thesis's open-loop vertical response (Figura 22)")
    s.add_argument("--out", required=True, metavar="F.png")
    s.add_argument("--duration", type=O.positive, default=2.0)
    s.set_defaults(func=run_figure22)


def _model_args(s, default_model="lagrange"):
    s.add_argument("--model", choices=("lagrange", "thesis"), default=default_model)
    s.add_argument("--preset", default="thesis_tables", help="thesis_tables | thesis_appendix_g")
    s.add_argument("--params", metavar="F.json", help="{name: value} overriding the preset")
    s.add_argument("--inductance", action="store_true", help="lagrange: armature inductance La (21 states)")
    s.add_argument("--coulomb", action="store_true", help="lagrange: smooth Coulomb friction Fcj on the links")
    s.add_argument("--voltage-limit", action="store_true", help="clip voltages to ±Umaxj")


def load_model_and_params(args):
    from robotau_jax.models import get_model
    from robotau_jax.params import load_params, preset

    p = load_params(args.params, args.preset) if args.params else preset(args.preset)
    opts = {"voltage_limit": args.voltage_limit}
    if args.model == "lagrange":
        opts.update(inductance=args.inductance, coulomb=args.coulomb)
    elif args.inductance or args.coulomb:
        raise CLIError("--inductance and --coulomb exist only for --model lagrange")
    return get_model(args.model, **opts), p


def _parse_floats(text, n, what):
    import math

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise CLIError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise CLIError(f"{what}: expected {n} finite comma-separated numbers, got {text!r}")
    return vals


def run_simulate(args):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from identification.io import read_table, write_table
    from robotau_jax.models import initial_state
    from robotau_jax.layout import LINK, MOTOR, N_Q
    from robotau_jax.inputs import SampledInput, step_input
    from robotau_jax.simulate import run_checked, simulate

    model, p = load_model_and_params(args)
    if args.input:
        tab = read_table(args.input, required=("t",) + INPUT_COLS)
        t_in = tab["t"]
        inp = SampledInput(jnp.asarray(t_in - t_in[0]), jnp.asarray(np.column_stack([tab[c] for c in INPUT_COLS])),
                           hold=args.hold)
        duration = args.duration if args.duration is not None else float(t_in[-1] - t_in[0])
        protect = [args.input]
    else:
        try:
            joint, volts = O.joint_value(args.step)
        except ValueError as e:
            raise CLIError(f"--step: {e}") from None
        inp = step_input(joint, volts)
        duration = args.duration if args.duration is not None else 1.0
        protect = []
    if not duration > 0:
        raise CLIError(f"--duration must be > 0, got {duration}")
    if args.params:
        protect.append(args.params)
    n = O.check_samples(round(duration * args.rate) + 1,
                        f"--duration {duration:g} s × --rate {args.rate:g} Hz")
    ts = jnp.linspace(0.0, duration, n)
    start = _parse_floats(args.start, 3, "--start")
    y0 = initial_state(model, p, start)
    print(f"robotau simulate: {args.model} model, {duration:g} s, {n} samples ...", file=sys.stderr)
    tr = run_checked(jax.jit(lambda p, y0: simulate(model, p, y0, ts, input=inp)), p, y0)

    ys = np.asarray(tr.ys)
    cols = {"t": np.asarray(ts)}
    for k, c in enumerate(INPUT_COLS):
        cols[c] = np.asarray(tr.us[:, k])
    for idx, c in zip(LINK + MOTOR, LINK_COLS + MOTOR_COLS):
        cols[c] = ys[:, idx]
    for idx, c in zip(LINK + MOTOR, LINK_COLS + MOTOR_COLS):
        cols["d" + c] = ys[:, N_Q + idx]
    write_table(args.out, cols, protect=protect)
    if args.plot:
        from identification.plots import plot_simulation

        plot_simulation(args.plot, cols, f"{args.model} model")
    summary = {"out": args.out, "samples": n, "duration_s": duration, "model": args.model,
               "solver_steps": int(tr.num_steps),
               "final": {c: float(cols[c][-1]) for c in LINK_COLS + MOTOR_COLS}}
    emit(args, summary, f"wrote {args.out} ({n} samples, {int(tr.num_steps)} solver steps)")
    return 0


def _operating_point(text):
    import math

    from robotau_jax.layout import OPERATING_POINT

    at = dict(zip(("theta", "r", "z"), OPERATING_POINT))
    for item in filter(None, text.split(",")):
        k, _, v = item.partition("=")
        if k.strip() not in at:
            raise CLIError(f"--at: unknown coordinate {k!r}; use theta, r, z")
        try:
            at[k.strip()] = float(v)
        except ValueError:
            raise CLIError(f"--at: {item!r} is not NAME=NUMBER") from None
        if not math.isfinite(at[k.strip()]):
            raise CLIError(f"--at: {item!r}: the value must be finite")
    return at


def run_poles(args):
    from robotau_jax.linearize import joint_block, linearize, poles
    from robotau_jax.models import initial_state, thesis_reduced_vertical

    model, p = load_model_and_params(args)
    at = _operating_point(args.at)
    if args.reduced:
        if args.joint not in (None, "vertical"):
            raise CLIError("--reduced exists only for the vertical joint (eqs. 88-95)")
        A, _ = thesis_reduced_vertical(p)
        what = "thesis reduced vertical model (eqs. 88-95)"
    else:
        A, B = linearize(model, p, initial_state(model, p, (at["theta"], at["r"], at["z"])))
        if args.joint:
            A, _ = joint_block(A, B, args.joint)
        what = f"{args.model} model, {args.joint or 'all joints'}, at {at}"
    ev = poles(A)
    obj = {"poles": [[float(e.real), float(e.imag)] for e in ev], "model": what}
    lines = [what] + [f"  {e.real:+.6g} {e.imag:+.6g}i" for e in ev]
    emit(args, obj, "\n".join(lines))
    return 0


def run_figure22(args):
    """Figura 22: the vertical link in open loop, as the thesis computed it
    (:func:`identification.thesis.figure22`)."""
    from identification.plots import plot_figure22
    from identification.thesis import figure22

    f = figure22(args.duration)
    plot_figure22(f, args.out)
    growth = f["reduced_growth_rate_per_s"]
    obj = {"out": args.out, "motor_drift_rad_per_s": f["motor_drift_rad_per_s"],
           "z_final_m": f["z_final_m"], "reduced_growth_rate_per_s": growth}
    emit(args, obj, f"wrote {args.out}; reduced model grows at {growth:.1f} 1/s (Tabela 8: +41.8)")
    return 0
