"""State layout shared by every ROBOTAU model, and helpers to build initial states."""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, Float

from .params import JOINTS, Params

N_Q = 9
Q_NAMES = ("theta_mb", "theta_2b", "theta", "theta_mh", "theta_2h", "r",
           "theta_mv", "theta_2v", "z")
MOTOR = (0, 3, 6)   # motor shafts θ1b, θ1h, θ1v
SHAFT = (1, 4, 7)   # intermediate shafts θ2b, θ2h, θ2v
LINK = (2, 5, 8)    # links θ, r, z

# Mid-workspace (θ at the centre of [0, π], r and z at 0.5 m): where linearizations, step
# responses and benchmarks are taken unless told otherwise.
OPERATING_POINT = (math.pi / 2, 0.5, 0.5)


def drive_coordinates(p: Params, link: Float[Array, "3"]) -> Float[Array, "9"]:
    """Generalized coordinates with unstretched belts for link positions (θ, r, z).

    θ2 follows the link through the second belt (θ2b = ib·θ; θ2h = r/rp3h) and the motor
    follows θ2 through the first (θ1 = i·θ2).
    """
    th, r, z = link
    th2 = jnp.stack([p.ib * th, r / p.rp3h, z / p.rp3v])
    th1 = p.stack("i") * th2
    return jnp.stack([th1[0], th2[0], th, th1[1], th2[1], r, th1[2], th2[2], z])


def rest_state(p: Params, link, *, n_extra: int = 0) -> Float[Array, "n"]:
    """State at rest at link positions (θ, r, z) with belts unstretched (gravity not balanced)."""
    q = drive_coordinates(p, jnp.asarray(link, dtype=float))
    return jnp.concatenate([q, jnp.zeros(N_Q + n_extra)])


def initial_state(model, p: Params, link=OPERATING_POINT, link_velocity=(0.0, 0.0, 0.0)):
    """A state for ``model`` at link positions/velocities, belts unstretched, motors in step."""
    link = jnp.asarray(link, dtype=float)
    q = drive_coordinates(p, link)
    qd = drive_coordinates(p, jnp.asarray(link_velocity, dtype=float))
    return jnp.concatenate([q, qd, jnp.zeros(model.n_y - 2 * N_Q)])


__all__ = ["JOINTS", "LINK", "MOTOR", "N_Q", "OPERATING_POINT", "Q_NAMES", "SHAFT", "drive_coordinates",
           "initial_state", "rest_state"]
