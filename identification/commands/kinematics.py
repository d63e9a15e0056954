"""``robotau fk | ik | workspace | trajectory``: kinematics and reference trajectories.

Units are SI throughout (rad, m, s). Limits and the offset D come from ``--params FILE``
(``robotau_jax.load_params``) or the default preset; ``--offset`` overrides D alone.
"""

from __future__ import annotations

import math

import numpy as np

from identification.cli import CLIError, emit
from identification.commands import options as O


def _params(args):
    from robotau_jax import load_params, preset

    p = load_params(args.params) if getattr(args, "params", None) else preset()
    if getattr(args, "offset", None) is not None:
        if not (math.isfinite(args.offset) and args.offset >= 0):
            raise CLIError(f"--offset must be a finite distance >= 0 m, got {args.offset}")
        p = p.replace(D=float(args.offset))
    return p


def _theta_centre(p) -> float:
    # θ is reported in the 2π window centred on the joint range, so that every pose the base
    # can take is reported inside [theta_min, theta_max] (the principal value would give −π
    # for θ = π).
    return 0.5 * (float(p.theta_min) + float(p.theta_max))


def _add_common(sp, *, params: bool = True) -> None:
    sp.add_argument("--offset", type=O.nonnegative, metavar="D",
                    help="offset D of the vertical positioner [m] (default: from the parameters, 0.135)")
    if params:
        sp.add_argument("--params", metavar="FILE",
                        help="parameter JSON (robotau_jax.load_params) for D and the joint limits")


def _fk(args) -> int:
    from robotau_jax.kinematics import fk

    p = _params(args)
    x, y, z = (float(v) for v in fk(np.array([args.theta, args.r, args.z]), float(p.D)))
    emit(args, {"x": x, "y": y, "z": z},
         f"x = {x:.6f} m, y = {y:.6f} m, z = {z:.6f} m")
    return 0


def _ik(args) -> int:
    from robotau_jax.kinematics import ik, reachable, within_limits

    p = _params(args)
    pt = np.array([args.x, args.y, args.z], dtype=float)
    if not np.all(np.isfinite(pt)):
        raise CLIError(f"the point must be finite, got {pt.tolist()}")
    ok = bool(reachable(pt, float(p.D)))
    if not ok:
        rho = math.hypot(args.x, args.y)
        emit(args, {"theta": None, "r": None, "z": None, "theta_deg": None,
                    "reachable": False, "within_limits": False, "branch": args.branch},
             f"unreachable: rho = {rho:.6g} m from the base axis is below D = {float(p.D):g} m")
        return 0
    q = ik(pt, float(p.D), args.branch, _theta_centre(p))
    inside = bool(within_limits(q, p))
    th, r, z = (float(v) for v in q)
    emit(args, {"theta": th, "r": r, "z": z, "theta_deg": math.degrees(th),
                "reachable": True, "within_limits": inside, "branch": args.branch},
         f"theta = {th:.6f} rad ({math.degrees(th):.4f} deg), r = {r:.6f} m, z = {z:.6f} m; "
         f"{'within' if inside else 'OUTSIDE'} the joint limits")
    return 0


def _workspace(args) -> int:
    from identification.plots import plot_workspace
    from robotau_jax.kinematics import workspace_grid

    p = _params(args)
    _check_outputs(args, [args.out])
    ws = workspace_grid(p)
    plot_workspace(ws, args.out)
    pts = np.asarray(ws.p)
    summary = {"out": str(args.out), "points": int(pts.shape[0]),
               "x_range": [float(pts[:, 0].min()), float(pts[:, 0].max())],
               "y_range": [float(pts[:, 1].min()), float(pts[:, 1].max())],
               "z_range": [float(pts[:, 2].min()), float(pts[:, 2].max())]}
    emit(args, summary, f"wrote {args.out} ({summary['points']} grid points)")
    return 0


def _check_outputs(args, outs) -> None:
    """Refuse to write over an input, or twice to one file."""
    from identification.io import check_outputs

    check_outputs(outs, [getattr(args, "params", None)])


