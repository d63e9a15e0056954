r"""Friction laws shared by every axis model (ROBOTAU joints and the EMPS axis).

Viscous:  F = c·v.

Coulomb, smoothed so that the dynamics stay differentiable and the ODE non-stiff:

    F = Fc · tanh(v / v_eps)

which equals Fc·sign(v) to within 1 − tanh(3) ≈ 0.5 % once |v| > 3·v_eps. The default
``v_eps`` is small against the joint speeds of interest (1e-3 in the coordinate's units
per second) and is documented wherever it is used.

Asymmetric Coulomb (the EMPS axis, whose friction depends on the direction of motion):
see :func:`coulomb_asym`.
"""

from __future__ import annotations

import jax.numpy as jnp

V_EPS = 1e-3


def viscous(c, v):
    """Viscous friction force/torque ``c·v``."""
    return c * v


def coulomb(Fc, v, v_eps=V_EPS):
    """Smooth Coulomb friction ``Fc·tanh(v/v_eps)`` (→ Fc·sign(v) as v_eps → 0)."""
    return Fc * jnp.tanh(v / v_eps)


def coulomb_asym(Fc_pos, Fc_neg, v, v_eps=V_EPS):
    """Direction-dependent Coulomb friction: → +Fc_pos for v > 0, → −Fc_neg for v < 0.

    Written as the blend ``s⁺·Fc_pos − s⁻·Fc_neg`` with ``s± = ½(1 ± tanh(v/v_eps))·|tanh(v/v_eps)|``
    so that it is smooth, zero at v = 0 and exact away from it.
    """
    s = jnp.tanh(v / v_eps)
    a = jnp.abs(s)
    return 0.5 * (1 + s) * a * Fc_pos - 0.5 * (1 - s) * a * Fc_neg


def viscous_asym(c_pos, c_neg, v, v_eps=V_EPS):
    """Direction-dependent viscous friction: ``c_pos·v`` for v > 0, ``c_neg·v`` for v < 0.

    The coefficient is blended with ``tanh(v/v_eps)`` rather than switched, so the force
    stays smooth; as the blend only matters where |v| < 3·v_eps, where ``c·v`` is tiny
    anyway, this differs from the switched law by less than ``max(c)·3·v_eps``.
    """
    s = jnp.tanh(v / v_eps)
    return (0.5 * (1 + s) * c_pos + 0.5 * (1 - s) * c_neg) * v
