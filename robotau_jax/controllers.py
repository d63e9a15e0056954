r"""Controllers that run in the loop of :func:`robotau_jax.simulate.simulate`.

Every controller is a :class:`~robotau_jax.simulate.Controller`: an immutable pytree of
gains (so ``jax.grad`` can tune them) with ``__call__(t, y, x) -> (u, dx)``. Except where a
class says otherwise (:class:`StateFeedback`, :class:`FullStateFeedback`) it sees only what
the real arm measures: the motor encoders θ1j and their rates, converted to link units
through the *nominal* total ratio ``N_j`` (θ1b = ib²·θ, θ1h = ih·r/rp3h, θ1v = iv·z/rp3v), so
belt stretch is invisible to it, as on the machine.

Voltage limit: every controller saturates its output at ``±umax`` (default the motors'
``Umaxj = Ra·Imax``, see ``params.py``: the stall voltage of the catalogue peak current, so the
armature current never exceeds its rating: 30, 40.5, 51.94 V for base, r, z).

Controllers: :class:`PID` (PD with ki = 0), :class:`StateFeedback` (the thesis's K1/K2 design,
eqs. 96–103, reading (θ1, θ̇1, θ2) of each drive), :class:`FullStateFeedback` (all six drive
states, θ1, θ2, the link and their rates, plus integral action; it *also measures the link*,
i.e. the carriage position and speed, as a linear scale would), :class:`CTC` (computed torque
on the rigid-body model, eq. 76). Their gains come from :mod:`robotau_jax.design` (pole
placement, LQI, classical rules) and may be tuned by gradient descent
(:mod:`identification.tune`); the operating point they start from from
:mod:`robotau_jax.equilibrium`.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import rigid_body
from .drive import (drive_reflected, link_force_to_voltage, motor_to_link_ratio,
                    shaft_to_link_ratio, voltage_limits)
from .layout import LINK, MOTOR, N_Q, SHAFT
from .params import Params
from .references import AbstractReference


class AbstractController(eqx.Module):
    """A continuous-time controller in the loop of :func:`robotau_jax.simulate.simulate`.

    ``__call__(t, y, x) -> (u, dx)``: voltages from the plant state ``y`` (a controller uses
    only what it may measure) and its own state ``x`` (e.g. PID integrators), and ``dx/dt``.
    """

    @abc.abstractmethod
    def init_state(self) -> Float[Array, " nx"]:
        """The controller's own state at the start of the run."""

    @abc.abstractmethod
    def __call__(self, t, y, x) -> tuple[Float[Array, "3"], Float[Array, " nx"]]:
        """(u, dx/dt) at time ``t``."""


def _vec3(value, default) -> Float[Array, "3"]:
    return default if value is None else jnp.broadcast_to(jnp.asarray(value, float), (3,))


def measured_link(y, ratio):
    """Link positions and speeds as the motor encoders report them."""
    return y[jnp.array(MOTOR)] / ratio, y[N_Q + jnp.array(MOTOR)] / ratio


class PID(AbstractController):
    r"""Per-joint PID on the motor encoder, with back-calculation anti-windup.

        e = q_ref − θ1/N,   ė = q̇_ref − θ̇1/N
        u_raw = kp·e + x + kd·ė + u_ff,    u = clip(u_raw, ±umax)
        ẋ = ki·e + kaw·(u − u_raw)                    (x: integral term, in volts)

    The derivative acts on the measured speed error (no derivative kick on the reference
    velocity profile since ``q̇_ref`` is known). ``ki = 0`` gives a PD controller. Gains are
    in V/rad (base) and V/m (r, z), per joint; ``u_ff`` is a constant feedforward (e.g. the
    voltage that holds the z carriage against gravity); ``x0`` the integrators' initial state
    (default 0; a recording that starts at a held equilibrium starts with the hold voltage there).
    """

    kp: Float[Array, "3"]
    ki: Float[Array, "3"]
    kd: Float[Array, "3"]
    ref: AbstractReference
    ratio: Float[Array, "3"]
    umax: Float[Array, "3"]
    kaw: Float[Array, "3"]
    u_ff: Float[Array, "3"]
    x0: Float[Array, "3"]

    def __init__(self, p: Params, ref: AbstractReference, kp, ki, kd, *, umax=None, kaw=None,
                 u_ff=None, x0=None):
        self.kp = jnp.broadcast_to(jnp.asarray(kp, float), (3,))
        self.ki = jnp.broadcast_to(jnp.asarray(ki, float), (3,))
        self.kd = jnp.broadcast_to(jnp.asarray(kd, float), (3,))
        self.ref = ref
        self.ratio = motor_to_link_ratio(p)
        self.umax = _vec3(umax, voltage_limits(p))
        self.kaw = _vec3(kaw, jnp.full(3, 20.0))
        self.u_ff = _vec3(u_ff, jnp.zeros(3))
        self.x0 = _vec3(x0, jnp.zeros(3))

    def init_state(self):
        return self.x0

    def __call__(self, t, y, x):
        q_ref, qd_ref, _ = self.ref(t)
        q, qd = measured_link(y, self.ratio)
        e = q_ref - q
        u_raw = self.kp * e + x + self.kd * (qd_ref - qd) + self.u_ff
        u = jnp.clip(u_raw, -self.umax, self.umax)
        dx = self.ki * e + self.kaw * (u - u_raw)
        return u, dx