def build_trajectory(kind: str, start, end, duration: float, D: float, *, theta_ref: float,
                     centre=(0.0, 0.0), param: str = "x", blend=None, speed=None):
    """The reference of ``robotau trajectory`` (also used by ``robotau demo``)."""
    from robotau_jax.trajectory import THESIS_ARC, THESIS_LINE, arc_trajectory, line_trajectory

    default = THESIS_LINE if kind == "line" else THESIS_ARC
    start = default[0] if start is None else start
    end = default[1] if end is None else end
    try:
        if kind == "line":
            return line_trajectory(start, end, duration, D, tb=blend, v=speed, theta_ref=theta_ref)
        return arc_trajectory(start, end, duration, D, centre=centre, parametrization=param,
                              tb=blend, v=speed, theta_ref=theta_ref)
    except ValueError as e:
        if "LSPB" in str(e):       # the timing: name the options that set it
            raise CLIError(f"--duration/--blend/--speed: {e}") from None
        raise


def sample_times(duration: float, dt: float) -> np.ndarray:
    if not (math.isfinite(dt) and dt > 0):
        raise CLIError(f"--dt must be > 0 s, got {dt}")
    if dt > duration:
        raise CLIError(f"--dt {dt} s is longer than the duration {duration} s")
    n = O.check_samples(math.ceil(duration / dt - 1e-9) + 1, f"--duration {duration:g} s / --dt {dt:g} s")
    return np.linspace(0.0, duration, n)


def summarize(samples, params, **extra) -> dict:
    """JSON summary of a sampled trajectory."""
    qd, qdd = np.abs(np.asarray(samples.qd)), np.abs(np.asarray(samples.qdd))
    names = ("theta", "r", "z")
    t = np.asarray(samples.t)
    return {
        **extra,
        "samples": int(t.size),
        "duration": float(t[-1] - t[0]),
        "max_joint_speed": {n: float(v) for n, v in zip(names, qd.max(axis=0))},
        "max_joint_acceleration": {n: float(v) for n, v in zip(names, qdd.max(axis=0))},
        "max_cartesian_speed": float(np.linalg.norm(np.asarray(samples.pd), axis=1).max()),
        "reachable": samples.reachable(),
        "within_limits": samples.within_limits(params),
    }


