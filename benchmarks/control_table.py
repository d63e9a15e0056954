"""The README's control table: thesis design vs tuned PID vs tuned full-state feedback vs CTC,
same plant (``lagrange``), same vertical step (z 0.5 → 0.501 m from the hold equilibrium,
0–2 s), for the default parameters and for the Apêndice G numbers the thesis designed with;
the minimum ISE any controller can reach within the voltage limit; robust tuning over N plants
drawn from the parameter uncertainty; tracking of the thesis's line and arc.

    python benchmarks/control_table.py [--steps 40] [--robust 8] [--plot-dir DIR]

Every number in docs/control.md (and docs/control_table.json) is written by this script;
progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from identification import evaluation as E  # noqa: E402
from identification import tune as T  # noqa: E402
from identification.progress import log, show_log_messages  # noqa: E402
from robotau_jax import design as D  # noqa: E402
from identification.io import atomic_write_text  # noqa: E402
from robotau_jax.design import LQR_DEFAULT_WEIGHTS  # noqa: E402

COLS = ("ise", "overshoot_pct", "settling_time_s", "steady_state_error", "peak_voltage")
FLOOR = 10.0


def fmt(v, k):
    if v is None:
        return "not settled" if k == "settling_time_s" else "—"
    if k == "ise":
        return f"{v:.3e}"
    if k == "steady_state_error":
        return f"{v * 1e3:.4f}"
    return f"{v:.2f}" if k != "settling_time_s" else f"{v:.3f}"


def run_preset(preset_name, args):
    prob = T.make_problem("lagrange", "vertical", preset_name)
    rows, extra = [], {}
    t0 = time.time()
    thesis = D.thesis_gains(prob.p)
    stable = E.is_stable_design("state", thesis, prob)
    rows.append(("thesis design (K1 row 2 + K2 = 100)" + ("" if stable else " — UNSTABLE"),
                 E.evaluate("state", thesis, prob)["vertical"], None))
    rows.append(("classical PID (untuned)",
                 E.evaluate("pid", D.classical_pid_gains(prob.p), prob)["vertical"], None))
    fsf0 = T.fsf_initial_gains(prob)
    rows.append(("full-state LQI (untuned)", E.evaluate("fsf", fsf0, prob)["vertical"],
                 {"gains": E.gains_json(fsf0), "weights": T.FSF_WEIGHTS}))
    tuned = {}
    for kind, label, steps, lr, clip in (
            ("pid", "tuned PID", args.steps, args.lr, None),
            ("fsf", "tuned full-state feedback", args.fsf_steps, args.fsf_lr, args.fsf_clip),
            ("ctc", "tuned CTC", args.steps, args.lr, None)):
        log(f"[{preset_name}] tuning {kind} ({time.time() - t0:.0f} s)")
        g, hist = T.tune(kind, prob, steps=steps, lr=lr, clip=clip)
        tuned[kind] = g
        rows.append((label, E.evaluate(kind, g, prob)["vertical"],
                     {"gains": E.gains_json(g), "loss_initial": hist[0], "loss_best": min(hist),
                      "steps": steps, "lr": lr, "clip": clip}))
    log(f"[{preset_name}] ISE lower bound ({time.time() - t0:.0f} s)")
    lb = E.ise_lower_bound(prob)
    lb.pop("u")
    extra["lower_bound"] = lb
    return prob, rows, tuned, extra


def table(rows, ref_ise, lb):
    head = ("| controller | ISE [m²·s] | ISE ratio thesis/this | overshoot [%] | 2 % settling [s] "
            "| steady-state error [mm] | peak voltage [V] |")
    lines = [head, "|" + "---|" * 7]
    for label, m, _ in rows:
        ratio = ref_ise / m["ise"] if m.get("ise") else None
        lines.append(f"| {label} | " + " | ".join(
            [fmt(m["ise"], "ise"), f"{ratio:.2f}" if ratio else "—"]
            + [fmt(m[k], k) for k in COLS[1:]]) + " |")
    lines.append(f"| *bound: minimum-ISE voltage, any controller* | {lb['lower_bound_ise']:.3e} | "
                 f"{ref_ise / lb['lower_bound_ise']:.2f} | — | — | — | {umax_str(lb)} |")
    return "\n".join(lines)


def umax_str(lb):
    return f"{lb['metrics']['peak_voltage']:.2f}"


def adam_demo(prob, args):
    """Adam (clipped) from a deliberately poor start: the LQI with the generic Bryson weights."""
    g0 = T.fsf_initial_gains(prob, LQR_DEFAULT_WEIGHTS)
    m0 = E.evaluate("fsf", g0, prob)["vertical"]
    g, hist = T.tune("fsf", prob, steps=args.demo_steps, lr=args.fsf_lr, clip=args.fsf_clip, init=g0)
    m1 = E.evaluate("fsf", g, prob)["vertical"]
    return {"weights": LQR_DEFAULT_WEIGHTS, "history": hist, "start": m0, "tuned": m1}


def lb_dt(extra):
    return extra["lower_bound"]["dt"]


def step_size_table(args):
    out = []
    for dz in args.bound_steps:
        prob = T.make_problem("lagrange", "vertical", "thesis_tables", step=(0.02, 0.001, dz))
        th = E.evaluate("state", D.thesis_gains(prob.p), prob)["vertical"]["ise"]
        lb = E.ise_lower_bound(prob)
        out.append({"step_m": dz, "thesis_ise": th, "lower_bound_ise": lb["lower_bound_ise"],
                    "max_ratio": th / lb["lower_bound_ise"]})
    return out


def robust_section(prob, tuned_nominal, args):
    n, spread = args.robust, args.spread
    log(f"robust: tuning fsf over {n} plants, {args.robust_steps} steps")
    t0 = time.time()
    g_rob, hist = T.tune("fsf", prob, steps=args.robust_steps, lr=args.robust_lr,
                         clip=args.fsf_clip, robust=n, spread=spread, seed=0, init=tuned_nominal)
    t_tune = time.time() - t0
    thesis = D.thesis_gains(prob.p)
    res = {"n": n, "spread": spread, "steps": args.robust_steps, "lr": args.robust_lr,
           "loss_initial": hist[0], "loss_best": min(hist), "tune_s": t_tune,
           "gains": E.gains_json(g_rob)}
    for tag, seed in (("train", 0), ("held_out", 1)):
        res[tag] = {
            "thesis design": E.evaluate_batch("state", thesis, prob, n, spread, seed)["vertical"],
            "full-state, tuned on the nominal plant": E.evaluate_batch("fsf", tuned_nominal, prob, n, spread, seed)["vertical"],
            f"full-state, robust-tuned (N = {n})": E.evaluate_batch("fsf", g_rob, prob, n, spread, seed)["vertical"],
        }
    return g_rob, res


def robust_table(res):
    lines = ["| plants | controller | mean ISE [m²·s] | worst ISE [m²·s] | mean overshoot [%] "
             "| worst overshoot [%] | worst 2 % settling [s] | worst peak [V] | failed |",
             "|" + "---|" * 9]
    for tag, name in (("train", f"the {res['n']} tuned on"), ("held_out", f"{res['n']} held out")):
        for ctrl, m in res[tag].items():
            mean, worst = m.get("mean", {}), m.get("worst", {})
            lines.append(f"| {name} | {ctrl} | {fmt(mean.get('ise'), 'ise')} | "
                         f"{fmt(worst.get('ise'), 'ise')} | {fmt(mean.get('overshoot_pct'), 'o')} | "
                         f"{fmt(worst.get('overshoot_pct'), 'o')} | "
                         f"{fmt(worst.get('settling_time_s'), 'settling_time_s')} | "
                         f"{fmt(worst.get('peak_voltage'), 'o')} | {m.get('failed', 0)} |")
    return "\n".join(lines)


def tracking_section(controllers, args):
    from identification.commands.control import plot_tracking

    out = []
    for label, kind, g in controllers:
        for path in ("line", "arc"):
            log(f"tracking: {label} on the {path}")
            r = E.track(kind, g, path)
            if isinstance(r, dict):
                out.append({"controller": label, "path": path, "failed": True})
                continue
            res, arrays = r
            if args.plot_dir:
                slug = "".join(ch if ch.isalnum() else "_" for ch in label.lower()).strip("_")
                png = Path(args.plot_dir) / f"track_{slug}_{path}.png"
                plot_tracking(arrays, png, f"{label} on the thesis's {path}")
                res["plot"] = str(png)
            out.append({"controller": label, "path": path, **res})
    return out


def tracking_table(rows):
    lines = ["| path | controller | RMS θ [mrad] | RMS r [mm] | RMS z [mm] | max θ [mrad] | max r [mm] "
             "| max z [mm] | Cartesian RMS [mm] | Cartesian max [mm] | peak |U| b/h/v [V] |",
             "|" + "---|" * 11]
    for r in rows:
        if r.get("failed"):
            lines.append(f"| {r['path']} | {r['controller']} | failed |" + " |" * 9)
            continue
        jr, jm = np.asarray(r["joint_rms"]) * 1e3, np.asarray(r["joint_max"]) * 1e3
        pv = "/".join(f"{v:.1f}" for v in r["peak_voltage"])
        lines.append(f"| {r['path']} | {r['controller']} | " + " | ".join(f"{v:.3g}" for v in jr) + " | "
                     + " | ".join(f"{v:.3g}" for v in jm)
                     + f" | {r['cartesian_rms_m'] * 1e3:.3g} | {r['cartesian_max_m'] * 1e3:.3g} | {pv} |")
    return "\n".join(lines)


def main(argv=None):
    show_log_messages()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=40, help="Adam steps for PID and CTC")
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--fsf-steps", type=int, default=30)
    ap.add_argument("--fsf-lr", type=float, default=0.05)
    ap.add_argument("--fsf-clip", type=float, default=1.0)
    ap.add_argument("--demo-steps", type=int, default=20)
    ap.add_argument("--robust", type=int, default=8, help="plants for robust tuning (0: skip)")
    ap.add_argument("--robust-steps", type=int, default=20)
    ap.add_argument("--robust-lr", type=float, default=0.02)
    ap.add_argument("--spread", type=float, default=0.3)
    ap.add_argument("--bound-steps", type=float, nargs="*", default=[1e-3, 5e-4, 2e-4, 1e-4])
    ap.add_argument("--no-track", action="store_true")
    ap.add_argument("--plot-dir", default=None, help="write the tracking plots here")
    ap.add_argument("--out", default="docs/control.md")
    ap.add_argument("--json", default="docs/control_table.json")
    args = ap.parse_args(argv)
    t0 = time.time()
    sections, raw = [], {}
    nominal = None
    for preset_name in ("thesis_tables", "thesis_appendix_g"):
        prob, rows, tuned, extra = run_preset(preset_name, args)
        if nominal is None:
            nominal = (prob, rows, tuned, extra)
        ref = rows[0][1]["ise"]
        best = max(ref / m["ise"] for label, m, _ in rows[1:])
        raw[preset_name] = {"rows": [{"controller": r[0], "metrics": r[1], **(r[2] or {})} for r in rows],
                            **extra}
        lb = extra["lower_bound"]
        verdict = (f"Best measured ratio {best:.2f}×; no controller within the "
                   f"voltage limit can exceed {ref / lb['lower_bound_ise']:.2f}× on this plant and step.")
        sections.append(f"\n### Plant `lagrange`, preset `{preset_name}`\n\n"
                        + table(rows, ref, lb) + "\n\n" + verdict + "\n")
    prob, rows, tuned, extra = nominal
    log(f"Adam demo ({time.time() - t0:.0f} s)")
    demo = adam_demo(prob, args)
    raw["adam_demo"] = demo
    log(f"step-size bounds ({time.time() - t0:.0f} s)")
    sizes = step_size_table(args)
    raw["bound_vs_step"] = sizes
    conv = [{"dt": dt, "horizon_s": hz, "lower_bound_ise": E.ise_lower_bound(prob, dt=dt, horizon=hz)["lower_bound_ise"]}
            for dt, hz in ((4e-3, 1.0), (1e-3, 0.5))]
    conv.insert(1, {"dt": lb_dt(extra), "horizon_s": extra["lower_bound"]["horizon_s"],
                    "lower_bound_ise": extra["lower_bound"]["lower_bound_ise"]})
    raw["bound_dt_convergence"] = conv
    robust_txt = ""
    if args.robust:
        g_rob, rob = robust_section(prob, tuned["fsf"], args)
        raw["robust"] = rob
        robust_txt = f"""
