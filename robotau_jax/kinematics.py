r"""Kinematics of ROBOTAU (thesis §3.1–3.3, Apêndices B–D), pure JAX in float64.

Joint vector ``q = (θ, r, z)``: base rotation θ [rad], radial stroke r [m] of the horizontal
positioner, height z [m] of the vertical positioner. ``D`` [m] is the horizontal offset of the
vertical positioner from the base axis (Apêndice C: 135 mm).

Forward kinematics (eqs. 3–8, Denavit–Hartenberg parameters of Tabela 5)::

    ⁰T₃ = ROT(θ)·TRANS(d₂ = z)·TRANS(d₃ = r, a₃ = D)

          ⎡ −sθ  0  cθ   r·cθ − D·sθ ⎤
        = ⎢  cθ  0  sθ   D·cθ + r·sθ ⎥
          ⎢  0   1  0    z           ⎥
          ⎣  0   0  0    1           ⎦

Inverse kinematics (eqs. 19–25). With ``ρ = √(px² + py²)`` and ``φ = atan2(py, px)``,
eqs. 19–20 read ``r = ρ·cos(φ − θ)`` and ``D = ρ·sin(φ − θ)``, so a point is reachable
iff ``ρ ≥ D`` and

    branch +1 (r > 0):  θ = φ − asin(D/ρ),       r = +√(ρ² − D²)
    branch −1 (r < 0):  θ = φ − π + asin(D/ρ),   r = −√(ρ² − D²)
    both:               z = pz

Those are the thesis's eqs. 22 and 23 (its Tabela 6 picks between them by quadrant; the
closed form above needs no case analysis). θ is returned in the window
``(θ_ref − π, θ_ref + π]``; ``θ_ref = 0`` (the default) is the principal value, which is what
Apêndice B prints (−146.05° at (−500, −500) mm). Passing the centre of the joint range
(π/2 for the thesis's θ ∈ [0, π]) instead puts every in-range pose inside the range.

Jacobian ``J = ∂p/∂q`` (by ``jax.jacfwd``)::

        ⎡ −r·sθ − D·cθ   cθ   0 ⎤
    J = ⎢  r·cθ − D·sθ   sθ   0 ⎥ ,     det J = −r
        ⎣  0             0    1 ⎦

so the arm is singular only at r = 0, the boundary ρ = D of the reachable set.

Every function takes one point or joint vector; ``jax.vmap`` them for batches.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

D_THESIS = 0.135  # [m], Apêndice C; the same as ``preset().D``

__all__ = [
    "D_THESIS", "Workspace", "fk", "fk_transform", "ik", "jacobian", "joint_rates",
    "reachable", "within_limits", "workspace_grid", "wrap_angle",
]


def fk_transform(q: Float[ArrayLike, "3"], D: float = D_THESIS) -> Float[Array, "4 4"]:
    r"""Homogeneous transform ⁰T₃ of the end of the horizontal positioner (eq. 8).

    Columns 1–3 are the axes X₃, Y₃, Z₃ in the base frame (Z₃ points along the horizontal
    link, Y₃ up); column 4 is the position :func:`fk`.
    """
    q = jnp.asarray(q, dtype=float)
    theta, r, z = q[0], q[1], q[2]
    c, s = jnp.cos(theta), jnp.sin(theta)
    zero, one = jnp.zeros_like(theta), jnp.ones_like(theta)
    return jnp.stack([
        jnp.stack([-s, zero, c, r * c - D * s]),
        jnp.stack([c, zero, s, D * c + r * s]),
        jnp.stack([zero, one, zero, z]),
        jnp.stack([zero, zero, zero, one]),
    ])


def fk(q: Float[ArrayLike, "3"], D: float = D_THESIS) -> Float[Array, "3"]:
    r"""End-effector position ``p = (r·cθ − D·sθ, D·cθ + r·sθ, z)`` [m] (eqs. 7–8)."""
    q = jnp.asarray(q, dtype=float)
    theta, r, z = q[0], q[1], q[2]
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([r * c - D * s, D * c + r * s, z])


def jacobian(q: Float[ArrayLike, "3"], D: float = D_THESIS) -> Float[Array, "3 3"]:
    r"""``J[i, j] = ∂pᵢ/∂qⱼ`` of :func:`fk`, by forward-mode autodiff; ``det J = −r``."""
    return jax.jacfwd(fk)(jnp.asarray(q, dtype=float), D)


def joint_rates(q: Float[ArrayLike, "3"], pd: Float[ArrayLike, "3"], pdd: Float[ArrayLike, "3"],
                D: float = D_THESIS) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    r"""Joint velocity and acceleration ``(q̇, q̈)`` that give the Cartesian ``(ṗ, p̈)`` at ``q``.

    With ``e_r = (cθ, sθ)`` and ``e_θ = (−sθ, cθ)``, eq. 8 differentiates to
    ``ṗ_xy = (ṙ − D·θ̇)·e_r + r·θ̇·e_θ`` and
    ``p̈_xy = (r̈ − D·θ̈ − r·θ̇²)·e_r + (r·θ̈ + 2ṙ·θ̇ − D·θ̇²)·e_θ``, hence

        θ̇ = (ṗ·e_θ)/r,                 ṙ = ṗ·e_r + D·θ̇,                    ż = ṗz
        θ̈ = (p̈·e_θ − 2ṙθ̇ + Dθ̇²)/r,    r̈ = p̈·e_r + D·θ̈ + r·θ̇²,            z̈ = p̈z

    i.e. ``q̇ = J⁻¹ṗ`` and ``q̈ = J⁻¹(p̈ − J̇q̇)`` in closed form (singular at r = 0).
    """
    q, pd, pdd = (jnp.asarray(a, dtype=float) for a in (q, pd, pdd))
    theta, r = q[0], q[1]
    c, s = jnp.cos(theta), jnp.sin(theta)
    thd = (-s * pd[0] + c * pd[1]) / r
    rd = c * pd[0] + s * pd[1] + D * thd
    thdd = (-s * pdd[0] + c * pdd[1] - 2.0 * rd * thd + D * thd**2) / r
    rdd = c * pdd[0] + s * pdd[1] + D * thdd + r * thd**2
    return jnp.stack([thd, rd, pd[2]]), jnp.stack([thdd, rdd, pdd[2]])


def wrap_angle(theta: Float[ArrayLike, "..."], ref: float = 0.0) -> Float[Array, "..."]:
    r"""``θ + 2πk`` in ``(ref − π, ref + π]``."""
    theta = jnp.asarray(theta, dtype=float)
    return ref + math.pi - jnp.remainder(ref + math.pi - theta, 2.0 * math.pi)


def reachable(p: Float[ArrayLike, "3"], D: float = D_THESIS) -> Bool[Array, ""]:
    r"""Whether some joint vector reaches ``p``: ``ρ = √(px² + py²) ≥ D``."""
    p = jnp.asarray(p, dtype=float)
    return jnp.hypot(p[0], p[1]) >= D


def ik(p: Float[ArrayLike, "3"], D: float = D_THESIS, branch: int = 1,
       theta_ref: float = 0.0) -> Float[Array, "3"]:
    r"""Joint vector ``(θ, r, z)`` that places the end effector at ``p`` (eqs. 19–25).

    ``branch = +1``: ``θ = atan2(py, px) − asin(D/ρ)``, ``r = √(ρ² − D²)``;
    ``branch = −1``: ``θ = atan2(py, px) − π + asin(D/ρ)``, ``r = −√(ρ² − D²)``; ``z = pz``.
    θ is wrapped into ``(theta_ref − π, theta_ref + π]``. Unreachable points (``ρ < D``)
    give NaN in every component; test with :func:`reachable`.
    """
    if branch not in (1, -1):
        raise ValueError(f"ik: branch must be +1 (r > 0) or -1 (r < 0), got {branch!r}")
    p = jnp.asarray(p, dtype=float)
    px, py, pz = p[0], p[1], p[2]
    rho = jnp.hypot(px, py)
    ok = rho >= D
    # ρ = 0 is reachable only with D = 0 (θ is then arbitrary and atan2(0, 0) = 0 picks one);
    # the guard keeps D/ρ finite there and in the unreachable branch that `where` discards.
    safe_rho = jnp.where(rho > 0, rho, 1.0)
    alpha = jnp.arcsin(jnp.clip(jnp.where(ok, D / safe_rho, 0.0), -1.0, 1.0))
    # (ρ − D)(ρ + D) rather than ρ² − D²: no cancellation near the boundary ρ ≈ D.
    rr = jnp.sqrt(jnp.maximum((rho - D) * (rho + D), 0.0))
    phi = jnp.arctan2(py, px)
    if branch == 1:
        theta, r = phi - alpha, rr
    else:
        theta, r = phi - math.pi + alpha, -rr
    q = jnp.stack([wrap_angle(theta, theta_ref), r, pz])
    return jnp.where(ok, q, jnp.nan)


def _limits(params) -> tuple[Array, Array]:
    lo = jnp.asarray([params.theta_min, params.r_min, params.z_min], dtype=float)
    hi = jnp.asarray([params.theta_max, params.r_max, params.z_max], dtype=float)
    return lo, hi


def within_limits(q: Float[ArrayLike, "3"], params, tol: float = 1e-9) -> Bool[Array, ""]:
    r"""Whether ``θ_min ≤ θ ≤ θ_max``, ``r_min ≤ r ≤ r_max``, ``z_min ≤ z ≤ z_max``.

    ``tol`` [rad, m] absorbs round-off, so that an IK round trip of a pose on the boundary
    (the Apêndice C grid includes θ = π) still counts as inside. NaN is never inside.
    θ is compared as given: wrap it first (``ik(..., theta_ref=...)``) if it may be off by 2π.
    """
    q = jnp.asarray(q, dtype=float)
    lo, hi = _limits(params)
    return jnp.all((q >= lo - tol) & (q <= hi + tol))


class Workspace(NamedTuple):
    """A grid of joint vectors ``q`` (N, 3) and the positions ``p = fk(q)`` (N, 3) [m]."""

    q: Float[Array, "n 3"]
    p: Float[Array, "n 3"]


def _inclusive_range(lo: float, hi: float, step: float) -> np.ndarray:
    """MATLAB's ``lo:step:hi``: every ``lo + k·step ≤ hi`` (with round-off slack)."""
    if not step > 0:
        raise ValueError(f"workspace step must be > 0, got {step}")
    n = int(math.floor((hi - lo) / step + 1e-9)) + 1
    return lo + step * np.arange(n)


