"""Identification from random starts, measured; writes docs/identification.md.

    python benchmarks/identification_starts.py [--starts 20] [--seed 2027] [--max-iter 120]

1. A fresh noisy synthetic recording (``robotau record`` defaults, seed ``--seed``, one not
   used while developing) of the shipped true parameters ``data/robotau_synthetic_01_true_params.json``.
2. ``--starts`` initial guesses, each of the 24 base parameters drawn log-uniformly within a
   factor 3 of the truth; each start is a separate identification (its prior is centred on
   its own guess, not on the truth), run one after the other with one compiled solver.
3. Per start, from its own Gauss–Newton covariance and SVD: which groups are identifiable
   (relative std < 0.5 %), and whether every one of them is within 2 % of the truth and within
   ±3 of its own σ. Reported: the fraction of the starts that pass.
4. Wall time of one start, our Levenberg–Marquardt (forward-mode Jacobian) against
   ``scipy.optimize.least_squares`` (trf, 2-point finite-difference Jacobian) on the same
   residuals with the same simulation tolerances, from the same start.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
jax.config.update("jax_enable_x64", True)

from identification import identify as idf  # noqa: E402
from identification import solve  # noqa: E402
from identification.parametrization import BASE_GROUPS_UNKNOWN, group_name  # noqa: E402
from identification.statistics import covariance, identifiability  # noqa: E402
from identification.progress import log, show_log_messages  # noqa: E402
from identification.recording import load_recording, save_recording  # noqa: E402
from identification.synthesis import RecordOptions, synthesize  # noqa: E402
from robotau_jax.params import load_params  # noqa: E402

TRUTH = ROOT / "data" / "robotau_synthetic_01_true_params.json"




def main(argv=None):
    show_log_messages()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--starts", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2027, help="recording seed (not used in development)")
    ap.add_argument("--start-seed", type=int, default=11)
    ap.add_argument("--max-iter", type=int, default=120)
    ap.add_argument("--scipy-max-nfev", type=int, default=5000)
    ap.add_argument("--scipy-budget-s", type=float, default=900.0,
                    help="wall-time budget of the scipy run (its ratio is then a lower bound)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "identification.md"))
    ap.add_argument("--json-out", default=str(ROOT / "benchmarks" / "identification_starts.json"))
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--skip-scipy", action="store_true")
    ap.add_argument("--diff-step", type=float, default=1e-4,
                    help="scipy's relative finite-difference step in log space (its default, ~1.5e-8, "
                         "differences the adaptive solver's noise)")
    ap.add_argument("--range", metavar="A:B", default=None,
                    help="only identify starts A..B-1 (several processes can share --workdir, "
                         "one per core); the run that finds every start done writes the report")
    ap.add_argument("--from-json", action="store_true",
                    help="only rewrite --out from the numbers already measured in --json-out")
    args = ap.parse_args(argv)
    try:
        lo, hi = (int(v) for v in args.range.split(":")) if args.range else (0, args.starts)
    except ValueError:
        ap.error(f"--range {args.range!r}: expected A:B, two integers (starts A..B-1)")
    if args.from_json:
        out = json.loads(Path(args.json_out).read_text())
        write_markdown(Path(args.out), out, [group_name(g) for g in BASE_GROUPS_UNKNOWN])
        return
    cmd = "python benchmarks/identification_starts.py " + " ".join(argv if argv is not None else sys.argv[1:])

    work = Path(args.workdir or tempfile.mkdtemp(prefix="robotau_starts_"))
    work.mkdir(parents=True, exist_ok=True)
    truth = load_params(TRUTH)
    t0 = time.perf_counter()
    rec_path = work / "starts_recording.csv"
    if not rec_path.exists():
        cols, meta = synthesize(truth, seed=args.seed, opts=RecordOptions(
            notes=f"identification-starts recording, seed {args.seed}"), progress=lambda e: log(f"record: {e}"))
        save_recording(rec_path, cols, meta)
    t_record = time.perf_counter() - t0
    rec = load_recording(rec_path)
    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    prob = idf.Problem(rec, truth, groups)          # truth only fixes the log-scale origin g0
    P = prob.P
    rng = np.random.default_rng(args.start_seed)
    Z0 = rng.uniform(-math.log(3.0), math.log(3.0), size=(args.starts, P))
    log(f"recording {rec_path} ({rec.n} samples, {rec.duration:g} s); {args.starts} starts, {P} groups")

    # One start at a time (on CPU a vmapped batch waits for its slowest member at every
    # step); the compiled solver is shared. Each finished start is kept in the work directory,
    # so an interrupted benchmark continues where it stopped, and processes given disjoint
    # --range share the work (one per core).

    def start_file(i):
        return work / f"start_{i:03d}.json"

    for i in range(lo, min(hi, args.starts)):
        if start_file(i).exists():
            continue
        run = solve.run(prob, Z0[i:i + 1], optimizer="lm", max_iter=args.max_iter,
                       lr=0.05, checkpoint=work / f"start_{i}.ckpt.npz", resume=True, progress=True,
                       callback=None, fingerprint=prob.fingerprint(extra=("start", i, Z0[i].tolist())),
                       prior_center=Z0[i:i + 1])
        t1 = time.perf_counter() - run["elapsed"]   # a resumed start counts its earlier iterations too
        z = run["Z"][0]
        _, r, J = idf.best_fit(prob, run, 0)
        st = covariance(J, r)
        ident, unid = identifiability(prob.names, groups, st)
        ratio = np.exp(z)                          # estimate / truth
        rows = {}
        ok = True
        for k, n in enumerate(prob.names):
            if n not in ident:
                continue
            rel = float(st["std"][k])
            err = float(ratio[k] - 1.0)
            within2 = abs(err) < 0.02
            within3s = abs(err) <= 3.0 * rel * ratio[k]
            ok &= within2 and within3s
            rows[n] = {"err_pct": 100 * err, "std_pct": 100 * rel, "z": err / (rel * ratio[k]),
                       "within_2pct": bool(within2), "within_3sigma": bool(within3s)}
        wall = time.perf_counter() - t1
        entry = {"start": i, "pass": bool(ok), "identifiable": ident, "groups": rows,
                 "unidentifiable": [u["names"] for u in unid],
                 "cost": float(0.5 * r @ r), "sigma_hat": math.sqrt(st["sigma2"]),
                 "converged": bool(run["done_at"][0] >= 0),
                 "iterations": int(run["done_at"][0]) if run["done_at"][0] >= 0 else int(run["iterations"]),
                 "initial_factor_range": [float(np.exp(Z0[i]).min()), float(np.exp(Z0[i]).max())],
                 "wall_s": wall, "z": [float(v) for v in z],
                 "std_rel": [float(v) for v in st["std"]]}
        tmp = start_file(i).with_suffix(".tmp")
        tmp.write_text(json.dumps(entry))
        tmp.replace(start_file(i))
        log(f"start {i}: pass={ok} identifiable={ident} cost={0.5 * r @ r:.1f} wall={wall:.0f} s")
    missing = [i for i in range(args.starts) if not start_file(i).exists()]
    if missing:
        log(f"starts {missing} not done yet; the report is written once every start is")
        return
    per_start = [json.loads(start_file(i).read_text()) for i in range(args.starts)]
    t_multi = sum(s["wall_s"] for s in per_start)
    n_pass = sum(s["pass"] for s in per_start)

    scipy_res = None
    if not args.skip_scipy:
        scipy_res = compare_scipy(prob, Z0[0], args.max_iter, args.scipy_max_nfev, args.diff_step,
                                  args.scipy_budget_s)

    out = {"command": cmd, "recording": {"path": str(rec_path), "seed": args.seed, "n": rec.n,
                                         "duration_s": rec.duration, "record_wall_s": t_record},
           "starts": args.starts, "passed": n_pass, "pass_fraction": n_pass / args.starts,
           "multistart_wall_s": t_multi, "per_start": per_start, "scipy": scipy_res,
           "machine": f"{platform.machine()}, {__import__('os').cpu_count()} CPU cores, jax {jax.__version__}"}
    Path(args.json_out).write_text(json.dumps(out, indent=1) + "\n")
    write_markdown(Path(args.out), out, prob.names)
    log(f"passed {n_pass}/{args.starts}; wrote {args.out}")


def compare_scipy(prob, z0, max_iter, max_nfev, diff_step, budget_s):
    """One start, both solvers, same residuals (data + the same weak prior), same tolerances.

    scipy runs with tight tolerances (1e-12) until ``max_nfev`` or ``budget_s``, so that its
    default ``xtol`` stop on a stalled finite-difference step does not pass for convergence;
    what is compared is the wall time to reach our final data cost plus 1 (½χ², i.e. within
    about one σ of our optimum), and each solver's final cost.
    """
    from scipy.optimize import least_squares

    z0 = np.asarray(z0)
    w = 1.0 / solve.PRIOR_SIGMA
    f = jax.jit(lambda z: jnp.concatenate([prob.residual(z, forward=False), w * (z - jnp.asarray(z0))]))
    f(jnp.asarray(z0)).block_until_ready()      # both compiled before timing (ours: by the runs from random starts)
    solve.compiled_solver(prob, "lm", 0.05, w, starts=1)
    t = time.perf_counter()
    ours = solve.run(prob, z0[None, :], optimizer="lm", max_iter=max_iter, lr=0.05,
                    checkpoint=None, resume=False, progress=True, callback=None, fingerprint="scipy-cmp",
                    prior_center=z0[None, :])
    t_ours = time.perf_counter() - t
    z_ours = ours["Z"][0]
    ours_cost = float(0.5 * np.sum(np.asarray(prob.primal_residual(z_ours)) ** 2))
    target = ours_cost + 1.0

    class Budget(Exception):
        pass

    track = {"nfev": 0, "best": math.inf, "t_reach": None, "best_z": z0}
    t = time.perf_counter()

    def fun(z):
        track["nfev"] += 1
        if time.perf_counter() - t > budget_s:
            raise Budget
        r = np.asarray(f(jnp.asarray(z)))
        c = 0.5 * float(r[:prob.m] @ r[:prob.m])
        if c < track["best"]:
            track["best"], track["best_z"] = c, np.array(z)
        if track["t_reach"] is None and c <= target:
            track["t_reach"] = time.perf_counter() - t
        return r

    status, message, njev = None, "", 0
    try:
        res = least_squares(fun, z0, jac="2-point", method="trf", max_nfev=max_nfev, x_scale=1.0,
                            diff_step=diff_step, xtol=1e-12, ftol=1e-12, gtol=1e-12)
        status, message, njev = int(res.status), res.message, int(res.njev or 0)
    except Budget:
        status, message = -10, f"stopped at the {budget_s:g} s budget"
    t_scipy = time.perf_counter() - t
    t_reach = track["t_reach"]
    return {"ours_wall_s": t_ours, "ours_iterations": int(ours["iterations"]), "ours_cost": ours_cost,
            "ours_converged": bool(ours["done_at"][0] >= 0), "target_cost": target,
            "scipy_wall_s": t_scipy, "scipy_nfev": int(track["nfev"]), "scipy_njev": njev,
            "scipy_cost": float(track["best"]), "scipy_status": status, "scipy_message": message,
            "scipy_time_to_target_s": t_reach, "budget_s": budget_s,
            "ratio_scipy_over_ours": (t_reach if t_reach is not None else t_scipy) / t_ours,
            "ratio_is_lower_bound": t_reach is None, "diff_step": diff_step,
            "max_abs_log_diff": float(np.max(np.abs(track["best_z"] - z_ours)))}


METHOD = """\
`robotau identify REC.csv --out RESULT.json` (code: `identification/identify.py`,
`identification/recording.py`; format: `data/README.md`).

