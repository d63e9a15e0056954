"""``robotau place | tune | track``: the thesis's pole placement, gradient-descent tuning of
PID / state feedback / CTC through the simulation, and tracking of the thesis's trajectories."""

from __future__ import annotations

from pathlib import Path

from identification.commands import options as O


def register(subparsers, parent) -> None:
    sp = subparsers.add_parser(
        "place", parents=[parent],
        help="pole placement on the thesis's reduced vertical model (eqs. 93-98)")
    sp.add_argument("--joint", default="vertical", choices=["vertical"],
                    help="only the vertical link has a reduced model in the thesis")
    sp.add_argument("--poles", type=O.finite, nargs="+", default=[-3.1, -6.0, -31.0])
    sp.add_argument("--preset", default="thesis_appendix_g",
                    help="parameter preset (default: the Apêndice G numbers the thesis used)")
    sp.add_argument("--plot-dir", default=None,
                    help="write Figuras 24 and 26 (closed-loop step, without and with K2 = 100)")
    sp.set_defaults(func=cmd_place)

    st = subparsers.add_parser(
        "tune", parents=[parent],
        help="tune a controller by gradient descent (optax) through the diffrax simulation")
    st.add_argument("--joint", default="vertical", choices=["vertical", "horizontal", "base", "all"])
    st.add_argument("--controller", default="pid", choices=["pid", "state", "fsf", "ctc"],
                    help="pid; state: the thesis's reduced-state feedback (θ1, θ̇1, θ2); fsf: "
                         "full-state feedback per drive (θ1, θ2, link and rates, link measured), "
                         "LQI-initialised; ctc: computed torque")
    st.add_argument("--model", default="lagrange", choices=["lagrange", "thesis"])
    st.add_argument("--preset", default="thesis_tables")
    st.add_argument("--robust", type=O.nonnegative_int, default=0, metavar="N",
                    help="tune over N plants drawn with ±--spread on every stiffness, damping, inertia")
    st.add_argument("--spread", type=O.positive, default=0.3)
    st.add_argument("--steps", type=O.count, default=40, help="Adam iterations")
    st.add_argument("--lr", type=O.positive, default=0.05, help="Adam learning rate (log-gains)")
    st.add_argument("--clip", type=O.positive, default=None,
                    help="clip the gradient's global norm before Adam (optax.clip_by_global_norm)")
    st.add_argument("--loss", default="ise", choices=["ise", "itae"])
    st.add_argument("--step", type=O.finite, nargs=3, default=None, metavar=("DTHETA", "DR", "DZ"),
                    help="step sizes [rad, m, m] (default 0.02 rad, 1 mm, 1 mm)")
    st.add_argument("--seed", type=O.integer, default=0)
    st.add_argument("--out", default=None,
                    help="write the result JSON (gains included) here; the tuning's state is saved "
                         "to OUT.ckpt.npz after every iteration while it runs")
    st.add_argument("--resume", action="store_true",
                    help="continue an interrupted tuning from OUT.ckpt.npz (needs --out)")
    st.set_defaults(func=cmd_tune)

    tr = subparsers.add_parser(
        "track", parents=[parent],
        help="track the thesis's line (Apêndice E) or arc (Apêndice F) with a controller, lagrange model")
    tr.add_argument("--path", default="line", choices=["line", "arc"])
    tr.add_argument("--controller", default="pid", choices=["pid", "state", "fsf", "ctc"])
    tr.add_argument("--gains", default=None,
                    help="JSON from `robotau tune --out` (its 'gains'); default: the classical design")
    tr.add_argument("--plot", default=None, help="write a PNG of joint and Cartesian tracking")
    tr.set_defaults(func=cmd_track)


# ---------------------------------------------------------------------------------------------
def cmd_place(args):
    import numpy as np

    from identification.cli import emit, CLIError
    from robotau_jax.design import thesis_state_gains
    from robotau_jax.params import preset

    if len(args.poles) != 3:
        raise CLIError("--poles: the reduced model has 3 states; give exactly 3 poles")
    p = preset(args.preset)
    try:
        K, cl = thesis_state_gains(p, args.poles)
    except ValueError as e:
        raise CLIError(f"pole placement failed: {e}") from None
    cl = cl[np.lexsort((cl.imag, cl.real))]
    out = {"K": K.tolist(), "closed_loop_poles": [[float(z.real), float(z.imag)] for z in cl],
           "rows": ["Uv", "g"], "columns": ["theta1v", "dtheta1v", "theta2v"], "preset": args.preset}
    if args.plot_dir:
        from identification.plots import plot_appendix_g
        from identification.thesis import appendix_g_step

        ag = appendix_g_step(p, K)
        out["figures"] = plot_appendix_g(ag.pop("_arrays"), Path(args.plot_dir))
        out["z_at_2s"] = ag
    emit(args, out)
    return 0


