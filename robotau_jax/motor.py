r"""DC servo motor (thesis eqs. 41–44), the actuator of every ROBOTAU joint.

Armature circuit and shaft (eqs. 41–42), with back-EMF constant Kb = Kt in SI units:

    La·di/dt + Ra·i + Kt·ω = U
    τ_motor = Kt·i

With La neglected (the thesis's choice, eq. 43) the current follows the voltage at once,
``i = (U − Kt·ω)/Ra``, and the motor acts on its shaft with

    τ = (Kt/Ra)·U − (Kt²/Ra)·ω                     (eq. 44, electrical damping Kt²/Ra)

Mechanical inertia Jm and damping cm belong to the shaft and enter the Lagrangian with the
pulley they carry (see ``models/lagrange.py``).
"""

from __future__ import annotations

import jax.numpy as jnp


def current_quasi_static(U, omega, Kt, Ra):
    """Armature current with La = 0: ``(U − Kt·ω)/Ra`` [A]."""
    return (U - Kt * omega) / Ra


def torque_quasi_static(U, omega, Kt, Ra):
    """Shaft torque with La = 0 (eq. 44): ``Kt·(U − Kt·ω)/Ra`` [N·m]."""
    return Kt * current_quasi_static(U, omega, Kt, Ra)


def current_rate(i, U, omega, Kt, Ra, La):
    """``di/dt = (U − Ra·i − Kt·ω)/La`` [A/s], for the model with inductance."""
    return (U - Ra * i - Kt * omega) / La


def saturate(U, Umax):
    """Clip the armature voltage to ``±Umax`` (the amplifier's limit)."""
    return jnp.clip(U, -Umax, Umax)
