r"""The energy-consistent model (default): Lagrange's equations of T, V and F.

    T = Σ_j T_belt,j + T_arm,     V = Σ_j V_belt,j + V_arm            (belt.py, rigid_body.py)

    M(q)·q̈ = Q_el(q) + Q_visc(q̇) + Q_motor(U, q̇) − C(q, q̇)

with M = ∂²T/∂q̇² (diagonal but for the θ–r coupling m2·D), Q_el = −∂V/∂q, the belt
damping of the Rayleigh function F, the motor torque of eq. 44 on each motor shaft
(or Kt·i with armature inductance), and optional smooth Coulomb friction
``Fc·tanh(ẋ/v_eps)`` on each link. This is what the thesis's eqs. 77–79 should have been
(docs/model.md, errata 4–5): it keeps the KT2h·rp3h and KT2v·rp3v belt couplings.

The equations are written out for speed; ``tests/test_dynamics.py`` checks them against
:func:`autodiff_rhs`, which derives them from T, V and F by automatic differentiation.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import belt, friction, motor, rigid_body
from ..params import JOINTS, Params
from ..layout import LINK, MOTOR, N_Q


def _link_masses(p: Params):
    """Diagonal link-side mass terms and the θ–r coupling of the full model."""
    return p.Izz1 + p.Izz2 + p.m2 * p.D**2, p.m2, p.m2 * p.D


class Lagrange(eqx.Module):
    """Energy-consistent 9-DOF model: 18 states, 21 with armature inductance.

    Options (off by default, as in the thesis): ``inductance`` (La, 3 current states),
    ``coulomb`` (smooth Coulomb friction on the links, smoothing speed ``v_eps`` in rad/s or
    m/s), ``voltage_limit`` (armature voltages clipped to ±Umaxj).
    """

    inductance: bool = eqx.field(static=True, default=False)
    coulomb: bool = eqx.field(static=True, default=False)
    voltage_limit: bool = eqx.field(static=True, default=False)
    v_eps: float = eqx.field(static=True, default=friction.V_EPS)

    @property
    def n_y(self) -> int:
        return 2 * N_Q + (3 if self.inductance else 0)

    def _voltages(self, p: Params, u):
        if self.voltage_limit:
            u = motor.saturate(u, p.stack("Umax"))
        return u

    def motor_torques(self, p: Params, y, u) -> Float[Array, "3"]:
        """Electromagnetic torque on each motor shaft [N·m]."""
        u = self._voltages(p, u)
        kt = p.stack("Kt")
        if self.inductance:
            return kt * y[2 * N_Q:]
        ra = p.stack("Ra")
        omega = y[N_Q:][jnp.array(MOTOR)]
        return motor.torque_quasi_static(u, omega, kt, ra)

    def generalized_forces(self, p: Params, y, u) -> Float[Array, "9"]:
        """All forces on q except inertia: elastic, viscous, motor, Coriolis, gravity, Coulomb."""
        q, qd = y[:N_Q], y[N_Q:2 * N_Q]
        parts = []
        for k, j in enumerate(JOINTS):
            s = slice(3 * k, 3 * k + 3)
            parts.append(belt.forces(p, j, *q[s]) + belt.damping(p, j, *qd[s]))
        f = jnp.concatenate(parts)
        f = f.at[jnp.array(MOTOR)].add(self.motor_torques(p, y, u))
        link = jnp.array(LINK)
        f = f.at[link].add(-rigid_body.coriolis(p, q[link], qd[link]) - rigid_body.gravity(p, q[link]))
        if self.coulomb:
            fc = p.stack("Fc")
            f = f.at[link].add(-friction.coulomb(fc, qd[link], self.v_eps))
        return f

    def mass_diagonal(self, p: Params, q) -> tuple[Float[Array, "9"], Float[Array, ""]]:
        """Diagonal of M(q) and the off-diagonal θ–r term m2·D."""
        d_th, d_r, mD = _link_masses(p)
        blocks = [belt.reflected_inertia(p, j) for j in JOINTS]
        diag = jnp.concatenate(blocks)
        r = q[LINK[1]]
        diag = diag.at[LINK[0]].add(d_th + p.m2 * r**2)
        diag = diag.at[LINK[1]].add(d_r)
        diag = diag.at[LINK[2]].add(p.m2)
        return diag, mD

    def mass_matrix(self, p: Params, q) -> Float[Array, "9 9"]:
        diag, mD = self.mass_diagonal(p, q)
        m = jnp.diag(diag)
        return m.at[LINK[0], LINK[1]].set(mD).at[LINK[1], LINK[0]].set(mD)

    def accelerations(self, p: Params, y, u) -> Float[Array, "9"]:
        q = y[:N_Q]
        f = self.generalized_forces(p, y, u)
        diag, mD = self.mass_diagonal(p, q)
        qdd = f / diag
        # the only coupled block: θ (index 2) and r (index 5)
        a, b = LINK[0], LINK[1]
        det = diag[a] * diag[b] - mD**2
        qdd = qdd.at[a].set((diag[b] * f[a] - mD * f[b]) / det)
        qdd = qdd.at[b].set((diag[a] * f[b] - mD * f[a]) / det)
        return qdd

    def __call__(self, p: Params, y: Float[Array, "n"], u: Float[Array, "3"]) -> Float[Array, "n"]:
        """dy/dt for state ``y`` and armature voltages ``u = (Ub, Uh, Uv)`` [V]."""
        qd = y[N_Q:2 * N_Q]
        dy = [qd, self.accelerations(p, y, u)]
        if self.inductance:
            i = y[2 * N_Q:]
            omega = qd[jnp.array(MOTOR)]
            dy.append(motor.current_rate(
                i, self._voltages(p, u), omega, p.stack("Kt"),
                p.stack("Ra"), p.stack("La")))
        return jnp.concatenate(dy)

    # --- energy, for tests and for anyone checking the physics ---------------------------
    def kinetic(self, p: Params, y):
        q, qd = y[:N_Q], y[N_Q:2 * N_Q]
        link = jnp.array(LINK)
        t = rigid_body.kinetic(p, q[link], qd[link])
        for k, j in enumerate(JOINTS):
            t = t + belt.kinetic(p, j, *qd[3 * k:3 * k + 3])
        if self.inductance:
            t = t + 0.5 * jnp.sum(p.stack("La") * y[2 * N_Q:] ** 2)
        return t

    def potential(self, p: Params, y):
        q = y[:N_Q]
        v = rigid_body.potential(p, q[jnp.array(LINK)])
        for k, j in enumerate(JOINTS):
            v = v + belt.potential(p, j, *q[3 * k:3 * k + 3])
        return v

    def energy(self, p: Params, y):
        """Total energy T + V [J] (magnetic energy ½·La·i² included with inductance)."""
        return self.kinetic(p, y) + self.potential(p, y)


def autodiff_rhs(p: Params, y: Float[Array, "18"], u: Float[Array, "3"]) -> Float[Array, "18"]:
    r"""The same model straight from T, V and F by autodiff (reference for tests).

    Lagrange: ∂²L/∂q̇² · q̈ = ∂L/∂q − ∂²L/∂q̇∂q · q̇ − ∂F/∂q̇ + Q_motor, with L = T − V.
    """
    model = Lagrange()
    q, qd = y[:N_Q], y[N_Q:]

    def lagrangian(q, qd):
        yy = jnp.concatenate([q, qd])
        return model.kinetic(p, yy) - model.potential(p, yy)

    def rayleigh(qd):
        return sum(belt.dissipation(p, j, *qd[3 * k:3 * k + 3]) for k, j in enumerate(JOINTS))

    m = jax.hessian(lagrangian, argnums=1)(q, qd)
    dl_dq = jax.grad(lagrangian, argnums=0)(q, qd)
    mixed = jax.jacfwd(jax.grad(lagrangian, argnums=1), argnums=0)(q, qd)
    q_motor = jnp.zeros(N_Q).at[jnp.array(MOTOR)].set(model.motor_torques(p, y, u))
    rhs = dl_dq - mixed @ qd - jax.grad(rayleigh)(qd) + q_motor
    return jnp.concatenate([qd, jnp.linalg.solve(m, rhs)])
