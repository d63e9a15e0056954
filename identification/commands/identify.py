"""``robotau record``, ``robotau identify``, ``robotau validate``: recordings and identification."""

from __future__ import annotations

from pathlib import Path

from identification.cli import CLIError, emit
from identification.commands import options as O


def register(subparsers, parent):
    p = subparsers.add_parser(
        "record", parents=[parent],
        help="make a realistic synthetic closed-loop recording (CSV + JSON sidecar) with our simulator",
        description="Closed-loop PID on every joint tracking an exciting Fourier-series trajectory "
                    "(chosen among --candidates for the condition number of the sensitivity of the "
                    "24 base parameters), encoder quantization, voltage noise, saturation. "
                    "The output is labelled synthetic.")
    p.add_argument("--params", required=True, help="true parameters, JSON {name: value} over --preset")
    p.add_argument("--preset", default="thesis_tables")
    p.add_argument("--out", required=True, help="REC.csv (the sidecar REC.json is written next to it)")
    p.add_argument("--seed", type=O.integer, default=0)
    p.add_argument("--duration", type=O.positive, default=None,
                   help="seconds (default 6, or the excitation's)")
    p.add_argument("--rate", type=O.positive, default=None,
                   help="sample rate [Hz] (default 200, or the excitation's)")
    p.add_argument("--candidates", type=O.nonnegative_int, default=6, help="random trajectories to choose from (0: one, not scored)")
    p.add_argument("--voltage-noise", type=O.nonnegative, default=0.05, help="std of the logged voltages [V]")
    p.add_argument("--controller-period", type=O.positive, default=None, metavar="S",
                   help="a sampled-data PID at this period [s] (zero-order hold, quantized encoders, "
                        "speed by backward difference); it must divide the sample period. Default: "
                        "a continuous PID")
    p.add_argument("--delay", type=int, choices=(0, 1), default=0,
                   help="controller periods between measuring and applying (sampled-data PID only)")
    p.add_argument("--motor-counts", type=O.count, default=None,
                   help="motor encoder counts per revolution (default 8192, 2048 lines x 4, or the "
                        "excitation's)")
    p.add_argument("--excitation", default=None, metavar="EXC.csv",
                   help="the experiment of `robotau design` (its sidecar EXC.json next to it) instead "
                        "of random trajectories; its duration and rate unless given")
    p.set_defaults(func=cmd_record)

    p = subparsers.add_parser(
        "identify", parents=[parent],
        help="identify drive parameters from a recording (output error, DIDIM closed loop, LM)",
        description="Output-error identification through the differentiable closed-loop simulation "
                    "(the recorded controller in the loop, references from the CSV). Parameters in "
                    "log space; Levenberg-Marquardt (default) or optax Adam; vmapped "
                    "multi-start; checkpoint every iteration (--resume).")
    p.add_argument("recording", nargs="+",
                   help="REC.csv with its sidecar REC.json; several: recordings of the same arm "
                        "identified together (the first alone first, with the starts below, then "
                        "all of them from its estimate)")
    p.add_argument("--estimate", default="unknown",
                   help="'unknown' (the 24 base parameters of the thesis's unknowns) or names, comma "
                        "separated; A+B estimates a sum")
    p.add_argument("--model", default="lagrange", help="dynamic model (lagrange)")
    p.add_argument("--init", default=None, help="initial guess, JSON {name: value} (default: --preset)")
    p.add_argument("--preset", default="thesis_tables")
    p.add_argument("--out", required=True, help="RESULT.json (written atomically)")
    p.add_argument("--plot", default=None,
                   help="FIG.png: measured vs simulated, residuals, convergence, correlation; with several "
                        "recordings FIG.png compares every group's std from each recording alone and from "
                        "all together, and FIG-1.png, FIG-2.png, ... are each recording's fit")
    p.add_argument("--resume", action="store_true",
                   help="continue from RESULT.json.ckpt.npz (the whole recording's fit) and, with a "
                        "window start, RESULT.json.ckpt.window.npz (the window's start, without its fits)")
    p.add_argument("--starts", type=O.count, default=None,
                   help="multi-start: starts perturbed from the guess (default 4; 8 with a window start)")
    p.add_argument("--spread", type=O.factor, default=None,
                   help="perturbation factor of the extra starts (default 1.5; 3 with a window start)")
    p.add_argument("--seed", type=O.integer, default=0)
    p.add_argument("--optimizer", choices=("lm", "optax"), default="lm")
    p.add_argument("--max-iter", type=O.count, default=None,
                   help="iteration cap (default 150)")
    p.add_argument("--lr", type=O.positive, default=0.05, help="optax learning rate (log space)")
    p.add_argument("--highpass", type=O.positive, default=None, metavar="HZ",
                   help="fit the residuals high-passed above HZ (a centred moving average of 1/HZ s "
                        "subtracted from simulated and measured signals alike): for a quantized "
                        "sampled-data loop replayed on the model's encoders (a controller with "
                        "several cycles per sample), whose slow wander of a count or two that "
                        "replay cannot follow")
    p.add_argument("--window", type=O.nonnegative, default=None, metavar="S",
                   help="fit every start to the first S seconds first, take each drive's groups "
                        "from the start that explains that drive's signals best (also trying each "
                        "drive's motor and shaft inertia redistributed, and every drive searched "
                        "once more from starts drawn around its choice), then fit the whole "
                        "recording from that combination: for fast recordings, whose belt modes "
                        "make the fit multimodal. Default: 0.5 s with 8 starts within x3 where the "
                        "recording resolves every oscillatory mode of the closed loop of the "
                        "nominal arm (--preset), else none; 0: none")
    p.add_argument("--repeats", type=O.nonnegative_int, default=None, metavar="N",
                   help="for a controller replayed on the recorded encoders: N simulated repeats of "
                        "the experiment at the estimate give the bias the quantization inside the "
                        "loop causes (removed) and the σ (default 64; 0: the Gauss-Newton σ and "
                        "the estimate at the minimum)")
    p.add_argument("--first", default=None, metavar="RESULT.json",
                   help="several recordings: the first recording's own identification (the RESULT.json "
                        "of `robotau identify` of it alone), whose estimate starts the joint fit instead "
                        "of identifying that recording again (--starts, --spread and --window are its)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_identify)

    p = subparsers.add_parser(
        "validate", parents=[parent],
        help="simulate a recording with identified parameters; relative errors per signal")
    p.add_argument("recording")
    p.add_argument("--params", required=True, help="RESULT.json of identify, or {name: value}")
    p.add_argument("--preset", default="thesis_tables")
    p.add_argument("--model", default="lagrange")
    p.add_argument("--plot", default=None)
    p.set_defaults(func=cmd_validate)


def cmd_record(args):
    from robotau_jax.params import load_params

    from identification.progress import log
    from identification.recording import save_recording
    from identification.synthesis import RecordOptions, synthesize

    if Path(args.out).suffix.lower() != ".csv":
        raise CLIError(f"--out {args.out}: expected a .csv path (the sidecar gets the same stem, .json)")
    p = load_params(args.params, base=args.preset)
    if args.delay and args.controller_period is None:
        raise CLIError("--delay needs --controller-period (a continuous controller has no sample delay)")
    timing = {"duration": args.duration or 6.0, "sample_rate": args.rate or 200.0}
    exc, protect = None, [args.params]
    if args.excitation is not None:
        from identification.experiment import load_experiment

        exc, exc_meta = load_experiment(args.excitation)
        protect += [args.excitation, str(Path(args.excitation).with_suffix(".json"))]
        timing = {"duration": args.duration or exc_meta["duration_s"],
                  "sample_rate": args.rate or exc_meta["sample_rate_hz"]}
        if args.controller_period is None and exc_meta.get("controller_period_s"):
            args.controller_period = exc_meta["controller_period_s"]
        if args.motor_counts is None and isinstance(exc_meta.get("motor_counts_per_rev"), int):
            args.motor_counts = exc_meta["motor_counts_per_rev"]
    opts = RecordOptions(**timing, candidates=args.candidates,
                         voltage_noise_std=args.voltage_noise, controller_period=args.controller_period,
                         delay=args.delay, excitation=exc, motor_counts_per_rev=args.motor_counts or 8192,
                         extra={"true_params": str(args.params)})
    cols, meta = synthesize(p, seed=args.seed, opts=opts,
                            progress=lambda e: log(f"record: candidate {e}"))
    csv, side = save_recording(args.out, cols, meta, protect=protect)
    sel = meta["excitation"].get("selected", {})
    obj = {"recording": str(csv), "sidecar": str(side), "n_samples": int(len(cols["t"])),
           "sample_rate_hz": meta["sample_rate_hz"], "duration_s": float(cols["t"][-1]),
           "excitation_cond": sel.get("cond"), "saturated_fraction": sel["saturated_fraction"], "synthetic": True}
    how = (f"the experiment of {args.excitation}" if exc is not None
           else f"excitation condition number {sel.get('cond', float('nan')):.3g}")
    emit(args, obj, f"wrote {csv} and {side}: {obj['n_samples']} samples at {meta['sample_rate_hz']:g} Hz, "
                    f"{how}, saturated {100 * sel['saturated_fraction']:.1f} % of the samples (SYNTHETIC)")
    return 0


def cmd_identify(args):
    from identification.identify import identify

    cap = {} if args.max_iter is None else {"max_iter": args.max_iter}
    if args.repeats is not None:
        cap["repeats"] = args.repeats
    if len(args.recording) > 1:
        return _identify_joint(args, cap)
    if args.first is not None:
        raise CLIError("--first: only with several recordings (it is the first one's own result)")
    res = identify(args.recording[0], estimate=args.estimate, init=args.init, preset_name=args.preset,
                   model=args.model, out=args.out, plot=args.plot, resume=args.resume,
                   n_starts=args.starts, spread=args.spread, seed=args.seed, optimizer=args.optimizer,
                   lr=args.lr, highpass_hz=args.highpass,
                   window_s="auto" if args.window is None else (args.window or None), **cap,
                   progress=not (args.no_progress or getattr(args, "json", False)))
    lines = [f"wrote {args.out}: converged={res['converged']} after {res['iterations']} iterations, "
             f"{res['wall_time_s']:.0f} s; cost {res['fit']['cost']:.1f}, sigma_hat {res['fit']['sigma_hat']:.3f}; "
             f"controller replayed on the {res['controller_reads']}"]
    if res["uncertainty"]["method"] == "simulated repeats":
        u = res["uncertainty"]
        lines.append(f"std from {u['repeats']} simulated repeats of the experiment (up to "
                     f"{u['max_std_over_gauss_newton']:.2g}x the Gauss-Newton std); quantization bias "
                     f"removed (up to {u['max_bias_in_gauss_newton_sigma']:.2g} Gauss-Newton std)")
    lines += _groups_lines(res)
    lines.append("fit, relative error %: " + ", ".join(f"{k} {v:.3g}" for k, v in res["fit"]["rel_err_pct"].items()))
    lines.append("starts, final cost: " + ", ".join(
        f"{s['start']}: " + ("failed" if s["final_cost"] is None else f"{s['final_cost']:.6g}")
        + ("" if s["converged"] else " (not converged)")
        + (" best" if s["start"] == res["best_start"] else "") for s in res["starts"]))
    if res.get("window_start"):
        w = res["window_start"]
        lines.append(f"window start: {w['samples']} samples, start costs "
                     + ", ".join(f"{c:.6g}" for c in w["costs"])
                     + "; groups per drive from starts " + ", ".join(f"{d} {k}" for d, k in w["chosen"].items()))
    for c in (res.get("integration") or {}).get("step_doubling", []):
        lines.append(f"integration at the {c['at']}: {c['substeps']} RK4 steps per sample; doubled, the "
                     f"signals change by {c['doubling_error']:.3g} (½Σ(Δr)², noise units)")
    lines += [f"warning: {w}" for w in res["warnings"]]
    summary = {k: res[k] for k in ("converged", "iterations", "wall_time_s", "identifiable", "warnings",
                                   "uncertainty", "multistart")}
    summary["starts"] = [{k: s[k] for k in ("start", "final_cost", "converged", "iterations")} for s in res["starts"]]
    summary.update(out=args.out, fit=res["fit"], unidentifiable=[u["names"] for u in res["unidentifiable"]])
    emit(args, summary, "\n".join(lines))
    return 0


def _groups_lines(res) -> list[str]:
    lines = []
    for name, g in res["groups"].items():
        mark = "identifiable" if name in res["identifiable"] else "not identifiable"
        std = f"{g['rel_std_pct']:.3g} %" if g["rel_std_pct"] is not None else "inf"
        lines.append(f"  {name:12s} {g['value']:.6g} (initial {g['initial']:.4g}, std {std}) {mark}")
    return lines


def _identify_joint(args, cap):
    from identification.experiment import TARGET_REL_STD
    from identification.joint import identify_joint

    if args.optimizer != "lm":
        raise CLIError("--optimizer optax: several recordings are fitted together by "
                       "Levenberg-Marquardt only")
    res = identify_joint(args.recording, estimate=args.estimate, init=args.init, preset_name=args.preset,
                         model=args.model, out=args.out, plot=args.plot, resume=args.resume,
                         n_starts=args.starts, spread=args.spread, seed=args.seed,
                         highpass_hz=args.highpass,
                         window_s="auto" if args.window is None else (args.window or None), **cap,
                         first=args.first, progress=not (args.no_progress or getattr(args, "json", False)))
    f = res["first_recording"]
    alone = f"{f['iterations']} iterations alone" + (f", read from {f['result']}" if f["result"] else "")
    lines = [f"wrote {args.out}: {len(res['recordings'])} recordings identified together, "
             f"converged={res['converged']} after {res['iterations']} iterations from the first's "
             f"estimate ({alone}), {res['wall_time_s']:.0f} s; cost "
             f"{res['fit']['cost']:.1f}, sigma_hat {res['fit']['sigma_hat']:.3f}"]
    if res["uncertainty"]["method"] == "simulated repeats":
        lines.append(f"std from {res['uncertainty']['repeats']} simulated repeats of every experiment")
    lines += _groups_lines(res)
    for r in res["recordings"]:
        alone = sum(v is not None and v <= 100 * TARGET_REL_STD for v in r["rel_std_pct_alone"].values())
        lines.append(f"{r['recording']}: sigma_hat {r['fit']['sigma_hat']:.3f}, {r['integration']['substeps_per_sample']} "
                     f"RK4 steps per sample; alone {alone} of {len(r['rel_std_pct_alone'])} groups within 2 % "
                     "(Gauss-Newton at the joint estimate); relative error %: "
                     + ", ".join(f"{k} {v:.3g}" for k, v in r["fit"]["rel_err_pct"].items()))
    lines.append(f"{f['recording']} alone: {len(f['identifiable'])} groups identifiable")
    lines += [f"warning: {w}" for w in res["warnings"]]
    summary = {k: res[k] for k in ("converged", "iterations", "wall_time_s", "identifiable", "warnings",
                                   "uncertainty")}
    summary.update(out=args.out, fit=res["fit"], unidentifiable=[u["names"] for u in res["unidentifiable"]],
                   recordings=[{k: r[k] for k in ("recording", "fit")} for r in res["recordings"]])
    emit(args, summary, "\n".join(lines))
    return 0


def cmd_validate(args):
    from identification.identify import validate

    res = validate(args.recording, args.params, preset_name=args.preset, model=args.model, plot=args.plot)
    emit(args, res, "relative error % (100·‖ŷ−y‖/‖y−ȳ‖): " +
         ", ".join(f"{k} {v:.3g}" for k, v in res["rel_err_pct"].items()))
    return 0
