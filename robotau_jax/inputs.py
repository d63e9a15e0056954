r"""Open-loop inputs: armature voltages ``u(t) = (Ub, Uh, Uv)`` [V] as pure functions of time.

An input is an immutable pytree, so a batch of inputs vmaps and a sampled input's values can
be differentiated. :func:`robotau_jax.simulate.simulate` asks an input for its jump times,
so that the step-size controller steps onto every discontinuity instead of across it.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

_JOINT_ALIASES = {"b": 0, "base": 0, "theta": 0, "h": 1, "horizontal": 1, "r": 1,
                  "v": 2, "vertical": 2, "z": 2}


def joint_index(joint: str) -> int:
    """0, 1, 2 for ``base|horizontal|vertical`` (or ``b|h|v``, ``theta|r|z``)."""
    try:
        return _JOINT_ALIASES[joint]
    except KeyError:
        raise ValueError(f"unknown joint {joint!r}; use base|horizontal|vertical (or b|h|v)") from None


class AbstractInput(eqx.Module):
    """Armature voltages as a function of time."""

    @abc.abstractmethod
    def __call__(self, t) -> Float[Array, "3"]:
        """u(t) [V]."""

    def jump_times(self) -> Float[Array, " m"] | None:
        """Times where u(t) jumps (the step-size controller steps onto them), or None."""
        return None


class ConstantInput(AbstractInput):
    u: Float[Array, "3"]

    def __call__(self, t):
        return jnp.asarray(self.u, dtype=float)


class SampledInput(AbstractInput):
    r"""Voltages sampled at times ``ts``.

    ``hold="zoh"`` (zero-order hold, what a DAC does): u(t) = u_k for t_k ≤ t < t_{k+1};
    the solver is told every sample time, so it never steps across a jump.
    ``hold="linear"``: linear interpolation between samples (smooth input, larger steps).
    """

    ts: Float[Array, " n"]
    us: Float[Array, "n 3"]
    hold: str = eqx.field(static=True, default="zoh")

    def __call__(self, t):
        if self.hold == "linear":
            return jax.vmap(lambda col: jnp.interp(t, self.ts, col), in_axes=1)(self.us)
        k = jnp.clip(jnp.searchsorted(self.ts, t, side="right") - 1, 0, self.ts.shape[0] - 1)
        return self.us[k]

    def jump_times(self):
        return self.ts[1:] if self.hold == "zoh" else None


def step_input(joint: str, volts: float, t_step: float = 0.0) -> AbstractInput:
    """A voltage step on one joint (``"base"|"horizontal"|"vertical"`` or ``b|h|v``) at ``t_step``."""
    k = joint_index(joint)
    u = jnp.zeros(3).at[k].set(volts)
    if t_step <= 0.0:
        return ConstantInput(u)
    return SampledInput(jnp.array([0.0, t_step]), jnp.stack([jnp.zeros(3), u]), hold="zoh")


__all__ = ["AbstractInput", "ConstantInput", "SampledInput", "joint_index", "step_input"]
