r"""The EMPS servo axis and its discrete 1 kHz position loop, differentiable end to end.

EMPS (Janot, Gautier, Brunot, 2019) is a DC servo driving a ball-screw carriage: the same
kind of drive as ROBOTAU's r and z joints, so the axis is assembled from the same
building blocks (:mod:`robotau_jax.friction` for the friction laws,
:func:`robotau_jax.motor.saturate` for the amplifier limit). Force on the load side:

    M·q̈ = gτ·ν − F_friction(q̇) − offset

Friction, per model (``v_eps`` smooths every sign, see :mod:`robotau_jax.friction`):

``rigid``       Fv·q̇ + Fc·sign(q̇)                                   (the published model)
``asym``        Fv±·q̇ + Fc±·sign(q̇), each coefficient by direction
``two_mass``    ``asym`` plus a second mass behind a spring-damper: the encoder sits on the
                motor side (mass α·M), the rest of the mass (1−α)·M hangs behind a
                compliance of natural frequency ``f_res`` and damping ratio ``zeta``.
                Friction acts on the motor side (ball screw and motor bearings).
``compliant``   the limit α → 0 of ``two_mass``, which is where the EMPS data drives it:
                the encoder side carries no inertia and reaches the load through a
                spring ``k`` in parallel with a damper ``c = k·tau_c`` (Kelvin–Voigt), so
                the encoder reads q = q_load + δ with ``c·δ̇ + k·δ = gτ·ν``, and the load
                obeys the ``asym`` equation. Unlike ``two_mass`` near α → 0 it is not
                stiff: its only new time constant is tau_c.

The position loop, exactly as the benchmark describes it (dt ≈ 1 ms):

    qf(k) = ½·qm(k) + ½·qm(k−1)                       (FIR on the encoder)
    v(k)  = (qf(k) − qf(k−1))/dt
    ν(k)  = kv·(kp·(qg(k) − qm(k)) − v(k))
    vir(k) = sat±10V(ν(k)) + pulse(k)                  (what the recording calls vir)
    the plant receives vir(k) during [t(k+1), t(k+2)]   (one-sample computation delay)

The recordings confirm the alignment: the recorded ``vir(k)`` equals ν(k) + pulse(k)
computed from the recorded ``qm(k)`` to 4 mV rms (see ``identification.emps``).

One sample of the loop is a ``lax.scan`` step; inside it the continuous axis is integrated
by ``n_sub`` classical RK4 substeps with the voltage held. A scan over 25 000 samples is
both fast to compile and differentiable in forward and reverse mode, which a diffrax
solve with 25 000 events would not be.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from . import friction
from .motor import saturate

# Smoothing of every sign(q̇): well below the axis speeds (rms 0.09 m/s, max 0.125 m/s) so
# that friction equals its sign law to 0.5 % once |q̇| > 0.3 mm/s; large enough that the
# friction slope Fc/v_eps keeps the 0.1 ms RK4 substep stable (h·Fc/(M·v_eps) ≈ 0.2).
V_EPS = 1e-4

MODELS = {
    "rigid": ("M", "Fv", "Fc", "offset"),
    "asym": ("M", "Fv_pos", "Fv_neg", "Fc_pos", "Fc_neg", "offset"),
    "two_mass": ("M", "Fv_pos", "Fv_neg", "Fc_pos", "Fc_neg", "offset", "alpha", "f_res", "zeta"),
    "compliant": ("M", "Fv_pos", "Fv_neg", "Fc_pos", "Fc_neg", "offset", "k", "tau_c"),
}

# Parameters that are signed (linear in the optimiser) or fractions (logit); all others
# are positive and optimised in log space.
SIGNED = frozenset({"offset"})
FRACTION = frozenset({"alpha"})


@dataclasses.dataclass(frozen=True)
class Loop:
    """Constants of the EMPS position loop (from the recording's .mat file)."""

    kp: float = 160.18       # position gain [1/s]
    kv: float = 243.45       # velocity gain [V/(m/s)]
    gtau: float = 35.15065188  # drive gain [N/V]
    dt: float = 1e-3         # controller period [s]
    umax: float = 10.0       # amplifier saturation [V]
    delay: int = 1           # computation delay in samples (0 or 1)


@dataclasses.dataclass(frozen=True)
class Axis:
    """Structure of the axis model (static: it selects code, not numbers)."""

    model: str = "rigid"
    n_sub: int = 10
    v_eps: float = V_EPS

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"unknown EMPS model {self.model!r}; choose from {sorted(MODELS)}")

    @property
    def names(self) -> tuple[str, ...]:
        return MODELS[self.model]



def _friction(p, v, model, v_eps):
    if model == "rigid":
        return friction.viscous(p["Fv"], v) + friction.coulomb(p["Fc"], v, v_eps)
    return (friction.viscous_asym(p["Fv_pos"], p["Fv_neg"], v, v_eps)
            + friction.coulomb_asym(p["Fc_pos"], p["Fc_neg"], v, v_eps))


