r"""Rigid-body dynamics of the arm in the link coordinates q = (θ, r, z) (eqs. 70–76).

    T_arm = ½(Izz1 + Izz2)·θ̇² + ½·m2·[ṙ² + (r² + D²)·θ̇² + 2·D·ṙ·θ̇] + ½·m2·ż²
    V_arm = m2·g·z

Lagrange's equations give D(q)·q̈ + C(q, q̇) + G(q) = τ (eq. 76) with

    D(q) = [[Izz1 + Izz2 + m2(D² + r²), m2·D, 0],
            [m2·D,                      m2,   0],
            [0,                         0,    m2]]
    C(q, q̇) = [2·m2·r·ṙ·θ̇,  −m2·r·θ̇²,  0]
    G(q)    = [0, 0, m2·g]

The vertical positioner (m1, Izz1) turns with the base but does not translate, which is
why m1 does not appear.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .params import Params


def kinetic(p: Params, q: Float[Array, "3"], qd: Float[Array, "3"]):
    """Kinetic energy of the links [J]."""
    r = q[1]
    th_d, r_d, z_d = qd
    return (0.5 * (p.Izz1 + p.Izz2) * th_d**2
            + 0.5 * p.m2 * (r_d**2 + (r**2 + p.D**2) * th_d**2 + 2 * p.D * r_d * th_d)
            + 0.5 * p.m2 * z_d**2)


def potential(p: Params, q: Float[Array, "3"]):
    """Gravitational potential energy [J] (g acts along −z)."""
    return p.m2 * p.g * q[2]


def mass_matrix(p: Params, q: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """D(q) of eq. 76."""
    r = q[1]
    d00 = p.Izz1 + p.Izz2 + p.m2 * (p.D**2 + r**2)
    mD = p.m2 * p.D
    z = jnp.zeros_like(d00)
    return jnp.stack([jnp.stack([d00, mD, z]),
                      jnp.stack([mD, p.m2 + z, z]),
                      jnp.stack([z, z, p.m2 + z])])


def coriolis(p: Params, q: Float[Array, "3"], qd: Float[Array, "3"]) -> Float[Array, "3"]:
    """C(q, q̇) of eq. 76 (centrifugal and Coriolis terms)."""
    r = q[1]
    th_d, r_d, _ = qd
    return jnp.stack([2 * p.m2 * r * r_d * th_d, -p.m2 * r * th_d**2, jnp.zeros_like(r)])


def gravity(p: Params, q: Float[Array, "3"]) -> Float[Array, "3"]:
    """G(q) of eq. 76."""
    z = jnp.zeros_like(q[2])
    return jnp.stack([z, z, p.m2 * p.g + z])


def inverse_dynamics(p: Params, q, qd, qdd) -> Float[Array, "3"]:
    """Link forces τ = D(q)·q̈ + C(q, q̇) + G(q) (used by computed-torque control)."""
    return mass_matrix(p, q) @ qdd + coriolis(p, q, qd) + gravity(p, q)
