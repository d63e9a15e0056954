r"""The static equilibrium of any model: the rest state whose motor encoders read a given
link position, and the constant voltages that hold it there.

At rest every acceleration vanishes. With the motor angles pinned to the encoder reading,
θ1j = N_j·x_j, the 12 equations

    q̈(q, q̇ = 0, U) = 0   (9),        q_motor − N·x = 0   (3)

determine the 9 coordinates q and the 3 voltages U. Every model here is linear in (q, U) at
rest, so Newton's method from the unstretched guess converges in one step (the extra steps
cost nothing and absorb round-off). Pure JAX: it vmaps over parameter sets and is
differentiable in them, which identification needs (the belt pre-stretch under gravity depends
on the unknown stiffnesses).

On the ``lagrange`` model only the z drive carries a load: its belts stretch by
m2·g/KT2v and m2·g·rp3v/KT1v, so the carriage hangs m2·g·(1/KT2v + rp3v²/KT1v) below what the
encoder reports, and the hold voltage is U_v = (Ra/Kt)·m2·g/N_v (14.6 V with the default
parameters). On the ``thesis`` model (eqs. 77–79 as written) the vertical hold voltage is
m2·g·Ra/(i·Kt) ≈ 635 V, above any limit, because there the carriage weight acts on θ2v as a
torque without the pulley radius (``docs/model.md``, erratum 5).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import rigid_body
from .drive import link_force_to_voltage, motor_to_link_ratio
from .layout import MOTOR, N_Q, drive_coordinates
from .params import Params


def hold_voltage(p: Params, link) -> Float[Array, "3"]:
    """Voltages that hold the rigid arm at rest at ``link``: gravity only,
    ``U_v = (Ra/Kt)·m2·g/N_v``, 0 for θ and r. The first guess of :func:`static_equilibrium`."""
    link = jnp.asarray(link, float)
    return link_force_to_voltage(p, rigid_body.gravity(p, link), jnp.zeros(3))


def static_equilibrium(model, p: Params, link, *, iters: int = 4
                       ) -> tuple[Float[Array, " ny"], Float[Array, "3"]]:
    r"""``(y_eq, u_eq)``: the rest state of ``model`` whose motor encoders read ``link``
    (θ1j = N_j·link_j) and the constant voltages that hold it there."""
    link = jnp.asarray(link, float)
    n_y = model.n_y
    theta1 = motor_to_link_ratio(p) * link
    motor = jnp.array(MOTOR)

    def residual(w):
        q, u = w[:N_Q], w[N_Q:]
        y = jnp.concatenate([q, jnp.zeros(n_y - N_Q)])
        acc = model(p, y, u)[N_Q:2 * N_Q]
        return jnp.concatenate([acc, q[motor] - theta1])

    w = jnp.concatenate([drive_coordinates(p, link), hold_voltage(p, link)])
    for _ in range(iters):
        jac = jax.jacfwd(residual)(w)
        w = w - jnp.linalg.solve(jac, residual(w))
    y = jnp.concatenate([w[:N_Q], jnp.zeros(n_y - N_Q)])
    return y, w[N_Q:]


__all__ = ["hold_voltage", "static_equilibrium"]