# ---------------------------------------------------------------------------------------------
def cmd_tune(args):
    import json

    from identification import tune as T
    from identification.cli import emit, CLIError
    from identification.io import atomic_write_text, check_outputs
    from robotau_jax.params import preset

    if args.robust < 0:
        raise CLIError("--robust N must be >= 0")
    if not 0 <= args.spread < 1:
        raise CLIError("--spread must be in [0, 1)")
    if args.resume and not args.out:
        raise CLIError("--resume continues from OUT.ckpt.npz: give the --out of the interrupted run")
    ck = Path(str(args.out) + ".ckpt.npz") if args.out else None
    check_outputs([args.out, ck])
    options = dict(steps=args.steps, lr=args.lr, loss=args.loss, robust=args.robust,
                   spread=args.spread, seed=args.seed, clip=args.clip)
    if args.resume:                 # a checkpoint it cannot use is refused before any work
        _, q0, q1 = T.step_targets(args.joint, args.step)
        T.read_checkpoint(ck, T.fingerprint(args.controller, args.model, preset(args.preset), q0, q1,
                                            T.T_END, T.N_SAMPLES, **options, init=None))
    prob = T.make_problem(args.model, args.joint, args.preset, args.step)
    result = compare(args.controller, prob, **options, checkpoint=ck, resume=args.resume)
    if args.out:
        atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
        ck.unlink(missing_ok=True)          # the result on disk is the finished tuning
    lines = [f"{args.controller} on {args.model}, joint {args.joint}: {result['baseline_design']}"]
    for jn in result["tuned"]:
        b, t = result["baseline"].get(jn, {}), result["tuned"][jn]
        lines.append(f"  {jn}: ISE {b.get('ise')} -> {t.get('ise')}, overshoot "
                     f"{t.get('overshoot_pct')} %, settling {t.get('settling_time_s')} s, "
                     f"peak {t.get('peak_voltage')} V")
    emit(args, result, "\n".join(lines))
    return 0


def compare(kind, prob, *, steps=40, lr=0.05, loss="ise", robust=0, spread=0.3, seed=0, clip=None,
            checkpoint=None, resume=False):
    """Baseline (thesis design, or classical PID where the thesis design fails or does not
    exist) and the tuned controller on the same plant and step (``checkpoint``, ``resume``:
    :func:`identification.tune.tune`'s)."""
    from identification import evaluation as E
    from identification import tune as T

    gains, hist = T.tune(kind, prob, steps=steps, lr=lr, loss=loss, robust=robust, spread=spread,
                         seed=seed, clip=clip, checkpoint=checkpoint, resume=resume)
    baseline_kind, baseline_gains, note = baseline_for(prob)
    base = E.evaluate(baseline_kind, baseline_gains, prob)
    tuned = E.evaluate(kind, gains, prob)
    out = {"baseline": base, "tuned": tuned, "gains": E.gains_json(gains),
           "baseline_design": note, "controller": kind, "model": prob.model_name,
           "step": {"q0": [float(v) for v in prob.q0], "q1": [float(v) for v in prob.q1],
                    "t_end_s": float(prob.ts[-1])},
           "loss": {"kind": loss, "initial": hist[0], "final": hist[-1], "best": min(hist),
                    "steps": steps}}
    if robust:
        out["robust"] = {"n": robust, "spread": spread,
                         "note": "evaluated on the N plants tuned on (seed) and on N held-out "
                                 "plants (seed + 1)",
                         "tuned_train_plants": E.evaluate_batch(kind, gains, prob, robust, spread, seed),
                         "tuned": E.evaluate_batch(kind, gains, prob, robust, spread, seed + 1),
                         "baseline": E.evaluate_batch(baseline_kind, baseline_gains, prob, robust,
                                                      spread, seed + 1)}
    return out


def baseline_for(prob):
    """The thesis's design where it applies and is stable on this plant, else classical PID."""
    from identification import evaluation as E
    from robotau_jax import design as D

    mask = prob.mask
    if mask[2] and not mask[:2].any():
        g = D.thesis_gains(prob.p)
        if E.is_stable_design("state", g, prob):
            return "state", g, ("thesis design: K1 row 2 (place on the reduced model of this "
                                "preset, poles -3.1 -6 -31) + K2 = 100 V/m")
        note = ("thesis design unstable on this plant (solve failed, diverged or did not come "
                "to rest); baseline: classical PID")
    else:
        note = "the thesis designs only the vertical link; baseline: classical PID"
    return "pid", D.classical_pid_gains(prob.p), note


# ---------------------------------------------------------------------------------------------
def cmd_track(args):
    from identification import evaluation as E
    from identification import tune as T
    from identification.cli import emit, CLIError
    from robotau_jax.params import preset

    p = preset()
    gains = T.initial_gains(args.controller, p)
    if args.gains:
        from identification.io import read_json

        gains = T.gains_from_json(read_json(args.gains, "gains file"), gains, str(args.gains))
    out = E.track(args.controller, gains, args.path, p)
    if isinstance(out, dict):
        raise CLIError("tracking simulation failed (solver error or divergence)")
    res, arrays = out
    res.update(path=args.path, controller=args.controller, model="lagrange")
    if args.plot:
        from identification.plots import plot_tracking

        plot_tracking(arrays, args.plot, f"{args.controller} on the thesis's {args.path}")
        res["plot"] = args.plot
    emit(args, res)
    return 0
