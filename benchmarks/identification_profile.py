"""Where an identification iteration's time goes, on the shipped recording from the demo's start.

    python benchmarks/identification_profile.py [--json-out benchmarks/identification_profile.json]

Measures, in one process: building the problem (recording checks, replay setup, the substep
count from the closed loop's eigenvalues), compiling the Levenberg–Marquardt iteration, one
iteration, and its parts (the residuals alone; residuals and the 24 Jacobian columns by
forward mode), against the same Jacobian through diffrax's adaptive Tsit5 at rtol 1e-8 (the
integrator of record) and through diffrax with constant steps; then the whole `identify` run, and how far its answer is from the objective's minimum (the fit
continued with the stop rule tightened; shifts in standard deviations).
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


def distance_to_minimum(prob: Problem, out: dict, more: int = 40) -> dict:
    """How far ``identify``'s answer is from the objective's minimum: the fit continued from it
    with the stop rule tightened (decrement below 1e-8·σ̂², no stall test), then the shift of
    every group in standard deviations of the covariance at that minimum."""
    z_hat = np.log(np.asarray(out["starts"][out["best_start"]]["values"]) / prob.g0)
    tight = solve.run(prob, z_hat[None], optimizer="lm", max_iter=more, lr=0.0, checkpoint=None,
                      resume=False, progress=False, callback=None, fingerprint="",
                      ftol=0.0, dtol=1e-8)
    z_min = tight["Z"][0]
    st = covariance(tight["final"]["J"][0], tight["final"]["r"][0])
    shift = np.abs(z_hat - z_min) / st["std"]
    ident = st["std"] < REL_STD_MAX
    return {"more_iterations": int(tight["iterations"]),
            "cost": float(out["fit"]["cost"]), "cost_at_minimum": float(tight["loss"][0]),
            "identifiable": [n for n, k in zip(prob.names, ident) if k],
            "largest_shift_identifiable_sigma": float(np.max(shift[ident])),
            "largest_shift_sigma": float(np.max(shift[np.isfinite(shift)]))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json-out", default=str(ROOT / "benchmarks" / "identification_profile.json"))
    ap.add_argument("--save-start", metavar="P.json",
                    help="only write the demo's start as a parameter file (for `robotau identify "
                         "--init`) and stop")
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
    res["answer_vs_minimum"] = distance_to_minimum(prob, out)
    print(json.dumps(res, indent=2))
    Path(args.json_out).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
