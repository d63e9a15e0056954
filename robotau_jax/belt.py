r"""The toothed-belt transmission of one joint: two elastic belts between three inertias.

For joint ``j`` with coordinates ``(θ1, θ2, x)``: motor shaft θ1 (with pulley 1), the
intermediate shaft θ2 (pulleys 2 and 3) and the link coordinate ``x`` (θ for the base,
r or z for the carriages), the thesis's energy functions (eqs. 50–52, 57–59) are

    T_belt = ½(Jm + Jp1)·θ̇1² + ½(Jp2 + Jp3)·θ̇2² + ½·Jp4·φ̇²
    V_belt = ½·KT1·(θ2 − θ1/i)² + ½·KT2·s²
    F_belt = ½(cm + c1)·θ̇1² + ½·c2·θ̇2² + ½·c3·φ̇²           (Rayleigh dissipation)

where φ is the rotation of pulley 4 and s the stretch of the second belt:

    base (b):        φ = θ,          s = θ − θ2/i          [rad]   KT2 in N·m/rad
    carriage (h, v): φ = x / rp4,    s = rp3·θ2 − x        [m]     KT2 in N/m

Jm and cm live on the motor shaft with pulley 1, so they enter only as the sums Jm + Jp1
and cm + c1: the data of any experiment can identify only those sums.
"""

from __future__ import annotations

import jax.numpy as jnp

from .params import Params


def stretches(p: Params, j: str, th1, th2, x):
    """Belt deflections ``(e1, e2)``: first belt [rad], second belt [rad] (b) or [m] (h, v)."""
    i = p.joint("i", j)
    e1 = th2 - th1 / i
    e2 = x - th2 / i if j == "b" else p.joint("rp3", j) * th2 - x
    return e1, e2


def pulley4_rate(p: Params, j: str, xd):
    """Angular speed of pulley 4 [rad/s] for a link speed ``xd``."""
    return xd if j == "b" else xd / p.joint("rp4", j)


def kinetic(p: Params, j: str, th1d, th2d, xd):
    """Kinetic energy of the drive's rotating parts (motor included) [J]."""
    return 0.5 * ((p.joint("Jm", j) + p.joint("Jp1", j)) * th1d**2
                  + (p.joint("Jp2", j) + p.joint("Jp3", j)) * th2d**2
                  + p.joint("Jp4", j) * pulley4_rate(p, j, xd) ** 2)


def potential(p: Params, j: str, th1, th2, x):
    """Elastic energy stored in the two belts [J]."""
    e1, e2 = stretches(p, j, th1, th2, x)
    return 0.5 * p.joint("KT1", j) * e1**2 + 0.5 * p.joint("KT2", j) * e2**2


def dissipation(p: Params, j: str, th1d, th2d, xd):
    """Rayleigh dissipation function of the drive's viscous damping [W/2]."""
    return 0.5 * ((p.joint("cm", j) + p.joint("c1", j)) * th1d**2
                  + p.joint("c2", j) * th2d**2
                  + p.joint("c3", j) * pulley4_rate(p, j, xd) ** 2)


def forces(p: Params, j: str, th1, th2, x):
    """Elastic generalized forces ``−∂V_belt/∂(θ1, θ2, x)``, written out (tested against autodiff)."""
    i = p.joint("i", j)
    e1, e2 = stretches(p, j, th1, th2, x)
    k1e1 = p.joint("KT1", j) * e1
    k2e2 = p.joint("KT2", j) * e2
    if j == "b":
        return jnp.stack([k1e1 / i, -k1e1 + k2e2 / i, -k2e2])
    rp3 = p.joint("rp3", j)
    return jnp.stack([k1e1 / i, -k1e1 - k2e2 * rp3, k2e2])


def damping(p: Params, j: str, th1d, th2d, xd):
    """Viscous generalized forces ``−∂F_belt/∂(θ̇1, θ̇2, ẋ)``."""
    s = 1.0 if j == "b" else 1.0 / p.joint("rp4", j) ** 2
    return -jnp.stack([(p.joint("cm", j) + p.joint("c1", j)) * th1d,
                       p.joint("c2", j) * th2d,
                       p.joint("c3", j) * s * xd])


def reflected_inertia(p: Params, j: str):
    """Diagonal inertia of ``(θ1, θ2, x)`` due to the drive: (Jm+Jp1, Jp2+Jp3, Jp4 or Jp4/rp4²)."""
    s = 1.0 if j == "b" else 1.0 / p.joint("rp4", j) ** 2
    return jnp.stack([p.joint("Jm", j) + p.joint("Jp1", j),
                      p.joint("Jp2", j) + p.joint("Jp3", j),
                      p.joint("Jp4", j) * s])