**Closed loop, DIDIM-style, not multiple shooting.** The arm is recorded under PID on the
motor encoders; the axes have free integrators and gravity pulls z, so replaying the
recorded voltages open loop drifts away within a second. We simulate the recorded
controller (gains, feed-forward, anti-windup and voltage limit from the sidecar) in the loop
with the model, driven by the recorded references, as DIDIM (Gautier et al.) does: the
simulation stays next to the recording for its whole length because the same feedback holds
both, the voltages become an output to fit, and there are no shooting-node states to
estimate (multiple shooting would add 18 unknown states per node, and the continuity
constraints, for the same information). The run starts at rest in equilibrium (encoders at
the first reference sample, the z belts stretched by m2·g, a function of the unknown
stiffnesses).

**Residuals**: simulated − measured motor encoders, link positions and logged voltages at
every sample, each over its noise σ (quantization step/√12, the ADC noise). **Parameters**:
the 24 base parameters of the 33 unknowns (per drive Jm+Jp1, Jp2+Jp3, Jp4, cm+c1, c2, c3, KT1,
KT2; a sum keeps the split of the initial guess), as z = log(value/initial). **Solver**:
Levenberg–Marquardt with geodesic acceleration (`identification/lm.py`: each step bent along
the cost's curved valley by the second directional derivative of the residuals, from one
extra residual evaluation) on the forward-mode Jacobian of the
sample-aligned fixed-step replay (RK4, `identification.replay.closed_loop_fixed`), a
weak log-normal prior (σ = 1 in log, a factor e) centred on the initial guess so directions
the data do not determine stay put instead of wandering into stiff corners; optax Adam
(reverse mode) with `--optimizer optax`. Multi-start: `--starts` guesses perturbed by
`--spread`, vmapped, the lowest cost wins. Converged when the Gauss–Newton decrement
½gᵀH⁻¹g at the last Jacobian is below 0.005·σ̂² (the minimum of the local quadratic model
within 0.1σ, jointly), or when the cost fell by less than 0.05·σ̂² over 6 iterations with the
last LM step accepted, or when no log-parameter moved by more than 1e-6 over 6 iterations
(noiseless data, where σ̂² itself keeps shrinking); the default cap is 150 iterations. **Uncertainty**: Gauss–Newton covariance of the data
residuals at the optimum, σ̂²(JᵀJ)⁺ with σ̂² = ‖r‖²/(m − P). **Identifiable**: relative σ
below 0.5 %; every singular direction of the scaled Jacobian whose σ̂/sᵢ exceeds 0.5 % is
reported with its dominant parameters (the groups the data cannot separate), as are the
structural sums.
"""


def write_markdown(path: Path, out: dict, names):
    lines = ["# Identification of the unknown drive parameters", "", *METHOD.splitlines(), "",
             "# Identification from random starts (measured)", "",
             "Generated by `benchmarks/identification_starts.py`; every number below comes from the run it "
             "describes. Command:", "", "```", out["command"], "```", "",
             f"Machine: {out['machine']}.", "",
             "## Recovery from starts off by up to a factor 3", "",
             f"Recording: a fresh noisy synthetic recording (seed {out['recording']['seed']}, "
             f"{out['recording']['n']} samples, {out['recording']['duration_s']:g} s, not used while developing) "
             "of `data/robotau_synthetic_01_true_params.json`. Each start draws every one of the 24 base "
             "parameters log-uniformly within ×[1/3, 3] of the truth and is identified on its own "
             "(its weak prior is centred on its own guess). A start passes when every group its own "
             "analysis calls identifiable (relative σ < 0.5 %) is within 2 % of the truth and within ±3σ.", "",
             f"**Passed: {out['passed']}/{out['starts']} starts ({100 * out['pass_fraction']:.0f} %).** "
             f"Wall time of the {out['starts']} identifications (sum over starts): "
             f"{out['multistart_wall_s']:.0f} s.", *([out["run_notes"], ""] if out.get("run_notes") else [])]
    # per group summary
    lines += ["| group | identifiable in | max abs error % | max abs error/σ | median σ % |", "|---|---|---|---|---|"]
    for n in names:
        rows = [s["groups"][n] for s in out["per_start"] if n in s["groups"]]
        if not rows:
            lines.append(f"| {n} | 0/{out['starts']} | – | – | – |")
            continue
        lines.append(f"| {n} | {len(rows)}/{out['starts']} | {max(abs(r['err_pct']) for r in rows):.3f} | "
                     f"{max(abs(r['z']) for r in rows):.2f} | {np.median([r['std_pct'] for r in rows]):.3f} |")
    lines += ["", "| start | pass | converged | iterations | cost | σ̂ | initial factors |", "|---|---|---|---|---|---|---|"]
    for s in out["per_start"]:
        lo, hi = s["initial_factor_range"]
        lines.append(f"| {s['start']} | {'yes' if s['pass'] else 'NO'} | {s['converged']} | {s['iterations']} | "
                     f"{s['cost']:.1f} | {s['sigma_hat']:.4f} | {lo:.2f}–{hi:.2f} |")
    sc = out.get("scipy")
    if sc:
        reach = sc.get("scipy_time_to_target_s")
        lines += ["", "## Wall time against scipy.optimize.least_squares", "",
                  "One start (start 0), the same residuals (data + the same weak prior) and the same "
                  "simulation (the fixed-step replay). Ours: Levenberg–Marquardt with the "
                  "forward-mode Jacobian, our convergence test; scipy: `least_squares(method='trf', "
                  f"jac='2-point', diff_step={sc.get('diff_step')}, xtol=ftol=gtol=1e-12)` on the jitted residual, "
                  f"until it stops or {sc.get('budget_s', 0):g} s. Compared: the time to reach our final data cost "
                  f"+ 1 (½χ² = {sc['target_cost']:.1f}, about one σ from our optimum). Compile times excluded.", "",
                  "| | wall s | to reach ½χ² ≤ target [s] | iterations / evaluations | best data cost |",
                  "|---|---|---|---|---|",
                  f"| our LM | {sc['ours_wall_s']:.1f} | {sc['ours_wall_s']:.1f} | {sc['ours_iterations']} iterations | {sc['ours_cost']:.2f} |",
                  f"| scipy least_squares | {sc['scipy_wall_s']:.1f} | {'not reached' if reach is None else f'{reach:.1f}'} | "
                  f"{sc['scipy_nfev']} evaluations | {sc['scipy_cost']:.2f} |", "",
                  f"**Ratio scipy / ours: {'≥ ' if sc.get('ratio_is_lower_bound') else ''}"
                  f"{sc['ratio_scipy_over_ours']:.2f}** (one run). scipy stopped with status "
                  f"{sc['scipy_status']}: {sc['scipy_message']}; largest |Δ log p| between its best point and ours "
                  f"{sc['max_abs_log_diff']:.3g}."]
        if sc.get("earlier"):
            lines += ["", sc["earlier"]]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
