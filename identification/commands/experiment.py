"""``robotau design``: the experiment that makes the unknown groups identifiable."""

from __future__ import annotations

from pathlib import Path

from identification.cli import CLIError, emit
from identification.commands import options as O


def register(subparsers, parent):
    p = subparsers.add_parser(
        "design", parents=[parent],
        help="design an identification experiment (reference + drive voltage) by gradient through the closed loop",
        description="Optimises a Fourier-series reference per joint and, with a sampled-data "
                    "controller, a multisine voltage added on each drive, for the D-optimal "
                    "criterion regularised at 2 % relative std of the 24 base groups (or the most "
                    "groups within 2 %, --criterion count), under the "
                    "joint limits (with a margin), speed limits and the voltage limit. Writes "
                    "EXC.csv (the signals a controller replays) and EXC.json (the series, the "
                    "predicted Cramer-Rao standard deviation of every group before and after).")
    p.add_argument("--params", required=True,
                   help="the parameters to design for (your best estimate: RESULT.json of identify, "
                        "or JSON {name: value} over --preset)")
    p.add_argument("--preset", default="thesis_tables")
    p.add_argument("--out", required=True, help="EXC.csv (its sidecar EXC.json is written next to it)")
    p.add_argument("--plot", default=None, help="FIG.png: excitation, its spectrum against the modes, "
                                                "predicted std per group before and after")
    p.add_argument("--duration", type=O.positive, default=30.0, help="seconds (default 30)")
    p.add_argument("--rate", type=O.positive, default=1000.0, help="sample rate [Hz] (default 1000)")
    p.add_argument("--controller-period", type=O.positive, default=None, metavar="S",
                   help="the sampled-data PID's period [s] (default: one sample)")
    p.add_argument("--continuous", action="store_true",
                   help="design for a continuous PID (reference only, no added voltage)")
    p.add_argument("--no-voltage", action="store_true", help="design the reference only")
    p.add_argument("--periods", type=O.count, default=15,
                   help="the experiment repeats its period this many times (default 15); the design "
                        "is optimised on one period")
    p.add_argument("--harmonics", type=O.count, default=10, help="Fourier harmonics per joint (default 10)")
    p.add_argument("--iterations", type=O.count, default=120, help="Adam iterations (default 120)")
    p.add_argument("--margin", type=O.nonnegative, default=0.05,
                   help="fraction of each joint's range kept clear of its limits (default 0.05)")
    p.add_argument("--max-speed", type=O.positive, nargs=3, default=(1.5, 0.4, 0.4),
                   metavar=("RAD_S", "M_S", "M_S"), help="reference speed limits (default 1.5 0.4 0.4)")
    p.add_argument("--motor-counts", type=O.count, default=8192,
                   help="motor encoder counts per revolution of the recording to be made (default 8192)")
    p.add_argument("--highpass", type=O.positive, default=None, metavar="HZ",
                   help="the information of residuals high-passed above HZ (as identify --highpass HZ "
                        "will fit them)")
    p.add_argument("--repeats", type=O.nonnegative_int, default=64, metavar="N",
                   help="for a controller on quantized encoders once per sample: the σ identify "
                        "will report, from N simulated repeats of the designed experiment (default "
                        "64; 0: the Cramer-Rao bound only)")
    p.add_argument("--criterion", choices=("D", "count"), default="D",
                   help="D (default): the D-optimal criterion regularised at 2 %%, information spread "
                        "over every group, for an arm known roughly; count: the most groups within "
                        "2 %% at --params (a soft count, D as the tie-break), for an experiment "
                        "designed at an identification's result")
    p.add_argument("--target", default=None, metavar="GROUP",
                   help="design the experiment best for this base group alone (e.g. cmh+c1h), the "
                        "others unknown too, instead of the regularised D-criterion over all 24: the "
                        "smallest Cramer-Rao bound the design finds for it within the limits")
    p.add_argument("--given", nargs="+", default=None, metavar="REC.csv",
                   help="recordings of this arm already made: design the experiment that adds most to "
                        "them (the criterion on their information and the experiment's together, as "
                        "`robotau identify REC.csv ... NEW.csv` fits them all); the sidecar also "
                        "gives the bound of all of them together")
    p.add_argument("--seed", type=O.integer, default=0)
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted design from EXC.csv.ckpt.npz (saved every iteration)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_design)


