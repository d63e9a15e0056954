"""Where the reverse-mode gradient of ``python benchmarks/bench.py`` part (b) spends its time.

    python benchmarks/gradient_profile.py [--out docs/gradient_profile.md]

Each row is timed in the same process (best of 5, compile excluded) on the closed loop of the
bench (lagrange model + PID):

1. one evaluation of the closed-loop vector field, repeated in a ``fori_loop``;
2. its JVP with respect to the state (what forward-mode sensitivities cost per tangent);
3. its VJP with respect to the state only (what each stage of our adjoint's sweep takes);
4. its VJP with respect to the state and all 75 ``Params`` leaves (what JAX's reverse of the
   solver takes per stage);
5. one Tsit5 step (diffrax's ``step``, fixed dt) in a ``fori_loop``, and the gradient of 1000
   such steps (``jax.grad`` through the loop: residuals stored per step, no checkpoints);
6. the bench's own solve, forward and gradient, per step: with simulate's default adjoint
   (``robotau_jax.adjoint.DiscreteAdjoint``), with diffrax's ``RecursiveCheckpointAdjoint``, and
   with the latter holding a checkpoint at every step (no recomputation).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402

import bench as B  # noqa: E402
from identification import sweep as S  # noqa: E402
from robotau_jax.equilibrium import static_equilibrium  # noqa: E402
from robotau_jax.models import Lagrange  # noqa: E402
from robotau_jax.params import preset  # noqa: E402
from robotau_jax.simulate import simulate  # noqa: E402

N = 1000
DT = 1e-3


def per_call_us(fn, *args) -> float:
    jax.block_until_ready(fn(*args))
    best = np.inf
    for _ in range(5):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best / N * 1e6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "docs" / "gradient_profile.md"))
    args = ap.parse_args(argv)

    model = Lagrange()
    p = jax.tree.map(jnp.asarray, preset())
    ctrl = S.tracking_controller(p)
    s0 = (static_equilibrium(model, p, S.TRACK_Q0)[0], jnp.asarray(ctrl.init_state(), float))

    def field(t, s, p):
        y, x = s
        u, dx = S.tracking_controller(p)(t, y, x)
        return model(p, y, u), dx

    def nudge(s, d):
        return jax.tree.map(lambda a, b: a + 1e-9 * b, s, d)

    def rhs_loop(p, s):
        return jax.lax.fori_loop(0, N, lambda i, s: nudge(s, field(i * DT, s, p)), s)

    def jvp_loop(p, s):
        def body(i, s):
            _, t = jax.jvp(lambda s: field(i * DT, s, p), (s,), (s,))
            return nudge(s, t)
        return jax.lax.fori_loop(0, N, body, s)

    def vjp_state_loop(p, s):
        def body(i, s):
            d, vjp = jax.vjp(lambda s: field(i * DT, s, p), s)
            return nudge(s, vjp(d)[0])
        return jax.lax.fori_loop(0, N, body, s)

    def vjp_all_loop(p, s):
        def body(i, c):
            s, g = c
            d, vjp = jax.vjp(lambda p, s: field(i * DT, s, p), p, s)
            gp, gs = vjp(d)
            return nudge(s, gs), jax.tree.map(jnp.add, g, gp)
        return jax.lax.fori_loop(0, N, body, (s, jax.tree.map(jnp.zeros_like, p)))

    term = diffrax.ODETerm(field)
    solver = diffrax.Tsit5()

    def steps(p, s):
        st = solver.init(term, 0.0, DT, s, p)

        def body(i, c):
            s, st = c
            s1, _, _, st, _ = solver.step(term, i * DT, (i + 1) * DT, s, p, st, False)
            return s1, st
        return jax.lax.fori_loop(0, N, body, (s, st))[0]

    def steps_loss(p, s):
        return jnp.sum(steps(p, s)[0] ** 2)

    rows = {}
    rows["vector field (model + PID), one call"] = per_call_us(jax.jit(rhs_loop), p, s0)
    rows["JVP w.r.t. the state, one tangent"] = per_call_us(jax.jit(jvp_loop), p, s0)
    rows["VJP w.r.t. the state"] = per_call_us(jax.jit(vjp_state_loop), p, s0)
    rows["VJP w.r.t. the state and all 75 parameters"] = per_call_us(jax.jit(vjp_all_loop), p, s0)
    rows["Tsit5 step (6 field calls), forward"] = per_call_us(jax.jit(steps_loss), p, s0)
    rows["Tsit5 step, gradient through a plain loop (all residuals stored)"] = per_call_us(
        jax.jit(jax.grad(steps_loss)), p, s0)

    ts = np.linspace(0.0, S.TRACK_T, B.N_SAMPLES)
    loss = B.tracking_loss_fn(model, ts)
    n_steps = int(simulate(model, p, s0[0], ts, controller=ctrl, throw=False,
                           rtol=B.RTOL, atol=B.ATOL, max_steps=50_000).num_steps)
    t_f = per_call_us(jax.jit(loss), p) * N / n_steps
    t_g = per_call_us(jax.jit(jax.grad(loss)), p) * N / n_steps
    t_d = per_call_us(jax.jit(jax.grad(B.tracking_loss_fn(
        model, ts, adjoint=diffrax.RecursiveCheckpointAdjoint()))), p) * N / n_steps
    t_e = per_call_us(jax.jit(jax.grad(B.tracking_loss_fn(
        model, ts, adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=n_steps + 1),
        max_steps=n_steps + 1))), p) * N / n_steps
    rows[f"bench: adaptive diffrax solve, forward, per step ({n_steps} steps)"] = t_f
    rows["bench: its gradient, our adjoint (simulate's default), per step"] = t_g
    rows["bench: its gradient, diffrax RecursiveCheckpointAdjoint, per step"] = t_d
    rows["bench: the same with a checkpoint at every step (no recomputation), per step"] = t_e

    base = rows["vector field (model + PID), one call"]
    vjp_state = rows["VJP w.r.t. the state"]
    vjp_all = rows["VJP w.r.t. the state and all 75 parameters"]
    step_f = rows["Tsit5 step (6 field calls), forward"]
    step_g = rows["Tsit5 step, gradient through a plain loop (all residuals stored)"]
    lines = ["# Profile of the reverse-mode gradient", "",
             "Written by `python benchmarks/gradient_profile.py`; every number comes from that one run "
             f"({B.machine()}). Each row is the cost of one call inside a `fori_loop` of {N}, best of 5, "
             "compile excluded.", "",
             "| operation | µs per call | relative to one field call |", "|---|---:|---:|"]
    lines += [f"| {k} | {v:.2f} | {v / base:.1f} |" for k, v in rows.items()]
    lines += ["", "## Reading", "",
              f"* JAX's reverse of the solver pays, per stage, the field's VJP with respect to the "
              f"state and all 75 parameter leaves ({vjp_all:.2f} µs, {vjp_all / base:.1f}x the field) "
              "and the transposed bookkeeping of diffrax's step: a bare loop of Tsit5 steps "
              f"differentiated with everything stored is {step_g / step_f:.1f}x its forward, and the "
              f"bench's gradient with diffrax's adjoint {t_d / t_f:.1f}x "
              f"({t_e / t_f:.1f}x with a checkpoint at every step: checkpointing is not the limit).",
              f"* Our adjoint (`robotau_jax/adjoint.py`) recomputes the six stages of each step from "
              f"the stored state, takes only their state VJPs in the sweep ({vjp_state:.2f} µs each, "
              f"{vjp_state / base:.1f}x the field) and defers the parameter part to one vmapped VJP "
              f"per 128 steps: {t_g / t_f:.1f}x the forward run, per step {t_g:.0f} µs against "
              f"{t_f:.0f} µs forward and {t_d:.0f} µs with diffrax's adjoint."]
    Path(args.out).write_text("\n".join(lines) + "\n")
    for k, v in rows.items():
        print(f"{v:9.2f} us  {v / base:6.1f}x  {k}")


if __name__ == "__main__":
    main()
