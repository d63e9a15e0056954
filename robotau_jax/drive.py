r"""Per-joint drive constants: the ratios, motor constants and limits of the three drives.

Each drive ``j ∈ (b, h, v)`` turns motor angle into link coordinate through two belt
stages. With the belts unstretched

    θ1j = N_j·x_j,   θ2j = N2_j·x_j,
    N = (ib², ih/rp3h, iv/rp3v),   N2 = (ib, 1/rp3h, 1/rp3v),

with x = (θ, r, z). A controller that reads the motor encoders sees ``θ1/N``; the reflected
inertia and damping of a drive with rigid belts follow from the same ratios by virtual work.
Every array here is ordered (b, h, v).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .params import JOINTS, Params


def motor_to_link_ratio(p: Params) -> Float[Array, "3"]:
    """N_j with θ1j = N_j·(link coordinate j) when the belts are unstretched."""
    return jnp.stack([p.ib**2, p.ih / p.rp3h, p.iv / p.rp3v])


def shaft_to_link_ratio(p: Params) -> Float[Array, "3"]:
    """N2_j with θ2j = N2_j·(link coordinate j) when the second belt is unstretched."""
    return jnp.stack([p.ib, 1.0 / p.rp3h, 1.0 / p.rp3v])


def voltage_limits(p: Params) -> Float[Array, "3"]:
    """±Umax_j = Ra_j·Imax_j [V]."""
    return p.stack("Umax")


def motor_constants(p: Params) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """(Kt, Ra) per motor."""
    return p.stack("Kt"), p.stack("Ra")


def drive_reflected(p: Params) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    r"""Inertia and viscous damping of each drive reflected to its link, belts taken rigid.

    With θ1 = N·x and θ2 = N2·x:  M_j = (Jm+Jp1)·N² + (Jp2+Jp3)·N2² + Jp4·s,
    B_j = (cm+c1)·N² + c2·N2² + c3·s, where s = 1 (base) or 1/rp4² (r, z).
    """
    n1 = motor_to_link_ratio(p)
    n2 = shaft_to_link_ratio(p)
    m, b = [], []
    for k, j in enumerate(JOINTS):
        s = 1.0 if j == "b" else 1.0 / p.joint("rp4", j) ** 2
        m.append((p.joint("Jm", j) + p.joint("Jp1", j)) * n1[k] ** 2
                 + (p.joint("Jp2", j) + p.joint("Jp3", j)) * n2[k] ** 2 + p.joint("Jp4", j) * s)
        b.append((p.joint("cm", j) + p.joint("c1", j)) * n1[k] ** 2
                 + p.joint("c2", j) * n2[k] ** 2 + p.joint("c3", j) * s)
    return jnp.stack(m), jnp.stack(b)


def link_force_to_voltage(p: Params, tau_link, motor_speed) -> Float[Array, "3"]:
    r"""Armature voltage that makes the motor deliver link force ``τ`` at motor speed ω1:
    τ_m = τ/N (virtual work through rigid belts), U = (Ra/Kt)·τ_m + Kt·ω1 (eq. 44 inverted)."""
    kt, ra = motor_constants(p)
    return ra / kt * tau_link / motor_to_link_ratio(p) + kt * motor_speed


__all__ = ["drive_reflected", "link_force_to_voltage", "motor_constants", "motor_to_link_ratio",
           "shaft_to_link_ratio", "voltage_limits"]
