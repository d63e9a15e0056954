r"""Trajectories (thesis §3.3, Apêndices E–F), pure JAX in float64: Cartesian paths timed by
an LSPB (:mod:`robotau_jax.lspb`, eqs. 26–40) and mapped to the joints through the IK.

Cartesian paths mapped to joints
--------------------------------
A path is ``p(t) = P(s(t))`` with ``s`` an LSPB from 0 to 1; ``ṗ``, ``p̈`` come from
forward-mode autodiff in t. Joint references come from the inverse kinematics,
``q(t) = ik(p(t))``, and ``q̇ = J⁻¹ṗ``, ``q̈ = J⁻¹(p̈ − J̇q̇)`` in closed form
(:func:`robotau_jax.kinematics.joint_rates`) — exact, with no finite differences, and much
cheaper to compile than differentiating through the IK.

* Line (Apêndice E): ``P(s) = p₀ + s·(p₁ − p₀)``. The thesis drives x by LSPB and sets
  ``y = a·x + b``; as y is affine in x that is the same curve and the same timing.
* Arc, ``parametrization="angle"``: a circle about the vertical axis through ``centre``,
  ``φ = φ₀ + s·Δφ``, ``(x, y) = c + R(cos φ, sin φ)``, ``z = z₀ + s·(z₁ − z₀)`` (a helix when
  the heights differ).
* Arc, ``parametrization="x"`` (Apêndice F): x by LSPB, ``y = c_y ± √(R² − (x − c_x)²)``,
  z by LSPB; only for arcs that stay on one side of ``y = c_y``. The thesis's own arc has
  ``c = 0``, start ``(xᵢ, |x_f|)``, end ``(x_f, xᵢ)``, ``R = √(xᵢ² + x_f²)``, with
  ``xᵢ = 400 mm``, ``x_f = −135 mm``.

Units are SI (m, s, rad); the thesis's appendices are in mm.

Every trajectory object is an ``eqx.Module`` whose ``__call__(t)`` returns the joint reference
``JointRef(q, qd, qdd)``; it is jit- and vmap-friendly, for use as a tracking reference.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .kinematics import D_THESIS, fk, ik, joint_rates, within_limits
from .lspb import LSPB, lspb

__all__ = [
    "ArcPath", "CartesianRef", "CartesianTrajectory", "JointRef",
    "JointTrajectory", "LSPB", "LinePath", "Samples", "THESIS_ARC", "THESIS_DURATION",
    "THESIS_LINE", "XArcPath", "arc_trajectory", "joint_trajectory", "line_trajectory",
    "lspb", "thesis_arc", "thesis_line",
]

THESIS_DURATION = 16.0  # [s], t_f of Apêndices E and F
# Apêndice E: x from 500 to −135 mm, y = a·x + b with a = −365/635, b = 135·a + 500, z = 175 mm,
# i.e. y(500) = 135 and y(−135) = 500 mm: from (θ, r) = (0, 0.5 m) to (π/2, 0.5 m).
THESIS_LINE = ((0.500, 0.135, 0.175), (-0.135, 0.500, 0.175))
# Apêndice F: xi = 400, xf = −135 mm, R = √(xi² + xf²), y = √(R² − x²), z = 175 mm,
# i.e. from (400, 135) to (−135, 400) mm on a circle about the base axis: r = 0.4 m throughout.
THESIS_ARC = ((0.400, 0.135, 0.175), (-0.135, 0.400, 0.175))
THETA_REF = math.pi / 2  # centre of the thesis's θ range [0, π]: see ``CartesianTrajectory``


class LinePath(eqx.Module):
    r"""``P(t) = p₀ + s(t)·(p₁ − p₀)``, ``s`` an LSPB from 0 to 1."""

    p0: Float[Array, "3"]
    p1: Float[Array, "3"]
    s: LSPB

    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, "3"]:
        return self.p0 + self.s.position(t) * (self.p1 - self.p0)


class ArcPath(eqx.Module):
    r"""``(x, y) = c + R(cos φ, sin φ)``, ``φ = φ₀ + s·Δφ``, ``z = z₀ + s·(z₁ − z₀)``."""

    centre: Float[Array, "2"]
    radius: Float[Array, ""]
    phi0: Float[Array, ""]
    dphi: Float[Array, ""]
    z0: Float[Array, ""]
    z1: Float[Array, ""]
    s: LSPB

    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, "3"]:
        u = self.s.position(t)
        phi = self.phi0 + u * self.dphi
        return jnp.stack([self.centre[0] + self.radius * jnp.cos(phi),
                          self.centre[1] + self.radius * jnp.sin(phi),
                          self.z0 + u * (self.z1 - self.z0)])


class XArcPath(eqx.Module):
    r"""Apêndice F's arc: ``x = x₀ + s·(x₁ − x₀)``, ``y = c_y + σ√(R² − (x − c_x)²)``, σ = ±1."""

    centre: Float[Array, "2"]
    radius: Float[Array, ""]
    side: Float[Array, ""]
    p0: Float[Array, "3"]
    p1: Float[Array, "3"]
    s: LSPB

    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, "3"]:
        u = self.s.position(t)
        x = self.p0[0] + u * (self.p1[0] - self.p0[0])
        dx = x - self.centre[0]
        y = self.centre[1] + self.side * jnp.sqrt(self.radius**2 - dx**2)
        return jnp.stack([x, y, self.p0[2] + u * (self.p1[2] - self.p0[2])])


