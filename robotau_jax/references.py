r"""Link-space references ``t -> (q_ref, q̇_ref, q̈_ref)`` for controllers in the loop.

q = (θ, r, z) in rad and m. A reference is a pure, jit-able function of time; sampled ones
interpolate linearly (position, velocity and acceleration each).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class Reference(eqx.Module):
    def __call__(self, t) -> tuple[Float[Array, "3"], Float[Array, "3"], Float[Array, "3"]]:
        raise NotImplementedError


class StepReference(Reference):
    """``q0`` before ``t_step``, ``q1`` after (velocity and acceleration references zero)."""

    q0: Float[Array, "3"]
    q1: Float[Array, "3"]
    t_step: float = 0.0

    def __call__(self, t):
        q = jnp.where(t >= self.t_step, jnp.asarray(self.q1, float), jnp.asarray(self.q0, float))
        z = jnp.zeros(3)
        return q, z, z


class SampledReference(Reference):
    """A reference tabulated at ``ts`` (e.g. an LSPB line mapped through the IK)."""

    ts: Float[Array, " n"]
    q: Float[Array, "n 3"]
    qd: Float[Array, "n 3"]
    qdd: Float[Array, "n 3"]

    def __call__(self, t):
        interp = jax.vmap(lambda col: jnp.interp(t, self.ts, col), in_axes=1)
        return interp(self.q), interp(self.qd), interp(self.qdd)
