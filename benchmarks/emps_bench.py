"""EMPS benchmark: the full measured run, its pass/fail checks, and docs/emps.md.

    python benchmarks/emps_bench.py [--data-dir DIR] [--out docs/emps.md]

Runs the whole study of ``robotau emps`` (IDIM-LS, the published parameters in our closed
loop, output-error fits of the rigid, asym, compliant and two_mass models), times one
output-error fit by the project's Levenberg–Marquardt loop (:func:`identification.solve.run`,
exact forward-mode Jacobian) against scipy ``least_squares`` with 2-point finite differences
on the same closed-loop problem, runs the checks and writes every number it measured into
the markdown report.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from identification import emps as E  # noqa: E402
from robotau_jax._io import atomic_write_text  # noqa: E402
from identification.parametrization import to_free  # noqa: E402
from identification.progress import show_log_messages  # noqa: E402
from robotau_jax.emps_axis import FRACTION, SIGNED, Axis  # noqa: E402

KEYS = ("position", "velocity", "acceleration", "force")
RACE_REPEATS = 3


def scipy_race(est):
    """Same problem (asym model, offset fixed, same start and weights) both ways."""
    idim = E.idim_ls(est, "asym")
    start = {k: v["value"] for k, v in idim["parameters"].items()}
    axis = Axis("asym")
    names = tuple(n for n in axis.names if n != "offset")
    z0 = np.asarray(to_free(names, start, signed=SIGNED, fraction=FRACTION))
    # cold: a fresh problem, so that our time includes compiling the loop's iteration
    t0 = time.perf_counter()
    prob = E.OutputError(est, axis, names, {"offset": 0.0})
    prob.set_scales(z0)
    z, r, J, info = E.fit(prob, z0, 40)
    ours_cold = time.perf_counter() - t0
    # warm: three alternating runs each, the medians (a shared machine's load hits both alike)
    warm, runs = [], []
    for _ in range(RACE_REPEATS):
        t0 = time.perf_counter()
        z, r, J, info = E.fit(prob, z0, 40)
        warm.append(time.perf_counter() - t0)
        # scipy gets the already compiled residual: it pays only for its simulations
        runs.append(E.scipy_comparison(prob, z0, warm[-1]))
    ours_warm = float(np.median(warm))
    sc = sorted(runs, key=lambda x: x["scipy_wall_s"])[len(runs) // 2]
    sc = dict(sc, ours_wall_s=ours_warm, ratio=sc["scipy_wall_s"] / ours_warm,
              ours_warm_runs_s=warm, scipy_runs_s=[x["scipy_wall_s"] for x in runs])
    return {"ours_cold_s": ours_cold, "ours_warm_s": ours_warm, "ours_cost": info["cost"],
            "ours_iterations": info["iterations"], "ours_nfev": info["n_fev"],
            "ours_njev": info["n_jev"], "ours_converged": info["converged"], **sc,
            "ratio_vs_cold": sc["scipy_wall_s"] / ours_cold,
            "ours_over_scipy": ours_warm / sc["scipy_wall_s"],
            "ours_cold_over_scipy": ours_cold / sc["scipy_wall_s"]}


def fmt_e(e):
    return " | ".join(f"{e[k]:.4f}" if k == "position" else f"{e[k]:.3f}" for k in KEYS)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data-dir", default=str(E.default_data_dir()))
    ap.add_argument("--out", default=str(ROOT / "docs" / "emps.md"))
    a = ap.parse_args(argv)
    show_log_messages()
    d = Path(a.data_dir)
    est = E.load_emps(d / "DATA_EMPS.mat")
    val = E.load_emps(d / "DATA_EMPS_PULSES.mat", require_pulses=True)

    t0 = time.perf_counter()
    study = E.run_study(est, val, models=("rigid", "asym", "compliant", "two_mass"))
    study_s = time.perf_counter() - t0
    # the two-mass fit drives the encoder-side mass towards 0, where its mode is stiff:
    # re-simulate it with 4× the substeps to show how much of its fit is integration error
    tm = {k: v["value"] for k, v in study["models"]["two_mass"]["parameters"].items()}
    tm40 = E.evaluate(est, val, Axis("two_mass", n_sub=40), tm)
    # what limits the benchmark's acceleration metric: the compliant model's own raw q̈
    # against its own position put through the measurement pipeline (filtfilt + differences)
    cp = {k: v["value"] for k, v in study["models"]["compliant"]["parameters"].items()}
    s_val = E.simulate_params(val, Axis("compliant"), cp)
    a_pipe = np.gradient(np.gradient(E.butter_filtfilt(s_val["q"]), val.dt), val.dt)
    m = E.measured_derivatives(val)[2]
    sl = slice(E.BORDER, val.n - E.BORDER)
    filter_floor = float(100 * np.linalg.norm(s_val["a"][sl] - a_pipe[sl]) / np.linalg.norm(m[sl]))
    E.log("scipy least_squares race")
    race = scipy_race(est)

    pub, idim, best = study["published"], study["idim_ls"], study["best"]
    comp = study["models"]["compliant"]
    checks = {
        "IDIM-LS within 0.3 % of published M, Fv, Fc": all(
            abs(idim["parameters"][k]["value"] - E.PUBLISHED["parameters"][k][0])
            / E.PUBLISHED["parameters"][k][0] < 0.003 for k in ("M", "Fv", "Fc")),
        "published parameters in our loop (benchmark clock) within ×1.5 of published errors": all(
            v / 1.5 < pub["benchmark_clock"][w][k] < 1.5 * v
            for w in ("estimation", "validation") for k, v in E.PUBLISHED[w].items()),
        "best: validation force < 8.94 % and < published in our loop": (
            best["validation"]["force"] < 8.94 and best["validation"]["force"] < pub["validation"]["force"]),
        "best: validation velocity < 0.479 %": best["validation"]["velocity"] < 0.479,
        "compliant: validation acceleration < 12 % (benchmark definition, raw model q̈)":
            comp["validation"]["acceleration"] < 12.0,
        "compliant: validation acceleration < 12 % (like-for-like)":
            comp["validation"]["acceleration_filtered"] < 12.0,
    }

    L = ["# EMPS: identifying a real servo axis", "",
         "Measured by `benchmarks/emps_bench.py` (command below) on "
         f"{platform.machine()}, {platform.python_version()}, CPU; the whole study took "
         f"{study_s:.0f} s, the scipy race {sum(race['scipy_runs_s']) + race['ours_cold_s'] + sum(race['ours_warm_runs_s']):.0f} s.",
         "", "    python benchmarks/emps_bench.py", "",
         "The same study without two_mass and the race: `robotau emps --json [--plot DIR]`.", "",
         "## IDIM-LS against the published estimates", "",
         "| parameter | ours | σ | published | σ | Δ [%] |", "|---|---|---|---|---|---|"]
    for k, (v, s) in E.PUBLISHED["parameters"].items():
        o = idim["parameters"][k]
        L.append(f"| {k} | {o['value']:.4f} | {o['std']:.4f} | {v:.4f} | {s:.4f} | {100 * (o['value'] - v) / abs(v):+.3f} |")
    L += ["", f"Condition number {idim['cond']:.2f} (published {E.PUBLISHED['cond']}); inverse-model force "
          f"error {idim['inverse_model_force_error']['estimation']:.2f} % direct, "
          f"{idim['inverse_model_force_error']['validation']:.2f} % on the pulses file (published 4.08 %, 5.98 %).",
          "", "## Closed-loop simulation errors [%] (position | velocity | acceleration | force)", "",
          "| model | est. position | est. velocity | est. acceleration | est. force | val. position | val. velocity | val. acceleration | val. force | acc. like-for-like est / val |", "|---|---|---|---|---|---|---|---|---|---|",
          f"| published (paper) | {fmt_e(E.PUBLISHED['estimation'])} | {fmt_e(E.PUBLISHED['validation'])} | – |",
          f"| published, our loop on the benchmark clock | {fmt_e(pub['benchmark_clock']['estimation'])} | "
          f"{fmt_e(pub['benchmark_clock']['validation'])} | – |"]
    for name, R in [("published, our loop", pub), ("IDIM-LS (ours), our loop", idim)] + \
            [(f"OE {k}", R) for k, R in study["models"].items()]:
        L.append(f"| {name} | {fmt_e(R['estimation'])} | {fmt_e(R['validation'])} | "
                 f"{R['estimation']['acceleration_filtered']:.2f} / {R['validation']['acceleration_filtered']:.2f} |")
    L.append(f"| OE two_mass re-simulated with 40 substeps | {fmt_e(tm40['estimation'])} | {fmt_e(tm40['validation'])} | "
             f"{tm40['estimation']['acceleration_filtered']:.2f} / {tm40['validation']['acceleration_filtered']:.2f} |")
    L += ["", "Substep check (estimation force error re-simulated with 4× the substeps): " + ", ".join(
          f"{k} {R['estimation']['force']:.3f} → {R['substep_check']['force_4x_substeps']:.3f}"
          + ("" if R["substep_check"]["converged"] else " (not converged: excluded from best)")
          for k, R in study["models"].items()) + ".",
          "", f"Best model (lowest estimation force error among the converged; the validation file "
          f"plays no part in the choice): **{best['model']}**.", "", "## Identified parameters (σ: Gauss–Newton, residual variance)", ""]
    for name, R in study["models"].items():
        ps = ", ".join(f"{k} = {p['value']:.6g}" + (" (fixed)" if p.get("fixed") else f" ± {p['std']:.2g}")
                       for k, p in R["parameters"].items())
        f = R["fit"]
        cap = "" if f["converged"] else ", stopped by the step limit before the stop rule"
        L.append(f"- **{name}** ({f['iterations']} LM iterations over both fits{cap}, {f['wall_s']:.1f} s): {ps}")
    L += ["", "## Acceleration: what limits it", "",
          f"The compliant model reaches {comp['validation']['acceleration']:.2f} % on the validation file with the "
          "benchmark's definition (raw model q̈ against the measured q̈), against 19.8 % published. "
          "The limit is the metric itself: the measured q̈ is a 100 Hz zero-phase "
          "Butterworth-filtered double difference, and each 5 V pulse is a 176 N force step whose q̈ step the "
          "filter rounds off. The compliant model's raw q̈ differs from its *own* position put through that "
          f"same pipeline by {filter_floor:.2f} % (of the measured norm): an exact model could not go much below. "
          "Compared like for like (simulated position through the measurement's pipeline) the compliant model "
          f"reaches {comp['validation']['acceleration_filtered']:.2f} % on validation "
          f"(rigid asym {study['models']['asym']['validation']['acceleration_filtered']:.2f} %)."]
    sep = study["separability"]
    L += ["", "## What the data cannot separate", "",
          f"- IDIM-LS with Fv±, Fc± *and* an offset: condition number {sep['idim_asym_with_offset_cond']:.3g}: "
          "the Coulomb columns [q̇>0] and −[q̇<0] differ by the constant (offset) column wherever "
          "the axis moves, and the EMPS reference never stands still (|q̇_ref| < 0.1 mm/s on 0.03 % "
          "of the samples).",
          f"- Output error, asym model with the offset free: condition number {sep['oe_asym_with_offset']['cond']:.1f}, "
          "correlations " + ", ".join(f"{c['a']}/{c['b']} {c['correlation']:+.4f}" for c in sep["oe_asym_with_offset"]["correlated"]) + ".",
          f"- Handling: {sep['handling']}.",
          ]
    for name, R in study["models"].items():
        c = R["separability"]["correlated"]
        if c:
            L.append(f"- {name}: " + ", ".join(f"{x['a']}/{x['b']} {x['correlation']:+.4f}" for x in c)
                     + f" (cond {R['separability']['cond']:.1f}).")
    L += ["", "## Wall time against scipy `least_squares` (finite differences)", "",
          "Same closed-loop output-error problem (asym model, 5 parameters, same start, same weights, "
          "jitted residual for both):", "",
          f"- ours, the Levenberg–Marquardt loop of `identification.solve` on the forward-mode Jacobian "
          f"(one fit, stop tolerance `identification.emps.FIT_FTOL`): {race['ours_cold_s']:.2f} s including "
          f"compilation, {race['ours_warm_s']:.2f} s warm (median of {RACE_REPEATS} runs alternating with scipy's: "
          + ", ".join(f"{x:.2f}" for x in race["ours_warm_runs_s"]) + f" s; {race['ours_iterations']} iterations; {race['ours_njev']} "
          f"evaluations of the residual with its Jacobian and {race['ours_nfev']} of the residual alone), "
          f"cost {race['ours_cost']:.6g};",
          f"- scipy `least_squares(method='lm', jac='2-point')`: {race['scipy_wall_s']:.2f} s (median: "
          + ", ".join(f"{x:.2f}" for x in race["scipy_runs_s"]) + " s), "
          f"{race['scipy_nfev']} residual evaluations, cost {race['scipy_cost']:.6g};",
          f"- wall time ours / scipy: {race['ours_over_scipy']:.2f} (warm), {race['ours_cold_over_scipy']:.2f} "
          "(ours cold).", "",
          "## Checks", ""]
    for k, ok in checks.items():
        L.append(f"- {'PASS' if ok else 'FAIL'}: {k}")
    L.append("")
    text = "\n".join(L)
    atomic_write_text(a.out, text)
    print(text)
    print(json.dumps({"checks": checks, "race": race}, default=float), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
