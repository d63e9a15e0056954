r"""LSPB: linear segments with parabolic blends (thesis §3.3, eqs. 26–40), pure JAX.

From ``x₀`` to ``x₁`` in ``t_f`` seconds, at rest at both ends, with blend time ``t_b``,
``Δ = x₁ − x₀``, cruise velocity ``v = Δ/(t_f − t_b)`` and blend acceleration ``A = v/t_b``::

    0 ≤ t ≤ t_b:          x = x₀ + A·t²/2                     ẋ = A·t        ẍ = A     (32–34)
    t_b ≤ t ≤ t_f − t_b:  x = (x₁ + x₀ − v·t_f)/2 + v·t       ẋ = v          ẍ = 0     (35–37)
    t_f − t_b ≤ t ≤ t_f:  x = x₁ − A·(t_f − t)²/2             ẋ = A·(t_f−t)  ẍ = −A    (38–40)

(eq. 38 writes the last line as ``x₁ − A(t² + t_f²)/2 + A·t_f·t``, the same polynomial).
The thesis's default is ``t_b = t_f/4`` (eqs. 27–29), which gives its eq. 30,
``v = 2Δ/(t₃ + t₂ − t₁)`` with ``t₁ = t_b``, ``t₂ = t_f − t_b``, ``t₃ = t_f``, and eq. 31.
Given a cruise speed ``|v|`` instead, ``t_b = t_f − |Δ|/|v|``, which is a blend
(``0 < t_b ≤ t_f/2``) only under constraint (26): ``|Δ|/|v| < t_f ≤ 2|Δ|/|v|``.
Position and velocity are continuous (C¹); the acceleration jumps at 0, t_b, t_f − t_b, t_f.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float


class LSPB(eqx.Module):
    r"""LSPB profile(s) from ``x0`` to ``x1`` in ``tf`` with blend time ``tb`` (eqs. 32–40).

    ``x0``, ``x1`` and ``tb`` broadcast (one profile per component). Before 0 the profile
    rests at ``x0``, after ``tf`` at ``x1``. Build it with :func:`lspb`, which checks the inputs.
    """

    x0: Float[Array, "*n"]
    x1: Float[Array, "*n"]
    tf: Float[Array, ""]
    tb: Float[Array, "*n"]

    @property
    def v(self) -> Float[Array, "*n"]:
        """Cruise velocity ``v = Δ/(t_f − t_b)`` (eq. 30 when ``t_b = t_f/4``)."""
        return (self.x1 - self.x0) / (self.tf - self.tb)

    @property
    def A(self) -> Float[Array, "*n"]:
        """Blend acceleration ``A = v/t_b`` (eq. 31)."""
        return self.v / self.tb

    def position(self, t: Float[ArrayLike, ""]) -> Float[Array, "*n"]:
        tc = _clamp(t, self.tf)
        v, A = self.v, self.A
        first = self.x0 + 0.5 * A * tc**2
        cruise = 0.5 * (self.x1 + self.x0 - v * self.tf) + v * tc
        last = self.x1 - 0.5 * A * (self.tf - tc) ** 2
        return jnp.where(tc < self.tb, first, jnp.where(tc <= self.tf - self.tb, cruise, last))

    def velocity(self, t: Float[ArrayLike, ""]) -> Float[Array, "*n"]:
        tc = _clamp(t, self.tf)
        v, A = self.v, self.A
        v = jnp.broadcast_to(v, jnp.shape(A))
        # outside [0, tf] the clipped time makes A·t and A·(tf − t) vanish: at rest, as required
        return jnp.where(tc < self.tb, A * tc, jnp.where(tc <= self.tf - self.tb, v, A * (self.tf - tc)))

    def acceleration(self, t: Float[ArrayLike, ""]) -> Float[Array, "*n"]:
        t = jnp.asarray(t, dtype=float)
        A = self.A
        acc = jnp.where(t < self.tb, A, jnp.where(t <= self.tf - self.tb, 0.0, -A))
        return jnp.where((t < 0) | (t > self.tf), 0.0, acc)

    def __call__(self, t: Float[ArrayLike, ""]):
        """``(x, ẋ, ẍ)`` at time ``t``."""
        return self.position(t), self.velocity(t), self.acceleration(t)


def _clamp(t, tf):
    """``t`` clamped to [0, tf]. Not ``jnp.clip``: its derivative is ½ at the bounds, which
    would halve the autodiff acceleration at t = 0 and t = tf."""
    t = jnp.asarray(t, dtype=float)
    return jnp.where(t < 0.0, 0.0, jnp.where(t > tf, tf, t))


def lspb(x0: Float[ArrayLike, "*n"], x1: Float[ArrayLike, "*n"], tf: float, *,
         tb: float | None = None, v: float | None = None) -> LSPB:
    r"""An LSPB from ``x0`` to ``x1`` in ``tf`` seconds (call outside ``jit``: it checks values).

    Give at most one of

    * ``tb``: the blend time, ``0 < t_b ≤ t_f/2`` (default ``t_f/4``, eq. 27);
    * ``v``: the cruise speed ``|v| > 0``; then ``t_b = t_f − |Δ|/|v|``, and constraint (26),
      ``|Δ|/|v| < t_f ≤ 2|Δ|/|v|``, must hold or ``ValueError`` says which ``t_f`` would do.
      A component with ``Δ = 0`` stays at rest whatever ``v``.
    """
    tf_f = check_duration(tf)
    x0 = jnp.asarray(x0, dtype=float)
    x1 = jnp.asarray(x1, dtype=float)
    if tb is not None and v is not None:
        raise ValueError("lspb: give the blend time tb or the cruise speed v, not both")
    if v is None:
        tb_a = np.full(np.broadcast_shapes(x0.shape, x1.shape), tf_f / 4.0 if tb is None else tb,
                       dtype=float)
        if not np.all(np.isfinite(tb_a)) or np.any(tb_a <= 0) or np.any(tb_a > tf_f / 2):
            raise ValueError(f"LSPB blend time tb must satisfy 0 < tb <= tf/2 = {tf_f / 2:g} s, "
                             f"got tb = {tb}")
    else:
        speed = np.abs(np.asarray(v, dtype=float))
        if not np.all(np.isfinite(speed)) or np.any(speed <= 0):
            raise ValueError(f"LSPB cruise speed v must be finite and non-zero, got v = {v}")
        delta = np.abs(np.asarray(x1) - np.asarray(x0))
        speed = np.broadcast_to(speed, delta.shape)
        moving = delta > 0
        lo = np.where(moving, delta / speed, 0.0)
        hi = np.where(moving, 2.0 * delta / speed, np.inf)
        bad = moving & ~((lo < tf_f) & (tf_f <= hi))
        if np.any(bad):
            lo_b, hi_b = np.max(lo[bad]), np.min(hi[bad])
            raise ValueError(
                f"LSPB constraint (26) |Δ|/v < tf <= 2|Δ|/v violated: with |Δ| = "
                f"{_fmt(delta[bad])} and v = {_fmt(speed[bad])} the duration must lie in "
                f"({lo_b:.6g}, {hi_b:.6g}] s, got tf = {tf_f:g} s"
                + (" (no single tf fits every component)" if lo_b >= hi_b else ""))
        tb_a = np.where(moving, tf_f - lo, tf_f / 4.0)
    return LSPB(x0=x0, x1=x1, tf=jnp.asarray(tf_f), tb=jnp.asarray(tb_a))


def _fmt(a) -> str:
    a = np.asarray(a)
    return f"{a.item():.6g}" if a.size == 1 else np.array2string(a, precision=6)


def check_duration(tf) -> float:
    try:
        tf_f = float(tf)
    except (TypeError, ValueError):
        raise ValueError(f"duration tf must be a number of seconds, got {tf!r}") from None
    if not (math.isfinite(tf_f) and tf_f > 0):
        raise ValueError(f"duration tf must be finite and > 0 s, got {tf_f:g}")
    return tf_f


# -------------------------------------------------------------------------------------- paths


__all__ = ["LSPB", "check_duration", "lspb"]