## Robust tuning (`--robust {rob['n']}`)

{rob['n']} plants drawn with every stiffness, damping and inertia (KT1, KT2, c1–c3, cm, Jm,
Jp1–Jp4 of all joints) × U(1 − {rob['spread']}, 1 + {rob['spread']}) (seed 0), each at its own
hold equilibrium; the controller keeps the nominal model (hold voltage, operating point).
Full-state feedback tuned on the mean loss of the vmapped batch, starting from the nominally
tuned gains: {rob['steps']} clipped-Adam steps (lr {rob['lr']}), mean loss
{rob['loss_initial']:.5g} → {rob['loss_best']:.5g} ({rob['tune_s']:.0f} s). Evaluated on the
same {rob['n']} plants and on {rob['n']} held-out plants (seed 1), with the thesis design
and the nominally tuned gains on the same plants:

{robust_table(rob)}
"""
    track_txt = ""
    if not args.no_track:
        ctrls = [("thesis design (v; b, h: classical PD)", "state", D.thesis_gains(prob.p)), ("tuned PID", "pid", tuned["pid"]),
                 ("tuned full-state", "fsf", tuned["fsf"]), ("tuned CTC", "ctc", tuned["ctc"])]
        if args.robust:
            ctrls.append((f"robust full-state (N = {args.robust})", "fsf", g_rob))
        trk = tracking_section(ctrls, args)
        raw["tracking"] = trk
        track_txt = f"""