# -------------------------------------------------------------------------------- trajectories

class JointRef(NamedTuple):
    """Joint reference: ``q = (θ, r, z)``, ``q̇``, ``q̈`` (rad, m; per s, per s²)."""

    q: Float[Array, "3"]
    qd: Float[Array, "3"]
    qdd: Float[Array, "3"]


class CartesianRef(NamedTuple):
    """End-effector position, velocity and acceleration (m, m/s, m/s²)."""

    p: Float[Array, "3"]
    pd: Float[Array, "3"]
    pdd: Float[Array, "3"]


class Samples(eqx.Module):
    """A trajectory sampled at times ``t`` (n,): Cartesian ``p, pd, pdd`` and joint
    ``q, qd, qdd`` (n, 3) each."""

    t: Float[Array, "n"]
    p: Float[Array, "n 3"]
    pd: Float[Array, "n 3"]
    pdd: Float[Array, "n 3"]
    q: Float[Array, "n 3"]
    qd: Float[Array, "n 3"]
    qdd: Float[Array, "n 3"]

    def reachable(self) -> bool:
        """Whether the IK had a solution at every sample."""
        return bool(np.all(np.isfinite(np.asarray(self.q))))

    def within_limits(self, params) -> bool:
        """Whether every sample lies inside the joint limits of ``params``."""
        return bool(_all_within(self.q, params))


def _d_dt(f):
    """``t ↦ (f(t), f'(t), f''(t))`` by nested forward-mode autodiff (t is a scalar).

    One nested ``jvp`` rather than three separate derivatives: f is traced once per order,
    which is what keeps the sampler's compile time down."""

    def first(t):
        return jax.jvp(f, (t,), (jnp.ones_like(t),))

    def run(t):
        (x, xd), (_, xdd) = jax.jvp(first, (t,), (jnp.ones_like(t),))
        return x, xd, xdd

    return run