def workspace_grid(params=None, *, D: float | None = None, theta_step: float = math.pi / 22,
                   r_step: float = 0.020, z_step: float = 0.020) -> Workspace:
    r"""The Apêndice C grid ``θ = θ_min:π/22:θ_max, r = r_min:20 mm:r_max, z = z_min:20 mm:z_max``.

    Limits and ``D`` come from ``params`` (default ``preset()``, i.e. θ ∈ [0, π],
    r ∈ [0.27, 0.71] m, z ∈ [0.175, 0.86] m, D = 0.135 m): 23 × 23 × 35 = 18 515 points,
    z stopping at 0.855 m as MATLAB's ``175:20:860`` does.
    """
    if params is None:
        from .params import preset

        params = preset()
    D = float(params.D) if D is None else float(D)
    th = _inclusive_range(float(params.theta_min), float(params.theta_max), theta_step)
    r = _inclusive_range(float(params.r_min), float(params.r_max), r_step)
    z = _inclusive_range(float(params.z_min), float(params.z_max), z_step)
    grid = np.stack(np.meshgrid(th, r, z, indexing="ij"), axis=-1).reshape(-1, 3)
    q = jnp.asarray(grid)
    return Workspace(q=q, p=jax.vmap(fk, in_axes=(0, None))(q, D))
