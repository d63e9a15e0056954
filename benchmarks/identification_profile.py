"""Where an identification iteration's time goes, on the shipped recording from the demo's start.

    python benchmarks/identification_profile.py [--json-out benchmarks/identification_profile.json]

Measures, in one process: building the problem (recording checks, replay setup, the substep
count from the closed loop's eigenvalues), compiling the Levenberg–Marquardt iteration, one
iteration, and its parts (the residuals alone; residuals and the 24 Jacobian columns by
forward mode), against the same Jacobian through diffrax's adaptive Tsit5 at rtol 1e-8 (the
integrator of record) and through diffrax with constant steps; then the whole `identify` run, and how far its answer is from the objective's minimum (found
independently by scipy's trust-region least squares from the answer; shifts in standard
deviations).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from identification import lm, solve  # noqa: E402
from identification.identify import Problem, identify  # noqa: E402
from identification.parametrization import BASE_GROUPS_UNKNOWN, parse_estimate  # noqa: E402
from identification.recording import load_recording  # noqa: E402
from identification.statistics import REL_STD_MAX, covariance  # noqa: E402
from robotau_jax.params import load_params  # noqa: E402

REC = ROOT / "data" / "robotau_synthetic_01.csv"
TRUTH = ROOT / "data" / "robotau_synthetic_01_true_params.json"


def demo_start():
    truth = load_params(TRUTH)
    rng = np.random.default_rng(0)
    f = np.exp(rng.uniform(-math.log(2.0), math.log(2.0), len(BASE_GROUPS_UNKNOWN)))
    return truth.replace(**{n: getattr(truth, n) * fk for g, fk in zip(BASE_GROUPS_UNKNOWN, f)
                            for n in g})


def timed(fn, *args, repeat: int = 3):
    """(first call incl. compilation, best of ``repeat`` further calls) in seconds."""
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    best = math.inf
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return first, best


def reference_minimum(prob: Problem, z_start: np.ndarray) -> dict:
    """The objective's minimum found independently: scipy's trust-region least squares
    (``method="trf"``, exact Jacobian, tolerances 1e-15) on the same residuals and prior from
    ``z_start``, and the standard deviations of the covariance there."""
    from scipy.optimize import least_squares

    def fn(z):
        return jnp.concatenate([prob.residual(z, forward=True), z])
    fun = jax.jit(fn)
    jac = jax.jit(jax.jacfwd(fn))
    sol = least_squares(lambda z: np.asarray(fun(jnp.asarray(z))),
                        z_start, jac=lambda z: np.asarray(jac(jnp.asarray(z))), method="trf",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=400)
    r = np.asarray(fun(jnp.asarray(sol.x)))[:prob.m]
    st = covariance(np.asarray(jac(jnp.asarray(sol.x)))[:prob.m], r)
    return {"z": sol.x, "std": st["std"], "cost": 0.5 * float(r @ r), "nfev": int(sol.nfev),
            "status": int(sol.status)}


def shifts(z: np.ndarray, ref: dict) -> dict:
    """``|z − z_min|`` in standard deviations: the largest over the identifiable groups and
    over every group with a finite σ."""
    shift = np.abs(z - ref["z"]) / ref["std"]
    ident = ref["std"] < REL_STD_MAX
    return {"largest_shift_identifiable_sigma": float(np.max(shift[ident])),
            "largest_shift_sigma": float(np.max(shift[np.isfinite(shift)]))}


def plain_levenberg(prob: Problem, max_iter: int = 400) -> dict:
    """The same fit by Levenberg–Marquardt without the geodesic acceleration (``lm``'s damping,
    Nielsen's update, the Jacobian kept after a rejected step), stopped by the same rule:
    what the acceleration saves."""
    def fn(z, a):
        return jnp.concatenate([prob.residual(z, forward=True), z])
    rj = jax.jit(lambda z: lm.residual_and_jacobian(fn, z, None))
    f = jax.jit(lambda z: fn(z, None))
    z = np.zeros(prob.P)
    lam, nu, rejections, step = lm.LAMBDA0, 2.0, 0, math.inf
    r, J = (np.asarray(x) for x in rj(jnp.asarray(z)))
    hist_loss, hist_z = [np.array([0.5 * float(r[:prob.m] @ r[:prob.m])])], [z[None].copy()]
    t = time.perf_counter()
    it = 0
    while it < max_iter:
        g, H = J.T @ r, J.T @ J
        dec = float(lm.decrement(jnp.asarray(g), jnp.asarray(H)))
        delta = np.linalg.solve(H + lam * np.max(np.diag(H)) * np.eye(z.size), -g)
        r_try = np.asarray(f(jnp.asarray(z + delta)))
        predicted = -(g @ delta + 0.5 * delta @ H @ delta)
        rho = (0.5 * r @ r - 0.5 * r_try @ r_try) / (predicted if predicted > 0 else math.inf)
        ok = bool(np.isfinite(r_try @ r_try) and rho > lm.RHO_MIN)
        if ok:
            lam, nu, rejections = lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 2.0, 0
            z = z + delta
            r, J = (np.asarray(x) for x in rj(jnp.asarray(z)))
        else:
            lam, nu, rejections = lam * nu, 2.0 * nu, rejections + 1
        lam = min(max(lam, lm.LAMBDA_RANGE[0]), lm.LAMBDA_RANGE[1])
        step = float(np.max(np.abs(delta)))
        it += 1
        hist_loss.append(np.array([0.5 * float(r[:prob.m] @ r[:prob.m])]))
        done = solve.converged(hist_loss, hist_z, z[None], np.array([ok]), np.array([step]),
                               np.array([rejections]), prob.m, "lm", decrement=np.array([dec]))
        hist_z.append(z[None].copy())
        if bool(done[0]):
            break
    return {"iterations": it, "converged": it < max_iter, "cost": float(hist_loss[-1][0]),
            "loop_s": time.perf_counter() - t, "z": z}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json-out", default=str(ROOT / "benchmarks" / "identification_profile.json"))
    ap.add_argument("--save-start", metavar="P.json",
                    help="only write the demo's start as a parameter file (for `robotau identify "
                         "--init`) and stop")
    ap.add_argument("--plain-levenberg", action="store_true",
                    help="also fit without the geodesic acceleration (a few minutes more)")
    args = ap.parse_args(argv)
    p0 = demo_start()
    if args.save_start:
        from robotau_jax.params import save_params

        save_params(p0, args.save_start)
        return 0
    rec = load_recording(REC)
    res: dict = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
                 "command": "python benchmarks/identification_profile.py"}
    t = time.perf_counter()
    prob = Problem(rec, p0, parse_estimate("unknown"))
    res["problem_s"] = time.perf_counter() - t
    res["substeps"] = prob.n_sub
    z = jnp.zeros(prob.P)

    def fn(zz, a):
        return jnp.concatenate([prob.residual(zz), zz])

    res["residual_s"] = timed(jax.jit(lambda zz: fn(zz, None)), z)
    res["residual_and_jacobian_s"] = timed(jax.jit(lambda zz: lm.residual_and_jacobian(fn, zz, None)), z)
    step = jax.jit(lambda zz, s: lm.step(fn, zz, s, None))
    res["lm_iteration_s"] = timed(step, z, lm.init(z))
    # the fixed-step replay's own error: residuals against 60 substeps per sample, at the truth
    truth = load_params(TRUTH)
    fine = np.asarray(Problem(rec, truth, prob.groups, n_sub=60).primal_residual(z))
    chosen = Problem(rec, truth, prob.groups)
    d = np.asarray(chosen.primal_residual(z)) - fine
    res["replay_error_in_sigma"] = {"substeps": chosen.n_sub, "max": float(np.max(np.abs(d))),
                                    "rms": float(np.sqrt(np.mean(d ** 2))),
                                    # a bound on the estimates' shift, jointly in σ units: ‖Δr‖
                                    "estimate_shift_bound": float(np.linalg.norm(d))}
    adaptive = Problem(rec, p0, prob.groups, rtol=1e-8, atol=1e-10)
    res["adaptive_diffrax_jacobian_s"] = timed(lambda zz: adaptive.jacobian(zz), z, repeat=1)
    t = time.perf_counter()
    out = identify(REC, estimate="unknown", init=p0, n_starts=1, progress=False)
    res["identify"] = {"total_s": time.perf_counter() - t, "iterations": out["iterations"],
                       "converged": out["converged"], "cost": out["fit"]["cost"],
                       "optimizer_s": out["optimizer_wall_time_s"]}
    z_hat = np.log(np.asarray(out["starts"][out["best_start"]]["values"]) / prob.g0)
    ref = reference_minimum(prob, z_hat)
    res["answer_vs_minimum"] = {
        "reference": "scipy.optimize.least_squares(method='trf', exact Jacobian, "
                     "xtol=ftol=gtol=1e-15) from the answer",
        "reference_evaluations": ref["nfev"], "reference_status": ref["status"],
        "cost": float(out["fit"]["cost"]), "cost_at_minimum": ref["cost"],
        "identifiable": [n for n, e in zip(prob.names, ref["std"]) if e < REL_STD_MAX],
        **shifts(z_hat, ref)}
    if args.plain_levenberg:
        plain = plain_levenberg(prob)
        z_plain = plain.pop("z")
        res["plain_levenberg"] = {**plain, **shifts(z_plain, ref)}
        res["command"] += " --plain-levenberg"
    print(json.dumps(res, indent=2))
    Path(args.json_out).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