class CartesianTrajectory(eqx.Module):
    r"""A Cartesian path ``p(t)`` and its joint image ``q(t) = ik(p(t))``.

    θ lies in ``(theta_ref − π, theta_ref + π]``. The default ``theta_ref = π/2``, the centre
    of the thesis's θ range [0, π], keeps θ continuous along every path that the joint limits
    allow, including ones ending at θ = π, where the principal value would jump to −π.
    """

    path: eqx.Module
    D: Float[Array, ""]
    theta_ref: Float[Array, ""]
    branch: int = eqx.field(static=True, default=1)

    @property
    def tf(self) -> float:
        return float(self.path.s.tf)

    def cartesian(self, t: Float[ArrayLike, ""]) -> CartesianRef:
        """``(p, ṗ, p̈)`` at ``t``."""
        return CartesianRef(*_d_dt(self.path)(jnp.asarray(t, dtype=float)))

    def joint_position(self, t: Float[ArrayLike, ""]) -> Float[Array, "3"]:
        return ik(self.path(t), self.D, self.branch, self.theta_ref)

    def __call__(self, t: Float[ArrayLike, ""]) -> JointRef:
        """``(q, q̇, q̈)`` at ``t``."""
        return self._both(t)[1]

    def _both(self, t) -> tuple[CartesianRef, JointRef]:
        c = self.cartesian(t)
        q = ik(c.p, self.D, self.branch, self.theta_ref)
        return c, JointRef(q, *joint_rates(q, c.pd, c.pdd, self.D))

    def sample(self, ts: Float[ArrayLike, "n"]) -> Samples:
        return _sample_cartesian(self, jnp.asarray(ts, dtype=float))


class JointTrajectory(eqx.Module):
    r"""LSPB in joint space, ``q(t)`` per joint with a common ``t_f`` and ``t_b``;
    the Cartesian image is ``p(t) = fk(q(t))``."""

    s: LSPB
    D: Float[Array, ""]

    @property
    def tf(self) -> float:
        return float(self.s.tf)

    def cartesian(self, t: Float[ArrayLike, ""]) -> CartesianRef:
        return CartesianRef(*_d_dt(lambda u: fk(self.s.position(u), self.D))(
            jnp.asarray(t, dtype=float)))

    def __call__(self, t: Float[ArrayLike, ""]) -> JointRef:
        return JointRef(*self.s(t))

    def sample(self, ts: Float[ArrayLike, "n"]) -> Samples:
        return _sample(self, jnp.asarray(ts, dtype=float))


@jax.jit
def _all_within(q, params):
    return jnp.all(jax.vmap(within_limits, in_axes=(0, None))(q, params))


@eqx.filter_jit
def _positions(traj, ts):
    """Path points and IK joint vectors at ``ts``, without derivatives (for the checks)."""
    return jax.vmap(traj.path)(ts), jax.vmap(traj.joint_position)(ts)


@eqx.filter_jit
def _sample(traj, ts):
    c = jax.vmap(traj.cartesian)(ts)
    j = jax.vmap(traj)(ts)
    return Samples(t=ts, p=c.p, pd=c.pd, pdd=c.pdd, q=j.q, qd=j.qd, qdd=j.qdd)


@eqx.filter_jit
def _sample_cartesian(traj, ts):
    c, j = jax.vmap(traj._both)(ts)
    return Samples(t=ts, p=c.p, pd=c.pd, pdd=c.pdd, q=j.q, qd=j.qd, qdd=j.qdd)


def _point(p, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} point must be three finite numbers (x, y, z) in m, got {p!r}")
    return a


def _check_reachable(p: np.ndarray, D: float, name: str) -> None:
    rho = math.hypot(p[0], p[1])
    if not rho > D:
        raise ValueError(
            f"{name} point ({p[0]:g}, {p[1]:g}, {p[2]:g}) m is unreachable: its distance from "
            f"the base axis rho = {rho:.6g} m must exceed the offset D = {D:g} m")


def _path_lspb(length: float, tf: float, tb, v) -> LSPB:
    """Unit LSPB ``s: 0 → 1`` whose timing is that of an LSPB over ``length`` metres
    (so that ``v`` and the constraint (26) message are in m/s and m)."""
    base = lspb(0.0, length, tf, tb=tb, v=v)
    return LSPB(x0=jnp.asarray(0.0), x1=jnp.asarray(1.0), tf=base.tf, tb=base.tb)