def _trajectory(args) -> int:
    from identification.io import write_trajectory_csv as write_csv
    from identification.plots import plot_trajectory

    p = _params(args)
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise CLIError(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.kind == "line" and (args.centre is not None or args.param is not None):
        raise CLIError("--centre and --param apply to 'trajectory arc' only")
    _check_outputs(args, [args.out, args.plot])
    ts = sample_times(args.duration, args.dt)
    traj = build_trajectory(
        args.kind, args.start, args.end, args.duration, float(p.D), theta_ref=_theta_centre(p),
        centre=(0.0, 0.0) if args.centre is None else args.centre,
        param=args.param or "x", blend=args.blend, speed=args.speed)
    samples = traj.sample(ts)
    write_csv(samples, args.out)
    if args.plot:
        plot_trajectory(samples, args.plot, title=f"ROBOTAU {args.kind} trajectory")
    pos = np.asarray(samples.p)
    summary = summarize(samples, p, kind=args.kind, start=pos[0].tolist(), end=pos[-1].tolist(),
                        out=str(args.out), plot=args.plot)
    text = (f"wrote {args.out} ({summary['samples']} samples over {summary['duration']:g} s)"
            + (f" and {args.plot}" if args.plot else "")
            + f"; max |dtheta| = {summary['max_joint_speed']['theta']:.4g} rad/s, "
              f"max |dr| = {summary['max_joint_speed']['r']:.4g} m/s, "
              f"max |dz| = {summary['max_joint_speed']['z']:.4g} m/s; "
              f"{'within' if summary['within_limits'] else 'OUTSIDE'} the joint limits")
    emit(args, summary, text)
    return 0


def register(subparsers, parent) -> None:
    sp = subparsers.add_parser(
        "fk", parents=[parent], help="forward kinematics: joints (θ r z) → position (x y z)",
        description="Position of the end effector (eqs. 7-8): x = r cosθ − D sinθ, "
                    "y = D cosθ + r sinθ, z = z. Inputs in rad and m, output in m.")
    sp.add_argument("theta", type=O.finite, help="base angle θ [rad]")
    sp.add_argument("r", type=O.finite, help="radial stroke r [m]")
    sp.add_argument("z", type=O.finite, help="height z [m]")
    _add_common(sp, params=False)
    sp.set_defaults(func=_fk)

    sp = subparsers.add_parser(
        "ik", parents=[parent], help="inverse kinematics: position (x y z) → joints (θ r z)",
        description="Closed-form inverse kinematics (eqs. 19-25): θ = atan2(y, x) − asin(D/ρ), "
                    "r = √(ρ² − D²), z = z for the r > 0 branch. θ is reported in the 2π window "
                    "centred on the joint range. An unreachable point (ρ < D) is not an error: "
                    "reachable is false and the joint values are null.")
    sp.add_argument("x", type=O.finite, help="x [m]")
    sp.add_argument("y", type=O.finite, help="y [m]")
    sp.add_argument("z", type=O.finite, help="z [m]")
    sp.add_argument("--branch", type=int, choices=(1, -1), default=1,
                    help="+1: r > 0 (default); -1: the r < 0 pose")
    _add_common(sp)
    sp.set_defaults(func=_ik)

    sp = subparsers.add_parser(
        "workspace", parents=[parent], help="plot the workspace (Apêndice C, Figura 7)",
        description="Sample the joint-limit box on the Apêndice C grid (θ step π/22, r and z "
                    "steps 20 mm) and plot the cylindrical volume in three views and in 3D.")
    sp.add_argument("--out", required=True, metavar="FILE.png", help="figure to write")
    _add_common(sp)
    sp.set_defaults(func=_workspace)

    sp = subparsers.add_parser(
        "trajectory", parents=[parent],
        help="Cartesian line or arc with LSPB timing, mapped to the joints (Apêndices E, F)",
        description="Sample a Cartesian line or arc timed by linear segments with parabolic "
                    "blends (eqs. 26-40) and its joint image through the inverse kinematics. "
                    "Without --start/--end: the thesis's line (Apêndice E) or arc (Apêndice F), "
                    "16 s. Writes a CSV with t, x, y, z, theta, r, z_joint, the same with a d "
                    "prefix (velocities) and a dd prefix (accelerations), SI units.")
    sp.add_argument("kind", choices=("line", "arc"))
    sp.add_argument("--start", type=O.finite, nargs=3, metavar=("X", "Y", "Z"),
                    help="start point [m] (default: the thesis's)")
    sp.add_argument("--end", type=O.finite, nargs=3, metavar=("X", "Y", "Z"),
                    help="end point [m] (default: the thesis's)")
    sp.add_argument("--duration", type=O.positive, default=16.0, metavar="T",
                    help="duration tf [s] (default 16)")
    sp.add_argument("--dt", type=O.positive, default=0.01, help="sample spacing [s] (default 0.01)")
    blend = sp.add_mutually_exclusive_group()
    blend.add_argument("--blend", type=O.positive, metavar="TB",
                       help="blend time tb [s], 0 < tb <= T/2 (default T/4, eq. 27)")
    blend.add_argument("--speed", type=O.positive, metavar="V",
                       help="cruise speed along the path [m/s] (the x speed with --param x); "
                            "needs constraint (26): length/V < T <= 2·length/V")
    sp.add_argument("--centre", type=O.finite, nargs=2, metavar=("CX", "CY"),
                    help="arc: the vertical axis the arc turns about [m] (default 0 0, the base)")
    sp.add_argument("--param", choices=("x", "angle"),
                    help="arc: 'x' = LSPB in x, y from the circle, as Apêndice F (default); "
                         "'angle' = LSPB in the polar angle")
    sp.add_argument("--out", required=True, metavar="FILE.csv", help="CSV to write")
    sp.add_argument("--plot", metavar="FILE.png", help="also plot it (Figuras 9-16)")
    _add_common(sp)
    sp.set_defaults(func=_trajectory)


__all__ = ["build_trajectory", "register", "sample_times", "summarize"]
