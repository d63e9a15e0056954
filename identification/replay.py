r"""The closed loop of a recording: the controller that ran, replayed with the model (DIDIM).

:func:`closed_loop` simulates the recorded controller (gains from the sidecar, see
:mod:`identification.recording`) in the loop with the model, driven by the recorded
references, from the static equilibrium whose motor encoders read the first reference sample
(:func:`robotau_jax.equilibrium.static_equilibrium`; the PID integrators start at the hold
voltage): the simulation stays next to the arm for
the whole recording however long it is, because the same feedback that held the real arm
holds the model; the voltages are an *output* of the simulation and are compared with the
logged ones.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from robotau_jax.controllers import PID
from robotau_jax.drive import voltage_limits
from robotau_jax.equilibrium import static_equilibrium
from robotau_jax.layout import LINK, MOTOR
from robotau_jax.params import Params
from robotau_jax.references import AbstractReference, SampledReference
from robotau_jax.simulate import simulate

from .io import DataError
from .recording import REF_COLS, Recording, vec3

# Sample-aligned fixed steps (:func:`closed_loop_fixed`): RK4 substeps per sample, as many as
# make dt·|λ|max ≤ H_LAMBDA for the fastest closed-loop mode at the start (9 on the shipped
# 200 Hz recording). The replay's error is then a few thousandths of the noise σ per sample
# (0.005σ at most, 0.0007σ rms on the shipped recording at its truth, against 60 substeps),
# which moves the estimates by less than σ/10 jointly; its Jacobian matches finite
# differences of the adaptive solve at rtol 1e-12 to 1e-3 (tests/test_identification.py);
# benchmarks/identification_profile.py times it against the adaptive solve.
H_LAMBDA = 1.0

SIM_RTOL = 1e-8
SIM_ATOL = 1e-10
TRUTH_RTOL = 1e-10     # the synthetic recording is integrated more accurately than it is fitted
TRUTH_ATOL = 1e-12


class LoopSetup(eqx.Module):
    """Everything the closed-loop replay needs, as arrays (a pytree, so it can be vmapped)."""

    ts: jax.Array
    ref_q: jax.Array      # (n, 3)
    ref_qd: jax.Array     # (n, 3)
    kp: jax.Array
    ki: jax.Array
    kd: jax.Array
    kaw: jax.Array
    u_ff: jax.Array
    umax: jax.Array


def reference_velocity(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """What the controller uses as q̇_ref: central differences of the sampled reference."""
    return np.gradient(q, t, axis=0)


def loop_setup(rec: Recording, p: Params) -> LoopSetup:
    if not rec.closed_loop:
        raise DataError(f"{rec.path}: identification needs the controller that ran (sidecar "
                        "'controller' with gains) and the reference columns; open-loop replay of "
                        "recorded voltages drifts (free integrators, gravity on z)")
    c = rec.meta["controller"]
    side = str(rec.sidecar)
    t = rec.t
    q = np.column_stack([rec.columns[k] for k in REF_COLS])
    lim = rec.meta.get("voltage_limit")
    umax = (np.asarray(vec3(lim, "voltage_limit", side)) if lim is not None
            else np.asarray(voltage_limits(p), float))
    return LoopSetup(
        ts=jnp.asarray(t), ref_q=jnp.asarray(q), ref_qd=jnp.asarray(reference_velocity(t, q)),
        kp=jnp.asarray(vec3(c["kp"], "kp", side)), ki=jnp.asarray(vec3(c.get("ki", 0.0), "ki", side)),
        kd=jnp.asarray(vec3(c["kd"], "kd", side)),
        kaw=jnp.asarray(vec3(c.get("kaw", 20.0), "kaw", side)),
        u_ff=jnp.asarray(vec3(c.get("u_ff", 0.0), "u_ff", side)), umax=jnp.asarray(umax))


def closed_loop(model, p: Params, setup: LoopSetup, *, adjoint=None, rtol: float = SIM_RTOL,
                atol: float = SIM_ATOL, max_steps: int = 200_000):
    """Simulate the recorded controller in the loop: returns ``(outputs (n, 9), ok)``.

    Outputs, in the order of :data:`OUTPUTS`: motor encoders (motor side), link positions,
    controller voltages.

    Tolerances: Tsit5 at rtol = 1e-8 (not the simulator's 1e-6 default), where the steps are
    limited by accuracy rather than by the stability of the belt modes, so the forward-mode
    sensitivities solved on the primal's steps agree with finite differences.
    """
    ref = SampledReference(setup.ts, setup.ref_q, setup.ref_qd, jnp.zeros_like(setup.ref_q))
    y0, u_hold = static_equilibrium(model, p, setup.ref_q[0])
    ctrl = PID(p, ref, setup.kp, setup.ki, setup.kd, umax=setup.umax, kaw=setup.kaw,
               u_ff=setup.u_ff, x0=u_hold - setup.u_ff)
    tr = simulate(model, p, y0, setup.ts, controller=ctrl, adjoint=adjoint, rtol=rtol, atol=atol,
                  max_steps=max_steps, throw=False)
    out = jnp.concatenate([tr.ys[:, jnp.array(MOTOR)], tr.ys[:, jnp.array(LINK)], tr.us], axis=1)
    return out, tr.ok


class _Segment(AbstractReference):
    """The sampled reference over one sample interval [t0, t0 + h]: linear, as
    :class:`~robotau_jax.references.SampledReference` interpolates it."""

    t0: jax.Array
    h: jax.Array
    q0: jax.Array
    q1: jax.Array
    v0: jax.Array
    v1: jax.Array

    def __call__(self, t):
        a = (t - self.t0) / self.h
        return self.q0 + a * (self.q1 - self.q0), self.v0 + a * (self.v1 - self.v0), jnp.zeros(3)


# RK4 as stages (c_i, a_i, b_i): stage i evaluates f at t + c_i·dt, s + a_i·dt·k_{i−1}
_RK4 = np.array([[0.0, 0.0, 1 / 6], [0.5, 0.5, 1 / 3], [0.5, 0.5, 1 / 3], [1.0, 1.0, 1 / 6]])


def _pid(p: Params, setup: LoopSetup, x0) -> PID:
    ref = SampledReference(setup.ts, setup.ref_q, setup.ref_qd, jnp.zeros_like(setup.ref_q))
    return PID(p, ref, setup.kp, setup.ki, setup.kd, umax=setup.umax, kaw=setup.kaw,
               u_ff=setup.u_ff, x0=x0)


def substeps(model, p: Params, setup: LoopSetup) -> int:
    """RK4 substeps per sample for :func:`closed_loop_fixed`: dt·|λ|max ≤ :data:`H_LAMBDA`,
    λ the eigenvalues of the closed loop's Jacobian at the starting equilibrium."""
    lam = np.linalg.eigvals(np.asarray(_closed_loop_jacobian(model, p, setup)))
    h = float(setup.ts[1] - setup.ts[0])
    return max(1, int(np.ceil(h * float(np.max(np.abs(lam))) / H_LAMBDA)))


@eqx.filter_jit
def _closed_loop_jacobian(model, p: Params, setup: LoopSetup):
    y0, u_hold = static_equilibrium(model, p, setup.ref_q[0])
    pid = _pid(p, setup, u_hold - setup.u_ff)
    s0 = jnp.concatenate([y0, pid.init_state()])
    ny = model.n_y

    def field(s):
        u, dx = pid(setup.ts[0], s[:ny], s[ny:])
        return jnp.concatenate([model(p, s[:ny], u), dx])

    return jax.jacfwd(field)(s0)


def closed_loop_fixed(model, p: Params, setup: LoopSetup, *, n_sub: int):
    r""":func:`closed_loop` by classical RK4 with ``n_sub`` equal steps inside every sample
    interval (as a drive's own loop would be simulated), as one ``lax.scan``: the same
    outputs, a cost fixed in advance (no step-size control, so vmapped starts cost what one
    start costs), and forward- and reverse-mode derivatives of the discrete solution.

    With ``s = (y, x)`` the plant and PID states, each step is

        k1 = f(t, s),  k2 = f(t + dt/2, s + dt/2·k1),  k3 = f(t + dt/2, s + dt/2·k2),
        k4 = f(t + dt, s + dt·k3),   s ← s + dt/6·(k1 + 2k2 + 2k3 + k4),   dt = h/n_sub.
    """
    y0, u_hold = static_equilibrium(model, p, setup.ref_q[0])
    pid = _pid(p, setup, u_hold - setup.u_ff)
    ny = model.n_y
    ts = setup.ts

    def f(ctrl, t, s):
        u, dx = ctrl(t, s[:ny], s[ny:])
        return jnp.concatenate([model(p, s[:ny], u), dx])

    def sample(s, k):
        t0, h = ts[k], ts[k + 1] - ts[k]
        seg = _Segment(t0, h, setup.ref_q[k], setup.ref_q[k + 1], setup.ref_qd[k], setup.ref_qd[k + 1])
        ctrl = eqx.tree_at(lambda c: c.ref, pid, seg)
        dt = h / n_sub

        def step(s, j):
            t = t0 + j * dt

            def stage(carry, cab):              # one RK4 stage: traced once, not four times
                k, acc = carry
                c, a, b = cab[0], cab[1], cab[2]
                k = f(ctrl, t + c * dt, s + a * dt * k)
                return (k, acc + b * k), None

            (_, acc), _ = jax.lax.scan(stage, (jnp.zeros_like(s), jnp.zeros_like(s)), _RK4)
            return s + dt * acc, None

        s, _ = jax.lax.scan(step, s, jnp.arange(n_sub, dtype=ts.dtype))
        return s, s

    s0 = jnp.concatenate([y0, pid.init_state()])
    _, ss = jax.lax.scan(sample, s0, jnp.arange(ts.shape[0] - 1))
    ss = jnp.concatenate([s0[None], ss])
    ys, xs = ss[:, :ny], ss[:, ny:]
    us = jax.vmap(lambda t, y, x: pid(t, y, x)[0])(ts, ys, xs)
    out = jnp.concatenate([ys[:, jnp.array(MOTOR)], ys[:, jnp.array(LINK)], us], axis=1)
    return out, jnp.all(jnp.isfinite(out))
