r"""Link-space references ``t -> (q_ref, q̇_ref, q̈_ref)`` for controllers in the loop.

q = (θ, r, z) in rad and m. A reference is a pure, jit-able function of time; sampled ones
interpolate linearly (position, velocity and acceleration each).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

RefValue = tuple[Float[Array, "3"], Float[Array, "3"], Float[Array, "3"]]


class AbstractReference(eqx.Module):
    """A link reference: position, velocity and acceleration at time ``t``."""

    @abc.abstractmethod
    def __call__(self, t) -> RefValue:
        """(q_ref, q̇_ref, q̈_ref) at ``t``."""


class StepReference(AbstractReference):
    """``q0`` before ``t_step``, ``q1`` after (velocity and acceleration references zero)."""

    q0: Float[Array, "3"]
    q1: Float[Array, "3"]
    t_step: float = 0.0

    def __call__(self, t):
        q = jnp.where(t >= self.t_step, jnp.asarray(self.q1, float), jnp.asarray(self.q0, float))
        z = jnp.zeros(3)
        return q, z, z


class SampledReference(AbstractReference):
    """A reference tabulated at ``ts`` (e.g. an LSPB line mapped through the IK)."""

    ts: Float[Array, " n"]
    q: Float[Array, "n 3"]
    qd: Float[Array, "n 3"]
    qdd: Float[Array, "n 3"]

    def __call__(self, t):
        interp = jax.vmap(lambda col: jnp.interp(t, self.ts, col), in_axes=1)
        return interp(self.q), interp(self.qd), interp(self.qdd)


class CosineReference(AbstractReference):
    r"""Out-and-back reference ``q(t) = q0 + Δ·(1 − cos(2πt/T))/2``: at rest at t = 0 and T."""

    q0: Float[Array, "3"]
    dq: Float[Array, "3"]
    period: float = 16.0

    def __call__(self, t):
        w = 2.0 * jnp.pi / self.period
        q = self.q0 + self.dq * 0.5 * (1.0 - jnp.cos(w * t))
        qd = self.dq * (0.5 * w) * jnp.sin(w * t)
        qdd = self.dq * (0.5 * w * w) * jnp.cos(w * t)
        return q, qd, qdd


__all__ = ["AbstractReference", "CosineReference", "SampledReference", "StepReference"]
