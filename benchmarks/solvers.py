"""Choose the solver, tolerances and adjoint of ``simulate`` by measurement.

    python benchmarks/solvers.py [--duration 2] [--out docs/solvers.md]

Problem: the full ``lagrange`` model, all three joints under PID control tracking a step of
(0.2 rad, 0.05 m, 0.05 m), for ``--duration`` seconds. Accuracy is the max error of the link
positions against a Dopri8 solve at rtol = 1e-12, relative to the motion's range. Time is the
best of 3 runs after compilation. Gradients are of a trajectory loss with respect to all 75
parameters.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
jax.config.update("jax_enable_x64", True)

import robotau_jax as R  # noqa: E402
from identification.io import atomic_write_text  # noqa: E402
from robotau_jax.controllers import PID  # noqa: E402
from robotau_jax.models import Lagrange, initial_state  # noqa: E402
from robotau_jax.references import StepReference  # noqa: E402
from robotau_jax.simulate import simulate  # noqa: E402


def best_of(f, *a, n=3):
    jax.block_until_ready(f(*a))
    best = np.inf
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(f(*a))
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--out", default="docs/solvers.md")
    args = ap.parse_args(argv)

    p = R.preset()
    m = Lagrange()
    q0 = jnp.array([1.0, 0.4, 0.5])
    y0 = initial_state(m, p, q0)
    ref = StepReference(q0, q0 + jnp.array([0.2, 0.05, 0.05]))
    ctrl = PID(p, ref, kp=[150.0, 1500.0, 2000.0], ki=[50.0, 500.0, 4000.0], kd=[15.0, 60.0, 80.0])
    ts = jnp.linspace(0.0, args.duration, 201)

    def run(p, solver, rtol, atol, adjoint=None):
        return simulate(m, p, y0, ts, controller=ctrl, solver=solver, rtol=rtol, atol=atol,
                        max_steps=400_000, adjoint=adjoint)

    ref_ys = jax.jit(lambda p: run(p, diffrax.Dopri8(), 1e-12, 1e-14).ys)(p)
    scale = jnp.ptp(ref_ys[:, jnp.array([2, 5, 8])], axis=0)

    rows = []
    cands = [("Tsit5", diffrax.Tsit5()), ("Dopri5", diffrax.Dopri5()), ("Dopri8", diffrax.Dopri8()),
             ("Bosh3", diffrax.Bosh3()), ("Kvaerno5 (implicit)", diffrax.Kvaerno5())]
    for name, solver in cands:
        for rtol in (1e-4, 1e-6, 1e-8):
            atol = rtol * 1e-2
            f = jax.jit(lambda p, s=solver, r=rtol, a=atol: run(p, s, r, a))
            tr = f(p)
            err = float(jnp.max(jnp.abs(tr.ys[:, jnp.array([2, 5, 8])] - ref_ys[:, jnp.array([2, 5, 8])]) / scale))
            sec = best_of(f, p)
            rows.append((name, rtol, atol, int(tr.num_steps), err, sec))
            print(f"{name:22s} rtol={rtol:.0e}  steps={int(tr.num_steps):6d}  rel.err={err:.2e}  "
                  f"time={sec * 1e3:8.2f} ms", file=sys.stderr)

    def loss(p, adjoint):
        tr = run(p, diffrax.Tsit5(), 1e-6, 1e-8, adjoint)
        return jnp.sum((tr.ys[:, jnp.array([2, 5, 8])] - ref.q1) ** 2)

    fwd = jax.jit(lambda p: loss(p, diffrax.RecursiveCheckpointAdjoint()))
    t_fwd = best_of(fwd, p)
    grads = []
    for name, adj, how in [
        ("RecursiveCheckpointAdjoint (reverse)", diffrax.RecursiveCheckpointAdjoint(), "rev"),
        ("BacksolveAdjoint (reverse, O(1) memory)", diffrax.BacksolveAdjoint(), "rev"),
        ("ForwardMode + jacfwd (75 tangents)", diffrax.ForwardMode(), "fwd"),
    ]:
        if how == "rev":
            g = jax.jit(jax.grad(lambda p, a=adj: loss(p, a)))
        else:
            g = jax.jit(jax.jacfwd(lambda p, a=adj: loss(p, a)))
        try:
            sec = best_of(g, p)
            val = g(p)
            grads.append((name, sec, sec / t_fwd, float(val.KT2v)))
        except Exception as e:  # BacksolveAdjoint can fail on stiff problems; record it
            grads.append((name, float("nan"), float("nan"), f"failed: {type(e).__name__}"))
        print(f"{name:42s} {grads[-1]}", file=sys.stderr)

    lines = [
        "# Solver, tolerance and adjoint choice (measured)",
        "",
        f"Command: `python benchmarks/solvers.py --duration {args.duration:g}`  ",
        f"Machine: {platform.machine()}, {platform.processor() or 'cpu'}, {jax.device_count()} JAX device(s) "
        f"({jax.devices()[0].platform}), jax {jax.__version__}, diffrax {diffrax.__version__}.",
        "",
        f"Problem: `lagrange` model, 18 states + 3 PID integrators, step on all joints, {args.duration:g} s.",
        "Error: max |link position − reference| / range of motion, reference Dopri8 at rtol 1e-12.",
        "",
        "| solver | rtol | atol | steps | rel. error | time [ms] |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {n} | {r:.0e} | {a:.0e} | {s} | {e:.1e} | {t * 1e3:.2f} |" for n, r, a, s, e, t in rows]
    lines += ["", f"Forward solve (Tsit5, rtol 1e-6): {t_fwd * 1e3:.2f} ms.", "",
              "| gradient of a trajectory loss w.r.t. all 75 parameters | time [ms] | × forward | dL/dKT2v |",
              "|---|---|---|---|"]
    lines += [f"| {n} | {s * 1e3:.2f} | {r:.2f} | {v} |" for n, s, r, v in grads]
    atomic_write_text(args.out, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