## Tracking the thesis's line (Apêndice E) and arc (Apêndice F)

All three joints on `lagrange` (preset `thesis_tables`, voltage limit in the loop), LSPB in
Cartesian space (tf = 16 s, tb = tf/4) mapped through the IK, then held 2 s; z = 175 mm. The
step-tuned gains are used as they are: only their vertical row was tuned; base and horizontal
rows are the initial designs (classical PID/PD, LQI for full-state, ωn = 15 rad/s for CTC).
Errors are reference − link position (z as displacement from the sagged rest, as in the step),
sampled at 1801 points over 0–18 s; Cartesian error |fk(q) − fk(q_ref)|. Both paths keep
z = 175 mm, so the vertical drive only holds (its error is the regulation residual), and the
arc keeps r nearly constant: these paths exercise mainly θ (and r on the line).
Plots: `robotau track --path line|arc --controller pid|fsf|ctc|state --gains G.json --plot P.png`
(G.json from `robotau tune --out`), or this script with `--plot-dir`.

{tracking_table(trk)}
"""
    cmd = (f"python benchmarks/control_table.py --steps {args.steps} --lr {args.lr} "
           f"--fsf-steps {args.fsf_steps} --fsf-lr {args.fsf_lr} --fsf-clip {args.fsf_clip} "
           f"--robust {args.robust} --robust-steps {args.robust_steps}")
    lb = extra["lower_bound"]
    hist = demo["history"]
    fsf_row = next(r for r in rows if r[0] == "tuned full-state feedback")[2]
    text = f"""# Control: the thesis's design vs controllers tuned by gradient descent