def cmd_design(args):
    from robotau_jax.params import load_params

    from identification.experiment import save_experiment
    from identification.io import check_outputs
    from identification.optimal_design import DesignOptions, design, recorded_information
    from identification.plots import plot_experiment
    from identification.synthesis import RecordOptions

    if Path(args.out).suffix.lower() != ".csv":
        raise CLIError(f"--out {args.out}: expected a .csv path (the sidecar gets the same stem, .json)")
    if args.margin >= 0.5:
        raise CLIError(f"--margin {args.margin:g}: must be below 0.5 (a fraction of each joint's range)")
    p = load_params(args.params, base=args.preset)
    period = None if args.continuous else (args.controller_period or 1.0 / args.rate)
    samples = args.duration * args.rate
    O.check_samples(samples, "--duration × --rate")
    opts = DesignOptions(duration=args.duration, sample_rate=args.rate, controller_period=period,
                         periods=args.periods, n_harmonics=args.harmonics, iterations=args.iterations,
                         margin=args.margin, max_speed=tuple(args.max_speed),
                         voltage=not (args.no_voltage or args.continuous), seed=args.seed,
                         repeats=args.repeats, target=args.target, criterion=args.criterion,
                         record=RecordOptions(motor_counts_per_rev=args.motor_counts),
                         highpass_hz=args.highpass)
    given, protect = None, [args.params]
    ck = Path(str(args.out) + ".ckpt.npz")
    if args.given:
        from identification.recording import load_recording

        recs = [load_recording(g) for g in args.given]
        protect += [x for r in recs for x in (r.path, r.sidecar)]
    check_outputs([ck], protect)
    if args.given:
        given = recorded_information(recs, p, highpass_hz=args.highpass)
    res = design(p, opts, given=given, progress=not (args.no_progress or getattr(args, "json", False)),
                 checkpoint=ck, resume=args.resume)
    if args.given:
        res["given_recordings"] = [{"recording": str(r.path), "recording_fingerprint": r.fingerprint()}
                                   for r in recs]
    if args.plot:
        plot_experiment(args.plot, res)
    csv, side = save_experiment(args.out, res, protect=protect)
    ck.unlink(missing_ok=True)              # the experiment on disk is the finished design
    import numpy as np

    from identification.experiment import TARGET_REL_STD

    rep = res.get("after_repeats")
    before = int(sum(b <= TARGET_REL_STD for b in res["before"]))
    after = int(sum(a <= TARGET_REL_STD for a in res["after"]))
    pct = (lambda x: 100 * float(x) if np.isfinite(x) else None)
    obj = {"experiment": str(csv), "sidecar": str(side), "wall_time_s": res["wall_s"],
           "identifiable_before": before, "identifiable_after": after,
           "predicted_rel_std_pct": {n: pct(a) for n, a in zip(res["names"], res["after"])},
           "identifiable_repeats": None if rep is None else int(sum(r <= TARGET_REL_STD for r in rep)),
           "repeats_rel_std_pct": None if rep is None else {n: pct(r) for n, r in zip(res["names"], rep)},
           "feasibility": res["feasibility"]}
    tog = res.get("after_together")
    if tog is not None:
        obj["identifiable_together"] = int(sum(a <= TARGET_REL_STD for a in tog))
        obj["predicted_rel_std_pct_together"] = {n: pct(a) for n, a in zip(res["names"], tog)}
    lines = [f"wrote {csv} and {side}: {args.duration:g} s at {args.rate:g} Hz, {res['wall_s']:.0f} s; "
             f"groups predicted within 2 %: {before} before, {after} after"
             + ("" if rep is None else f" ({obj['identifiable_repeats']} by {args.repeats} simulated repeats)")]
    if args.criterion == "count":
        lines.append(f"  designed for the most groups within 2 % at {args.params}")
    if tog is not None:
        lines.append(f"  with {', '.join(args.given)}: {obj['identifiable_together']} groups within 2 % "
                     f"together ({int(sum(b <= TARGET_REL_STD for b in res['before_together']))} with the "
                     "starting excitation)")
    if args.target is not None:
        t = res["names"].index(args.target)
        lines.append(f"  designed for {args.target} alone: its Cramer-Rao std {100 * res['before'][t]:.3g} % -> "
                     f"{100 * res['after'][t]:.3g} %")
    for i, (n, b, a) in enumerate(zip(res["names"], res["before"], res["after"])):
        lines.append(f"  {n:12s} Cramer-Rao std {100 * b:10.3g} % -> {100 * a:10.3g} %"
                     + ("" if rep is None else f"; repeats {100 * rep[i]:10.3g} %")
                     + ("" if tog is None else f"; together {100 * tog[i]:10.3g} %")
                     + ("" if a <= TARGET_REL_STD else "   (short of 2 %)"))
    emit(args, obj, "\n".join(lines))
    return 0