# --------------------------------------------------------------------------------------------
# The thesis's state feedback (eqs. 96–103) and its tuned version
# --------------------------------------------------------------------------------------------
class StateFeedback(AbstractController):
    r"""State feedback on each drive's (θ1j, θ̇1j, θ2j), the states of the thesis's reduced
    model (eqs. 88–90), with a proportional reference term (eq. 103):

        u_j = u_ff,j − k_j·(x_j − x_op,j) + k2_j·(q_ref,j(t) − q_op,j),     x_j = (θ1j, θ̇1j, θ2j)
        u = clip(u, ±umax)

    x_op is the measured state at the operating point the run starts from (the hold
    equilibrium), q_op the reference there, u_ff the voltage that holds it. With
    ``k_v = K1`` row 2 of eq. 98 (the only row that acts on a real input: B's third column is
    the gravity "input" g, which no amplifier drives) and ``k2_v = K2 = 100`` this is the
    thesis's design; the thesis's reference is the z position in metres (Apêndice G plots
    z = rp4v·θ2v against the unit reference), so k2 is in V/m (V/rad for the base).

    The controller reads θ2 (belt-side shaft) as well as the motor encoder: the thesis designs
    on those states, so this controller may measure them.
    """

    k: Float[Array, "3 3"]
    k2: Float[Array, "3"]
    ref: AbstractReference
    x_op: Float[Array, "3 3"]
    q_op: Float[Array, "3"]
    u_ff: Float[Array, "3"]
    umax: Float[Array, "3"]

    def __init__(self, p: Params, ref: AbstractReference, k, k2, *, y_op, q_op, u_ff=None, umax=None):
        self.k = jnp.broadcast_to(jnp.asarray(k, float), (3, 3))
        self.k2 = jnp.broadcast_to(jnp.asarray(k2, float), (3,))
        self.ref = ref
        self.x_op = drive_states(jnp.asarray(y_op, float))
        self.q_op = jnp.asarray(q_op, float)
        self.u_ff = _vec3(u_ff, jnp.zeros(3))
        self.umax = _vec3(umax, voltage_limits(p))

    def init_state(self):
        return jnp.zeros(0)

    def __call__(self, t, y, x):
        q_ref, _, _ = self.ref(t)
        dx_state = drive_states(y) - self.x_op
        u = self.u_ff - jnp.sum(self.k * dx_state, axis=1) + self.k2 * (q_ref - self.q_op)
        return jnp.clip(u, -self.umax, self.umax), jnp.zeros(0)


def drive_states(y) -> Float[Array, "3 3"]:
    """Per joint (rows b, h, v) the thesis's reduced states (θ1, θ̇1, θ2)."""
    motor = jnp.array(MOTOR)
    shaft = jnp.array(SHAFT)
    return jnp.stack([y[motor], y[N_Q + motor], y[shaft]], axis=1)


# --------------------------------------------------------------------------------------------
# Computed-torque control on the rigid-body model (eq. 76)
# --------------------------------------------------------------------------------------------
class CTC(AbstractController):
    r"""Computed-torque control: the rigid-body inverse dynamics of eq. 76 plus the drives'
    reflected inertia and damping (belts rigid), mapped through the ratios and motor
    constants to voltage, with PD on the encoder errors:

        e = q_ref − θ1/N,  ė = q̇_ref − θ̇1/N,   a = q̈_ref + kp·e + kd·ė
        τ = D(q)·a + C(q, q̇) + G(q) + M_drive·a + B_drive·q̇       (q, q̇ from the encoders)
        u = clip((Ra/Kt)·τ/N + Kt·θ̇1, ±umax)

    On the rigid model this makes each joint ë + kd·ė + kp·e = 0; kp [1/s²], kd [1/s] per joint.
    The model parameters inside the controller are the nominal ones (``p_model``), so a plant
    drawn from the uncertainty sees a mismatched CTC.
    """

    kp: Float[Array, "3"]
    kd: Float[Array, "3"]
    ref: AbstractReference
    p_model: Params
    umax: Float[Array, "3"]

    def __init__(self, p: Params, ref: AbstractReference, kp, kd, *, umax=None):
        self.kp = jnp.broadcast_to(jnp.asarray(kp, float), (3,))
        self.kd = jnp.broadcast_to(jnp.asarray(kd, float), (3,))
        self.ref = ref
        self.p_model = p
        self.umax = _vec3(umax, voltage_limits(p))

    def init_state(self):
        return jnp.zeros(0)

    def __call__(self, t, y, x):
        p = self.p_model
        ratio = motor_to_link_ratio(p)
        q_ref, qd_ref, qdd_ref = self.ref(t)
        q, qd = measured_link(y, ratio)
        a = qdd_ref + self.kp * (q_ref - q) + self.kd * (qd_ref - qd)
        m_drive, b_drive = drive_reflected(p)
        tau = rigid_body.inverse_dynamics(p, q, qd, a) + m_drive * a + b_drive * qd
        u = link_force_to_voltage(p, tau, y[N_Q + jnp.array(MOTOR)])
        return jnp.clip(u, -self.umax, self.umax), jnp.zeros(0)