def _finish(path, D: float, branch: int, theta_ref: float) -> CartesianTrajectory:
    traj = CartesianTrajectory(path=path, D=jnp.asarray(float(D)),
                               theta_ref=jnp.asarray(float(theta_ref)), branch=branch)
    # A dense check of the whole path, not only its ends: an arc can dip inside ρ < D, and θ
    # jumps by 2π where the path crosses the edge θ_ref ± π of the wrapping window.
    ts = jnp.linspace(0.0, traj.tf, 2001)
    ps, qs = (np.asarray(a) for a in _positions(traj, ts))
    rho = np.hypot(ps[:, 0], ps[:, 1])
    if not np.all(rho > D):
        k = int(np.argmin(rho))
        raise ValueError(
            f"the path leaves the reachable set: at t = {float(ts[k]):.4g} s it passes "
            f"rho = {rho[k]:.6g} m from the base axis, not more than the offset D = {D:g} m")
    if np.any(np.abs(np.diff(qs[:, 0])) > math.pi):
        raise ValueError(
            f"theta would jump by 2*pi along the path: it crosses theta_ref ± pi with "
            f"theta_ref = {theta_ref:g} rad; pass a theta_ref nearer the path's angles")
    return traj


def line_trajectory(p0: Float[ArrayLike, "3"], p1: Float[ArrayLike, "3"], tf: float,
                    D: float = D_THESIS, *, tb: float | None = None, v: float | None = None,
                    branch: int = 1, theta_ref: float = THETA_REF) -> CartesianTrajectory:
    r"""Straight line from ``p0`` to ``p1`` [m] in ``tf`` [s], LSPB timing along the line.

    ``tb`` is the blend time (default ``t_f/4``), or ``v`` the cruise speed along the line
    [m/s] under constraint (26). Raises ``ValueError`` for a bad duration or a line that
    leaves the reachable set ``ρ > D``. Apêndice E is ``line_trajectory(*THESIS_LINE, 16.0)``.
    """
    a, b = _point(p0, "start"), _point(p1, "end")
    _check_reachable(a, D, "start")
    _check_reachable(b, D, "end")
    d = b[:2] - a[:2]
    # closest approach of the segment to the base axis, so that no sample spacing can miss it
    u = 0.0 if not np.any(d) else float(np.clip(-(a[:2] @ d) / (d @ d), 0.0, 1.0))
    rho_min = float(np.hypot(*(a[:2] + u * d)))
    if not rho_min > D:
        raise ValueError(
            f"the line passes rho = {rho_min:.6g} m from the base axis, inside the unreachable "
            f"cylinder rho <= D = {D:g} m")
    s = _path_lspb(float(np.linalg.norm(b - a)), tf, tb, v)
    return _finish(LinePath(p0=jnp.asarray(a), p1=jnp.asarray(b), s=s), D, branch, theta_ref)