def _spring(p):
    """Motor-side mass, load mass, stiffness and damping of the compliant model."""
    m1 = p["alpha"] * p["M"]
    m2 = (1.0 - p["alpha"]) * p["M"]
    mu = m1 * m2 / p["M"]  # reduced mass: the one the resonance sees
    w = 2.0 * math.pi * p["f_res"]
    return m1, m2, mu * w**2, 2.0 * p["zeta"] * mu * w


def derivatives(p, x, u, axis: Axis, gtau):
    """Time derivative of the axis state ``x`` under the held command ``u`` [V].

    State: ``(q, q̇)`` (rigid, asym), ``(q1, q̇1, q2, q̇2)`` (two_mass) or
    ``(q_load + δ, q̇_load, δ)`` (compliant), the encoder position first. Returns
    ``(ẋ, q̇_encoder, q̈_encoder)``.
    """
    f = gtau * u
    fr = _friction(p, x[1], axis.model, axis.v_eps) + p["offset"]
    if axis.model == "compliant":
        a_load = (f - fr) / p["M"]
        d_rate = (f - p["k"] * x[2]) / (p["k"] * p["tau_c"])
        # between samples f is held, so δ̈ = −δ̇/tau_c
        return jnp.stack([x[1] + d_rate, a_load, d_rate]), x[1] + d_rate, a_load - d_rate / p["tau_c"]
    if axis.model == "two_mass":
        m1, m2, k, c = _spring(p)
        fs = k * (x[0] - x[2]) + c * (x[1] - x[3])
        a1 = (f - fr - fs) / m1
        dx = [x[1], a1, x[3], fs / m2]
    else:
        a1 = (f - fr) / p["M"]
        dx = [x[1], a1]
    return jnp.stack(dx), x[1], a1


def _rk4(p, x, u, axis, gtau, h):
    def body(x, _):
        f = lambda y: derivatives(p, y, u, axis, gtau)[0]  # noqa: E731
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4), None

    return jax.lax.scan(body, x, None, length=axis.n_sub)[0]


def initial_state(axis: Axis, q0, v0):
    """Axis state moving rigidly at the measured start ``(q0, v0)`` (spring relaxed)."""
    x = [q0, v0]
    if axis.model == "two_mass":
        x += [q0, v0]
    elif axis.model == "compliant":
        x += [0.0]
    return jnp.stack([jnp.asarray(xi, dtype=jnp.float64) for xi in x])


def simulate(p: dict, qg, pulses, loop: Loop, axis: Axis, q0, v0=0.0, u0=0.0):
    """Closed-loop simulation of the axis driven by the reference ``qg`` (and ``pulses``).

    ``p`` maps every name of ``axis.names`` to a value (JAX scalars welcome: this is
    differentiable in all of them). ``q0, v0`` start the axis, ``u0`` is the command that
    was already queued at the first sample. Returns a dict of arrays, one per sample:
    ``q`` (motor-side position), ``v``, ``a`` (velocity and acceleration of the motor
    side at the sample instant), ``vir`` (command after saturation and pulses, as
    recorded) and ``force`` = gτ·vir.
    """
    missing = [n for n in axis.names if n not in p]
    if missing:
        raise ValueError(f"EMPS {axis.model} model needs parameters {missing}")
    qg = jnp.asarray(qg, dtype=jnp.float64)
    pulses = jnp.zeros_like(qg) if pulses is None else jnp.asarray(pulses, dtype=jnp.float64)
    dt, gtau = loop.dt, loop.gtau
    h = dt / axis.n_sub
    x0 = initial_state(axis, q0, v0)
    q0 = jnp.asarray(q0, dtype=jnp.float64)
    # past encoder samples consistent with a steady start, so that v(0) = v0
    qm_prev0 = q0 - v0 * dt
    qf_prev0 = q0 - 1.5 * v0 * dt

    def step(carry, inp):
        x, qm_prev, qf_prev, u_queued = carry
        qg_k, pulse_k = inp
        qm = x[0]
        qf = 0.5 * qm + 0.5 * qm_prev
        vel = (qf - qf_prev) / dt
        nu = loop.kv * (loop.kp * (qg_k - qm) - vel)
        vir = saturate(nu, loop.umax) + pulse_k
        u = u_queued if loop.delay else vir
        _, v_enc, acc = derivatives(p, x, u, axis, gtau)
        x_next = _rk4(p, x, u, axis, gtau, h)
        return (x_next, qm, qf, vir), (qm, v_enc, acc, vir)

    carry0 = (x0, qm_prev0, qf_prev0, jnp.asarray(u0, dtype=jnp.float64))
    _, (q, v, a, vir) = jax.lax.scan(step, carry0, (qg, pulses))
    return {"q": q, "v": v, "a": a, "vir": vir, "force": gtau * vir}