Measured by `{cmd}` ({time.time() - t0:.0f} s on a 2-core CPU shared with other jobs, float64).

Step: vertical link, z reference 0.500 → 0.501 m at t = 0, from the static equilibrium of the
plant whose motor encoder reads 0.500 m (hold voltage 14.6 V), window 0–2 s, 2001 samples.
The response is the carriage displacement z(t) − z(0) (the belts sag ≈ 10 mm under gravity;
the sag is constant, so it is not an error). Voltage limit ±Umaxv = Ra·Imax = 51.94 V inside
the loop. Metrics (`robotau_jax/metrics.py`): ISE of the link position error, overshoot, 2 %
settling time, steady-state error (mean of the last 10 % of the window), peak |U|.
Loss (all tuned controllers) = normalised ISE + 1000 · overshoot-beyond-1 % penalty
+ 1e-3 · ∫((U − U_hold)/Umax)² dt, gradient by `jax.grad` through `diffrax`
(RecursiveCheckpointAdjoint), Adam on log-gains, best iterate kept. PID, CTC: {args.steps} steps,
lr {args.lr}. Full-state: {args.fsf_steps} steps, lr {args.fsf_lr},
`optax.chain(optax.clip_by_global_norm({args.fsf_clip}), optax.adam)`.

Controllers. *Thesis design*: K1 row 2 of eq. 98 by `place_poles` on the reduced model of the
same preset plus K2 = 100 V per metre of reference, on (θ1v, θ̇1v, θ2v); stable on `lagrange`
but its DC gain is not one, so it stops short of the reference. *PID*: on the motor encoder.
*Full-state feedback* (`FullStateFeedback`): all six drive states (θ1, θ2, carriage z and their
rates, in link units; the carriage position/speed from a linear scale on it) plus integral
action on the link error, initialised by LQI on the linearization of `lagrange` at the hold
equilibrium (`scipy.linalg.solve_continuous_are`; Q = diag(w/dx², w/dx², 1/dx², 0, 0, 1/dv²,
1/(dx·ti)²), R = 1/du² with dx = 1 mm, dv = {T.FSF_WEIGHTS['dv']} m/s, ti = {T.FSF_WEIGHTS['ti']} s,
w = {T.FSF_WEIGHTS['w_belt']}, du = {T.FSF_WEIGHTS['du']:.0f} V, picked by a small grid on this step),
then tuned (loss {fsf_row['loss_initial']:.5g} → {fsf_row['loss_best']:.5g}). *CTC*: computed torque
on the rigid-body model + reflected drive inertia/damping.