# --------------------------------------------------------------------------------------------
# Full-state feedback per drive (θ1, θ2, x and rates), LQR/LQI design
# --------------------------------------------------------------------------------------------
def full_drive_states(y, p: Params) -> Float[Array, "3 6"]:
    r"""Per joint (rows b, h, v) the six drive states in *link units*:
    (θ1/N1, θ2/N2, x, θ̇1/N1, θ̇2/N2, ẋ), N1 = :func:`~robotau_jax.drive.motor_to_link_ratio`,
    N2 = :func:`~robotau_jax.drive.shaft_to_link_ratio`, x the link coordinate (θ, r, z). With
    unstretched belts the three positions are equal, so their differences are the belt stretches."""
    return _link_unit_states(y, motor_to_link_ratio(p), shaft_to_link_ratio(p))


def _link_unit_states(y, n1, n2) -> Float[Array, "3 6"]:
    motor, shaft, link = jnp.array(MOTOR), jnp.array(SHAFT), jnp.array(LINK)
    return jnp.stack([y[motor] / n1, y[shaft] / n2, y[link],
                      y[N_Q + motor] / n1, y[N_Q + shaft] / n2, y[N_Q + link]], axis=1)


class FullStateFeedback(AbstractController):
    r"""Full-state feedback with integral action, per drive, on all six drive states.

    Measurements: the motor encoder (θ1, θ̇1), the intermediate shaft (θ2, θ̇2) *and the link
    itself* (x, ẋ: the carriage position and speed for r and z, the arm angle for the base),
    as a linear scale on the carriage (or the potentiometer the thesis mentions) and an encoder
    on the arm would give. That is more than the real arm's motor encoders report: it is what
    lets the controller damp the carriage-on-belt mode (≈30 rad/s, ζ ≈ 0.7) directly.

    All states in link units (:func:`full_drive_states`); s_op the states at the operating
    point (the hold equilibrium, belts sagged), s_ref(t) = s_op + (q_ref − q_op)·(1, 1, 1) for
    the positions and q̇_ref·(1, 1, 1) for the rates (the belt sag is constant, so that is the
    equilibrium at q_ref):

        u_raw = u_ff − Σ_k K_jk·(s_jk − s_ref,jk) + w_j,    u = clip(u_raw, ±umax)
        ẇ_j = ki_j·(x_ref,j − x_j) + kaw_j·(u_j − u_raw,j)       (w: integral term in volts)

    with x_ref = x_op + q_ref − q_op (the link error measured from the sagged rest position).

    ``K`` is 3×6 [V per link unit], ``ki`` [V/(link unit·s)]; ``ki = 0`` gives pure state
    feedback. The gains come from :func:`robotau_jax.design.lqr_drive_gains` (LQI on the linearization) and may be
    tuned further by gradient descent (``identification/tune.py``).
    """

    k: Float[Array, "3 6"]
    ki: Float[Array, "3"]
    ref: AbstractReference
    s_op: Float[Array, "3 6"]
    q_op: Float[Array, "3"]
    u_ff: Float[Array, "3"]
    umax: Float[Array, "3"]
    kaw: Float[Array, "3"]
    n1: Float[Array, "3"]
    n2: Float[Array, "3"]

    def __init__(self, p: Params, ref: AbstractReference, k, ki, *, y_op, q_op, u_ff=None, umax=None,
                 kaw=None):
        self.k = jnp.broadcast_to(jnp.asarray(k, float), (3, 6))
        self.ki = jnp.broadcast_to(jnp.asarray(ki, float), (3,))
        self.ref = ref
        self.s_op = full_drive_states(jnp.asarray(y_op, float), p)
        self.q_op = jnp.asarray(q_op, float)
        self.u_ff = _vec3(u_ff, jnp.zeros(3))
        self.umax = _vec3(umax, voltage_limits(p))
        self.kaw = _vec3(kaw, jnp.full(3, 20.0))
        self.n1 = motor_to_link_ratio(p)
        self.n2 = shaft_to_link_ratio(p)

    def init_state(self):
        return jnp.zeros(3)

    def __call__(self, t, y, w):
        q_ref, qd_ref, _ = self.ref(t)
        s = _link_unit_states(y, self.n1, self.n2)
        dq = (q_ref - self.q_op)[:, None]
        s_ref = self.s_op + jnp.concatenate([jnp.broadcast_to(dq, (3, 3)),
                                             jnp.broadcast_to(qd_ref[:, None], (3, 3))], axis=1)
        u_raw = self.u_ff - jnp.sum(self.k * (s - s_ref), axis=1) + w
        u = jnp.clip(u_raw, -self.umax, self.umax)
        dw = self.ki * (s_ref[:, 2] - s[:, 2]) + self.kaw * (u - u_raw)
        return u, dw


