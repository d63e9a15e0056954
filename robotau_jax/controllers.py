r"""Controllers that run in the loop of :func:`robotau_jax.simulate.simulate`.

Every controller is a :class:`~robotau_jax.simulate.Controller`: an immutable pytree of
gains (so ``jax.grad`` can tune them) with ``__call__(t, y, x) -> (u, dx)``. It sees only what
the real arm measures: the motor encoders θ1j and their rates, converted to link units
through the *nominal* total ratio ``N_j`` (θ1b = ib²·θ, θ1h = ih·r/rp3h, θ1v = iv·z/rp3v), so
belt stretch is invisible to it, as on the machine.

Voltage limit: every controller saturates its output at ``±umax`` (default the motors'
``Umaxj = Ra·Imax``, see ``params.py``: the stall voltage of the catalogue peak current, so the
armature current never exceeds its rating: 30, 40.5, 51.94 V for base, r, z).

Controllers: :class:`PID` (PD with ki = 0), :class:`StateFeedback` (the thesis's K1/K2 design,
eqs. 96–103, reading (θ1, θ̇1, θ2) of each drive), :class:`CTC` (computed torque on the
rigid-body model, eq. 76). Helpers: :func:`static_equilibrium` (rest state and hold voltage),
:func:`thesis_state_gains` (eq. 98 by pole placement).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .models.layout import MOTOR, N_Q, SHAFT
from .params import Params
from .references import Reference
from .simulate import Controller


def motor_to_link_ratio(p: Params) -> Float[Array, "3"]:
    """N_j with θ1j = N_j·(link coordinate j) when the belts are unstretched."""
    return jnp.stack([p.ib**2, p.ih / p.rp3h, p.iv / p.rp3v])


def voltage_limits(p: Params) -> Float[Array, "3"]:
    return jnp.stack([p.Umaxb, p.Umaxh, p.Umaxv])


def measured_link(y, ratio):
    """Link positions and speeds as the motor encoders report them."""
    return y[jnp.array(MOTOR)] / ratio, y[N_Q + jnp.array(MOTOR)] / ratio


class PID(Controller):
    r"""Per-joint PID on the motor encoder, with back-calculation anti-windup.

        e = q_ref − θ1/N,   ė = q̇_ref − θ̇1/N
        u_raw = kp·e + x + kd·ė + u_ff,    u = clip(u_raw, ±umax)
        ẋ = ki·e + kaw·(u − u_raw)                    (x: integral term, in volts)

    The derivative acts on the measured speed error (no derivative kick on the reference
    velocity profile since ``q̇_ref`` is known). ``ki = 0`` gives a PD controller. Gains are
    in V/rad (base) and V/m (r, z), per joint; ``u_ff`` is a constant feedforward (e.g. the
    voltage that holds the z carriage against gravity).
    """

    kp: Float[Array, "3"]
    ki: Float[Array, "3"]
    kd: Float[Array, "3"]
    ref: Reference
    ratio: Float[Array, "3"]
    umax: Float[Array, "3"]
    kaw: Float[Array, "3"]
    u_ff: Float[Array, "3"]

    def __init__(self, p: Params, ref: Reference, kp, ki, kd, *, umax=None, kaw=None, u_ff=None):
        self.kp = jnp.broadcast_to(jnp.asarray(kp, float), (3,))
        self.ki = jnp.broadcast_to(jnp.asarray(ki, float), (3,))
        self.kd = jnp.broadcast_to(jnp.asarray(kd, float), (3,))
        self.ref = ref
        self.ratio = motor_to_link_ratio(p)
        self.umax = voltage_limits(p) if umax is None else jnp.broadcast_to(jnp.asarray(umax, float), (3,))
        self.kaw = (jnp.full(3, 20.0) if kaw is None else jnp.broadcast_to(jnp.asarray(kaw, float), (3,)))
        self.u_ff = jnp.zeros(3) if u_ff is None else jnp.broadcast_to(jnp.asarray(u_ff, float), (3,))

    def init_state(self):
        return jnp.zeros(3)

    def __call__(self, t, y, x):
        q_ref, qd_ref, _ = self.ref(t)
        q, qd = measured_link(y, self.ratio)
        e = q_ref - q
        u_raw = self.kp * e + x + self.kd * (qd_ref - qd) + self.u_ff
        u = jnp.clip(u_raw, -self.umax, self.umax)
        dx = self.ki * e + self.kaw * (u - u_raw)
        return u, dx


# --------------------------------------------------------------------------------------------
# Helpers shared by the controllers below and by identification/tune.py
# --------------------------------------------------------------------------------------------
def shaft_to_link_ratio(p: Params) -> Float[Array, "3"]:
    """N2_j with θ2j = N2_j·(link coordinate j) when the second belt is unstretched."""
    return jnp.stack([p.ib, 1.0 / p.rp3h, 1.0 / p.rp3v])


def motor_constants(p: Params):
    """(Kt, Ra) per motor."""
    return jnp.stack([p.Ktb, p.Kth, p.Ktv]), jnp.stack([p.Rab, p.Rah, p.Rav])


def drive_reflected(p: Params):
    r"""Inertia and viscous damping of each drive reflected to its link, belts taken rigid.

    With θ1 = N·x and θ2 = N2·x:  M_j = (Jm+Jp1)·N² + (Jp2+Jp3)·N2² + Jp4·s,
    B_j = (cm+c1)·N² + c2·N2² + c3·s, where s = 1 (base) or 1/rp4² (r, z).
    """
    from .params import JOINTS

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


def link_force_to_voltage(p: Params, tau_link, motor_speed):
    r"""Armature voltage that makes the motor deliver link force ``τ`` at motor speed ω1:
    τ_m = τ/N (virtual work through rigid belts), U = (Ra/Kt)·τ_m + Kt·ω1 (eq. 44 inverted)."""
    kt, ra = motor_constants(p)
    return ra / kt * tau_link / motor_to_link_ratio(p) + kt * motor_speed


def hold_voltage(p: Params, link) -> Float[Array, "3"]:
    """Voltage that holds the arm at rest at ``link`` on the rigid-body model: gravity only,
    ``U_v = (Ra/Kt)·m2·g/N_v`` (14.6 V with the default parameters), 0 for θ and r."""
    from . import rigid_body

    link = jnp.asarray(link, float)
    return link_force_to_voltage(p, rigid_body.gravity(p, link), jnp.zeros(3))


def static_equilibrium(model, p: Params, link, *, iters: int = 4):
    r"""Rest state of ``model`` whose motor encoders read ``link`` (θ1j = N_j·link_j), and the
    constant voltages that hold it there: ``(y_eq, u_eq)``.

    Solves the 12 equations {accelerations = 0 (9), θ1 = N·link (3)} for (q, U) by Newton's
    method (the models are linear in q and U at rest, so one step converges; a few more cost
    nothing). Pure JAX, so it vmaps over a batch of parameter sets. On the ``lagrange`` model the
    belts sag under gravity (the link sits m2·g/KT2v + … below what the encoder reads); on the
    ``thesis`` model (eqs. 77–79 as written) the hold voltage of the vertical motor is
    m2·g·Ra/(i·Kt) ≈ 635 V, above any limit, because there the carriage weight acts on θ2v
    as a torque without the pulley radius (notes, erratum 5).
    """
    from .models.layout import drive_coordinates

    link = jnp.asarray(link, float)
    n_y = model.n_y
    q_guess = drive_coordinates(p, link)
    theta1 = motor_to_link_ratio(p) * link
    motor = jnp.array(MOTOR)

    def residual(w):
        q, u = w[:N_Q], w[N_Q:]
        y = jnp.concatenate([q, jnp.zeros(n_y - N_Q)])
        acc = model(p, y, u)[N_Q:2 * N_Q]
        return jnp.concatenate([acc, q[motor] - theta1])

    w = jnp.concatenate([q_guess, hold_voltage(p, link)])
    for _ in range(iters):
        jac = jax.jacfwd(residual)(w)
        w = w - jnp.linalg.solve(jac, residual(w))
    y = jnp.concatenate([w[:N_Q], jnp.zeros(n_y - N_Q)])
    return y, w[N_Q:]


# --------------------------------------------------------------------------------------------
# The thesis's state feedback (eqs. 96–103) and its tuned version
# --------------------------------------------------------------------------------------------
class StateFeedback(Controller):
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
    ref: Reference
    x_op: Float[Array, "3 3"]
    q_op: Float[Array, "3"]
    u_ff: Float[Array, "3"]
    umax: Float[Array, "3"]

    def __init__(self, p: Params, ref: Reference, k, k2, *, y_op, q_op, u_ff=None, umax=None):
        self.k = jnp.broadcast_to(jnp.asarray(k, float), (3, 3))
        self.k2 = jnp.broadcast_to(jnp.asarray(k2, float), (3,))
        self.ref = ref
        self.x_op = drive_states(jnp.asarray(y_op, float))
        self.q_op = jnp.asarray(q_op, float)
        self.u_ff = jnp.zeros(3) if u_ff is None else jnp.broadcast_to(jnp.asarray(u_ff, float), (3,))
        self.umax = voltage_limits(p) if umax is None else jnp.broadcast_to(jnp.asarray(umax, float), (3,))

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


def thesis_state_gains(p: Params, poles=(-3.1, -6.0, -31.0)):
    """K1 of eq. 98 by pole placement on :func:`thesis_reduced_vertical` (``scipy.signal.place_poles``,
    the KNV/Tits–Yang method of MATLAB's ``place``), B's zero first column dropped.

    Returns ``(K, closed_loop_poles)``: K is 2×3 (rows: Uv, g), the thesis's K1 rows 2–3.
    Runs outside jit (NumPy/SciPy).
    """
    import numpy as np
    import scipy.signal

    from .models import thesis_reduced_vertical

    A, B = (np.asarray(m, dtype=float) for m in thesis_reduced_vertical(p))
    res = scipy.signal.place_poles(A, B, np.asarray(poles, dtype=float))
    K = res.gain_matrix
    return K, np.linalg.eigvals(A - B @ K)


# --------------------------------------------------------------------------------------------
# Computed-torque control on the rigid-body model (eq. 76)
# --------------------------------------------------------------------------------------------
class CTC(Controller):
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
    ref: Reference
    p_model: Params
    umax: Float[Array, "3"]

    def __init__(self, p: Params, ref: Reference, kp, kd, *, umax=None):
        self.kp = jnp.broadcast_to(jnp.asarray(kp, float), (3,))
        self.kd = jnp.broadcast_to(jnp.asarray(kd, float), (3,))
        self.ref = ref
        self.p_model = p
        self.umax = voltage_limits(p) if umax is None else jnp.broadcast_to(jnp.asarray(umax, float), (3,))

    def init_state(self):
        return jnp.zeros(0)

    def __call__(self, t, y, x):
        from . import rigid_body

        p = self.p_model
        ratio = motor_to_link_ratio(p)
        q_ref, qd_ref, qdd_ref = self.ref(t)
        q, qd = measured_link(y, ratio)
        a = qdd_ref + self.kp * (q_ref - q) + self.kd * (qd_ref - qd)
        m_drive, b_drive = drive_reflected(p)
        tau = rigid_body.inverse_dynamics(p, q, qd, a) + m_drive * a + b_drive * qd
        u = link_force_to_voltage(p, tau, y[N_Q + jnp.array(MOTOR)])
        return jnp.clip(u, -self.umax, self.umax), jnp.zeros(0)
