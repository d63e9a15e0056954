r"""Controllers that run in the loop of :func:`robotau_jax.simulate.simulate`.

Every controller is a :class:`~robotau_jax.simulate.Controller`: an immutable pytree of
gains (so ``jax.grad`` can tune them) with ``__call__(t, y, x) -> (u, dx)``. It sees only what
the real arm measures: the motor encoders θ1j and their rates, converted to link units
through the *nominal* total ratio ``N_j`` (θ1b = ib²·θ, θ1h = ih·r/rp3h, θ1v = iv·z/rp3v), so
belt stretch is invisible to it, as on the machine.

Voltage limit: every controller saturates its output at ``±umax`` (default the motors'
``Umaxj = Ra·Imax``, see ``params.py``).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .models.layout import MOTOR, N_Q
from .params import Params
from .references import Reference
from .simulate import Controller


def motor_to_link_ratio(p: Params) -> Float[Array, "3"]:
    """N_j with θ1j = N_j·(link coordinate j) when the belts are unstretched."""
    return jnp.stack([p.ib**2, p.ih / p.rp3h, p.iv / p.rp3v])


def voltage_limits(p: Params) -> Float[Array, "3"]:
    return jnp.stack([p.Umaxb, p.Umaxh, p.Umaxv])


def measured_link(y, ratio):
    """Link positions and speeds as the motor encoders report them."""
    return y[jnp.array(MOTOR)] / ratio, y[N_Q + jnp.array(MOTOR)] / ratio


class PID(Controller):
    r"""Per-joint PID on the motor encoder, with back-calculation anti-windup.

        e = q_ref − θ1/N,   ė = q̇_ref − θ̇1/N
        u_raw = kp·e + x + kd·ė + u_ff,    u = clip(u_raw, ±umax)
        ẋ = ki·e + kaw·(u − u_raw)                    (x: integral term, in volts)

    The derivative acts on the measured speed error (no derivative kick on the reference
    velocity profile since ``q̇_ref`` is known). ``ki = 0`` gives a PD controller. Gains are
    in V/rad (base) and V/m (r, z), per joint; ``u_ff`` is a constant feedforward (e.g. the
    voltage that holds the z carriage against gravity).
    """

    kp: Float[Array, "3"]
    ki: Float[Array, "3"]
    kd: Float[Array, "3"]
    ref: Reference
    ratio: Float[Array, "3"]
    umax: Float[Array, "3"]
    kaw: Float[Array, "3"]
    u_ff: Float[Array, "3"]

    def __init__(self, p: Params, ref: Reference, kp, ki, kd, *, umax=None, kaw=None, u_ff=None):
        self.kp = jnp.broadcast_to(jnp.asarray(kp, float), (3,))
        self.ki = jnp.broadcast_to(jnp.asarray(ki, float), (3,))
        self.kd = jnp.broadcast_to(jnp.asarray(kd, float), (3,))
        self.ref = ref
        self.ratio = motor_to_link_ratio(p)
        self.umax = voltage_limits(p) if umax is None else jnp.broadcast_to(jnp.asarray(umax, float), (3,))
        self.kaw = (jnp.full(3, 20.0) if kaw is None else jnp.broadcast_to(jnp.asarray(kaw, float), (3,)))
        self.u_ff = jnp.zeros(3) if u_ff is None else jnp.broadcast_to(jnp.asarray(u_ff, float), (3,))

    def init_state(self):
        return jnp.zeros(3)

    def __call__(self, t, y, x):
        q_ref, qd_ref, _ = self.ref(t)
        q, qd = measured_link(y, self.ratio)
        e = q_ref - q
        u_raw = self.kp * e + x + self.kd * (qd_ref - qd) + self.u_ff
        u = jnp.clip(u_raw, -self.umax, self.umax)
        dx = self.ki * e + self.kaw * (u - u_raw)
        return u, dx
