"""Where the reverse-mode gradient of ``robotau bench`` part (b) spends its time.

    python benchmarks/gradient_profile.py [--out docs/gradient_profile.md]

The bench's gradient of a 16 s tracking loss costs several forward runs (floor 5x). This
script takes the cost apart, bottom up, each row timed in the same process (best of 5,
compile excluded) on the closed loop of the bench (lagrange model + PID):

1. one evaluation of the closed-loop vector field, repeated in a ``fori_loop``;
2. its JVP with respect to the state (what forward-mode sensitivities cost per tangent);
3. its VJP with respect to the state only;
4. its VJP with respect to the state and all 75 ``Params`` leaves (what reverse mode needs);
5. a prototype of the same field on one (14, 3) coefficient array computed outside the
   loop, forward and VJP (is it the 75 leaves that cost?);
6. one Tsit5 step (diffrax's ``step``, fixed dt) in a ``fori_loop``, and the gradient of
   1000 such steps (``jax.grad`` through the loop: residuals stored per step, no checkpoints);
7. the bench's own solve, forward and gradient, per step, with diffrax's default checkpoints
   and with a checkpoint at every step (no recomputation).

Rows 3-5 against 1 show what the vector field's VJP costs and how much of it is the
parameter leaves; rows 6-7 show that the reverse of a Runge–Kutta step is expensive with or
without diffrax's checkpointing.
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

from identification import bench as B  # noqa: E402
from identification import sweep as S  # noqa: E402
from robotau_jax.controllers import static_equilibrium  # noqa: E402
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


def coefficients(p):
    """Per-joint coefficient rows (b, h, v) of the lagrange model, as bench.numpy_params."""
    def g(n):
        return jnp.stack([getattr(p, n + j) for j in "bhv"])
    rp4 = g("rp4")
    s4 = jnp.stack([jnp.ones_like(rp4[0]), 1.0 / rp4[1] ** 2, 1.0 / rp4[2] ** 2])
    zero = 0.0 * p.g
    return jnp.stack([g("i"), g("rp3"), g("KT1"), g("KT2"), g("Kt"), g("Ra"), g("cm") + g("c1"),
                      g("c2"), g("c3") * s4, g("Jm") + g("Jp1"), g("Jp2") + g("Jp3"), g("Jp4") * s4,
                      jnp.stack([p.m2, p.D, p.g]), jnp.stack([p.Izz1 + p.Izz2, zero, zero])])


def coefficient_field(C, y, u):
    """dy/dt from the coefficient array: bench.numpy_model_rhs in jnp, without in-place writes."""
    i, rp3, KT1, KT2, Kt, Ra, c1, c2, c3, J1, J2, J3, mdg, iz = C
    m2, D, grav = mdg
    q, qd = y[:9].reshape(3, 3), y[9:].reshape(3, 3)
    th1, th2, x = q[:, 0], q[:, 1], q[:, 2]
    k1 = KT1 * (th2 - th1 / i)
    f0 = k1 / i + Kt * (u - Kt * qd[:, 0]) / Ra - c1 * qd[:, 0]
    e2b = x[0] - th2[0] / i[0]
    k2 = KT2[1:] * (rp3[1:] * th2[1:] - x[1:])
    f1 = jnp.concatenate([(-k1[0] + KT2[0] * e2b / i[0])[None], -k1[1:] - rp3[1:] * k2]) - c2 * qd[:, 1]
    r, thd, rd = x[1], qd[0, 2], qd[1, 2]
    f2 = jnp.concatenate([(-KT2[0] * e2b)[None], k2]) - c3 * qd[:, 2] + jnp.stack(
        [-2.0 * m2 * r * rd * thd, m2 * r * thd * thd, -m2 * grav])
    a, b, mD = J3[0] + iz[0] + m2 * (D * D + r * r), J3[1] + m2, m2 * D
    det = a * b - mD * mD
    z2 = jnp.stack([(b * f2[0] - mD * f2[1]) / det, (a * f2[1] - mD * f2[0]) / det, f2[2] / (J3[2] + m2)])
    return jnp.concatenate([y[9:], jnp.stack([f0 / J1, f1 / J2, z2], axis=1).ravel()])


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

    # Prototype of the fix: the same closed loop written on one (14, 3) array of per-joint
    # coefficients computed from Params outside the loop (so the loop's VJP accumulates one
    # array's cotangent instead of 75 scalar leaves'), equal to the model bit for bit here.
    C = coefficients(p)

    def field_c(t, s, C):
        y, x = s
        u, dx = ctrl(t, y, x)
        return coefficient_field(C, y, u), dx

    def vjp_coef_loop(C, s):
        def body(i, c):
            s, g = c
            d, vjp = jax.vjp(lambda C, s: field_c(i * DT, s, C), C, s)
            gC, gs = vjp(d)
            return nudge(s, gs), g + gC
        return jax.lax.fori_loop(0, N, body, (s, jnp.zeros_like(C)))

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
    rows["prototype: field on a (14, 3) coefficient array, one call"] = per_call_us(
        jax.jit(lambda C, s: jax.lax.fori_loop(0, N, lambda i, s: nudge(s, field_c(i * DT, s, C)), s)), C, s0)
    rows["prototype: its VJP w.r.t. the state and the coefficient array"] = per_call_us(
        jax.jit(vjp_coef_loop), C, s0)
    rows["Tsit5 step (6 field calls), forward"] = per_call_us(jax.jit(steps_loss), p, s0)
    rows["Tsit5 step, gradient through a plain loop (all residuals stored)"] = per_call_us(
        jax.jit(jax.grad(steps_loss)), p, s0)

    ts = np.linspace(0.0, S.TRACK_T, B.N_SAMPLES)
    loss = B.tracking_loss_fn(model, ts)
    fwd, grd = jax.jit(loss), jax.jit(jax.grad(loss))
    n_steps = int(simulate(model, p, s0[0], ts, controller=ctrl, throw=False,
                           rtol=B.RTOL, atol=B.ATOL, max_steps=50_000).num_steps)
    t_f = per_call_us(fwd, p) * N / n_steps
    t_g = per_call_us(grd, p) * N / n_steps
    rows[f"bench: adaptive diffrax solve, forward, per step ({n_steps} steps)"] = t_f
    rows["bench: its reverse-mode gradient (RecursiveCheckpointAdjoint), per step"] = t_g
    every = jax.jit(jax.grad(B.tracking_loss_fn(
        model, ts, adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=n_steps + 1), max_steps=n_steps + 1)))
    t_e = per_call_us(every, p) * N / n_steps
    rows["bench: the same with a checkpoint at every step (no recomputation), per step"] = t_e

    probe = (s0[0] + 1e-3, s0[1])
    same = float(jnp.max(jnp.abs(field_c(0.3, probe, C)[0] - field(0.3, probe, p)[0])
                         / (jnp.abs(field(0.3, probe, p)[0]) + 1e-12)))
    base = rows["vector field (model + PID), one call"]
    vjp_coef = rows["prototype: its VJP w.r.t. the state and the coefficient array"]
    lines = ["# Profile of the reverse-mode gradient", "",
             "Written by `python benchmarks/gradient_profile.py`; every number comes from that one run "
             f"({B.machine()}). Each row is the cost of one call inside a `fori_loop` of {N}, best of 5, "
             "compile excluded.", "",
             "| operation | µs per call | relative to one field call |", "|---|---:|---:|"]
    lines += [f"| {k} | {v:.2f} | {v / base:.1f} |" for k, v in rows.items()]
    vjp_all = rows["VJP w.r.t. the state and all 75 parameters"]
    step_f = rows["Tsit5 step (6 field calls), forward"]
    step_g = rows["Tsit5 step, gradient through a plain loop (all residuals stored)"]
    lines += ["", "## Reading", "",
              f"* The model's VJP with respect to state and parameters costs {vjp_all / base:.1f}x the "
              f"forward field call ({rows['VJP w.r.t. the state']/base:.1f}x for the state alone): "
              "the field is a few hundred scalar flops, so XLA's per-kernel cost, not arithmetic, "
              "sets both.",
              f"* A bare loop of Tsit5 steps, differentiated with everything stored, costs "
              f"{step_g / step_f:.1f}x its forward: without any checkpointing, the gradient is "
              "already past the 5x floor. diffrax's checkpointing is not what limits it "
              f"(the bench's adaptive solve: {t_g / t_f:.1f}x with diffrax's default checkpoints, "
              f"{t_e / t_f:.1f}x with one at every step, i.e. without any recomputation).",
              "* Part of it is the 75 parameter leaves: the same field written on one (14, 3) "
              "coefficient array computed outside the loop (largest relative difference from the "
              f"model {same:.1e}) has a VJP of "
              f"{rows['prototype: its VJP w.r.t. the state and the coefficient array']:.2f} µs against "
              f"{vjp_all:.2f} µs (the PID's own dependence on Params is held fixed in the prototype).",
              f"* That layout in the model would save about 6 × {vjp_all - vjp_coef:.1f} = "
              f"{6 * (vjp_all - vjp_coef):.0f} µs of the {t_g:.0f} µs of a gradient step, i.e. "
              f"{t_g / t_f:.1f}x → about {(t_g - 6 * (vjp_all - vjp_coef)) / t_f:.1f}x: worth doing, "
              "not enough for 5x. The rest is the reverse of the Runge–Kutta step itself (stage "
              "buffer, error estimate, dense output for SaveAt), which only a hand-written adjoint of "
              "the whole step (custom_vjp around the solve) would remove. Neither is done yet."]
    Path(args.out).write_text("\n".join(lines) + "\n")
    for k, v in rows.items():
        print(f"{v:9.2f} us  {v / base:6.1f}x  {k}")


if __name__ == "__main__":
    main()