def arc_trajectory(p0: Float[ArrayLike, "3"], p1: Float[ArrayLike, "3"], tf: float,
                   D: float = D_THESIS, *, centre: Float[ArrayLike, "2"] = (0.0, 0.0),
                   parametrization: str = "angle", direction: str = "short",
                   tb: float | None = None, v: float | None = None, branch: int = 1,
                   theta_ref: float = THETA_REF, rtol: float = 1e-6) -> CartesianTrajectory:
    r"""Arc about the vertical axis through ``centre = (c_x, c_y)`` from ``p0`` to ``p1``.

    Both points must lie at the same horizontal distance ``R`` from the axis (to ``rtol·R``).
    ``parametrization="angle"``: LSPB in the angle φ; ``direction`` is ``"short"`` (the arc
    under π), ``"ccw"`` or ``"cw"``; ``v`` is the cruise speed along the (helical) arc [m/s].
    ``parametrization="x"``: Apêndice F's construction, LSPB in x and
    ``y = c_y ± √(R² − (x − c_x)²)`` (both points strictly on the same side of ``y = c_y``);
    ``v`` is then the cruise speed of x, as in the thesis. Apêndice F is
    ``arc_trajectory(*THESIS_ARC, 16.0, parametrization="x")``.
    """
    a, b = _point(p0, "start"), _point(p1, "end")
    c = np.asarray(centre, dtype=float)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise ValueError(f"arc centre must be two finite numbers (cx, cy) in m, got {centre!r}")
    _check_reachable(a, D, "start")
    _check_reachable(b, D, "end")
    ra, rb = float(np.hypot(*(a[:2] - c))), float(np.hypot(*(b[:2] - c)))
    if not ra > 0 or abs(ra - rb) > rtol * max(ra, rb):
        raise ValueError(
            f"start and end must lie on one circle about centre ({c[0]:g}, {c[1]:g}) m: their "
            f"radii are {ra:.9g} m and {rb:.9g} m")
    R = 0.5 * (ra + rb)
    if parametrization == "angle":
        phi0 = math.atan2(a[1] - c[1], a[0] - c[0])
        dphi = math.atan2(b[1] - c[1], b[0] - c[0]) - phi0
        if direction == "short":
            dphi = (dphi + math.pi) % (2 * math.pi) - math.pi
        elif direction == "ccw":
            dphi %= 2 * math.pi
        elif direction == "cw":
            dphi = -((-dphi) % (2 * math.pi))
        else:
            raise ValueError(f"arc direction must be 'short', 'ccw' or 'cw', got {direction!r}")
        length = math.hypot(R * dphi, b[2] - a[2])
        path = ArcPath(centre=jnp.asarray(c), radius=jnp.asarray(R), phi0=jnp.asarray(phi0),
                       dphi=jnp.asarray(dphi), z0=jnp.asarray(a[2]), z1=jnp.asarray(b[2]),
                       s=_path_lspb(length, tf, tb, v))
    elif parametrization == "x":
        ya, yb = a[1] - c[1], b[1] - c[1]
        if not ya * yb > 0:
            raise ValueError(
                "parametrization 'x' (y = cy ± sqrt(R² − (x − cx)²)) needs start and end "
                f"strictly on the same side of y = {c[1]:g} m; use parametrization 'angle'")
        path = XArcPath(centre=jnp.asarray(c), radius=jnp.asarray(R),
                        side=jnp.asarray(math.copysign(1.0, ya)), p0=jnp.asarray(a),
                        p1=jnp.asarray(b), s=_path_lspb(abs(b[0] - a[0]), tf, tb, v))
    else:
        raise ValueError(f"arc parametrization must be 'angle' or 'x', got {parametrization!r}")
    return _finish(path, D, branch, theta_ref)


def joint_trajectory(q0: Float[ArrayLike, "3"], q1: Float[ArrayLike, "3"], tf: float,
                     D: float = D_THESIS, *, tb: float | None = None) -> JointTrajectory:
    r"""LSPB from ``q0`` to ``q1`` in every joint at once (common ``t_f`` and ``t_b``)."""
    a, b = _point(q0, "start joint"), _point(q1, "end joint")
    return JointTrajectory(s=lspb(a, b, tf, tb=tb), D=jnp.asarray(float(D)))


def thesis_line(D: float = D_THESIS) -> CartesianTrajectory:
    """Apêndice E: (0.5, 0.135, 0.175) → (−0.135, 0.5, 0.175) m in 16 s, t_b = 4 s."""
    return line_trajectory(*THESIS_LINE, THESIS_DURATION, D)


def thesis_arc(D: float = D_THESIS) -> CartesianTrajectory:
    """Apêndice F: (0.4, 0.135, 0.175) → (−0.135, 0.4, 0.175) m about the base axis, x by LSPB."""
    return arc_trajectory(*THESIS_ARC, THESIS_DURATION, D, parametrization="x")