*Bound*: the minimum ISE of *any* controller within ±Umax (`identification.tune.ise_lower_bound`:
the vertical drive of `lagrange` is linear up to the voltage clip, so the best voltage sequence is
a bounded linear least-squares problem, convex, solved globally by BVLS on a {lb['dt'] * 1e3:.0f} ms
zero-order hold over the first {lb['horizon_s']:.1f} s; the ISE over that part of the window bounds the
ISE over all of it from below; dt {", ".join(f"{c['dt'] * 1e3:g}" for c in conv)} ms, horizon
{", ".join(f"{c['horizon_s']:g}" for c in conv)} s: {", ".join(f"{c['lower_bound_ise']:.4e}" for c in conv)} m²·s). Its optimum is bang-bang (full +{lb['metrics']['peak_voltage']:.2f} V
for {100 * lb['saturated_fraction_first_50ms']:.0f} % of the first 50 ms). Replayed open loop through
the nonlinear simulation it gives ISE {lb['metrics']['ise']:.3e}, overshoot
{lb['metrics']['overshoot_pct']:.2f} % (open loop drifts a little: the drive has a free-integrator pole).
The upward speed is capped by back-EMF and the overdamped drive at ≈ 29 mm/s with the 37 V of
headroom above the hold voltage, and the carriage hangs on a ≈ 30 rad/s belt mode behind it:
the 1 mm step cannot be completed faster, whoever computes the voltage.
{chr(10).join(sections)}
**On the default plant the voltage limit bounds what any controller can reach on this step**: the thesis
design's ISE is {rows[0][1]['ise']:.3e} m²·s and no voltage sequence within ±51.94 V does better than
{lb['lower_bound_ise']:.3e}, i.e. {rows[0][1]['ise'] / lb['lower_bound_ise']:.2f}×. Tuned full-state feedback reaches
{rows[0][1]['ise'] / next(r for r in rows if r[0] == 'tuned full-state feedback')[1]['ise']:.2f}× (within
{100 * (next(r for r in rows if r[0] == 'tuned full-state feedback')[1]['ise'] / lb['lower_bound_ise'] - 1):.0f} % of the bound).
The bound ratio grows as the step shrinks (the thesis design is linear, ISE ∝ Δ²; the limited voltage
matters less for small steps):

| step [mm] | thesis ISE [m²·s] | bound ISE [m²·s] | best possible ratio |
|---|---|---|---|
""" + "\n".join(f"| {s['step_m'] * 1e3:g} | {s['thesis_ise']:.3e} | {s['lower_bound_ise']:.3e} | {s['max_ratio']:.2f} |"
                for s in sizes) + f"""

Adam progress (full-state, clipped Adam lr {args.fsf_lr}, from the LQI with generic Bryson
weights {LQR_DEFAULT_WEIGHTS}, overshoot {demo['start']['overshoot_pct']:.1f} %): loss
{hist[0]:.4g} → {hist[min(5, len(hist) - 1)]:.4g} (step 5) → {hist[min(10, len(hist) - 1)]:.4g} (step 10) → best {min(hist):.4g}
in {len(hist)} steps; tuned: ISE {demo['tuned']['ise']:.3e}, overshoot {demo['tuned']['overshoot_pct']:.2f} %.
{robust_txt}{track_txt}"""
    atomic_write_text(args.out, text)
    atomic_write_text(args.json, json.dumps(raw, indent=2) + "\n")
    print(text)


if __name__ == "__main__":
    main()
