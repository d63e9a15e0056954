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
on the rigid-body model, eq. 76). Helpers: :func:`static_equilibrium` (rest state and hold
voltage), :func:`thesis_state_gains` (eq. 98 by pole placement), :func:`lqr_drive_gains`
(LQI design of the full-state gains on the linearization).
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


# --------------------------------------------------------------------------------------------
# Full-state feedback per drive (θ1, θ2, x and rates), LQR/LQI design
# --------------------------------------------------------------------------------------------
def full_drive_states(y, p: Params) -> Float[Array, "3 6"]:
    r"""Per joint (rows b, h, v) the six drive states in *link units*:
    (θ1/N1, θ2/N2, x, θ̇1/N1, θ̇2/N2, ẋ), N1 = :func:`motor_to_link_ratio`, N2 =
    :func:`shaft_to_link_ratio`, x the link coordinate (θ, r, z). With unstretched belts the
    three positions are equal, so their differences are the belt stretches."""
    n1 = motor_to_link_ratio(p)
    n2 = shaft_to_link_ratio(p)
    motor, shaft, link = jnp.array(MOTOR), jnp.array(SHAFT), jnp.array((2, 5, 8))
    return jnp.stack([y[motor] / n1, y[shaft] / n2, y[link],
                      y[N_Q + motor] / n1, y[N_Q + shaft] / n2, y[N_Q + link]], axis=1)


class FullStateFeedback(Controller):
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
    feedback. The gains come from :func:`lqr_drive_gains` (LQI on the linearization) and may be
    tuned further by gradient descent (``identification/tune.py``).
    """

    k: Float[Array, "3 6"]
    ki: Float[Array, "3"]
    ref: Reference
    s_op: Float[Array, "3 6"]
    q_op: Float[Array, "3"]
    u_ff: Float[Array, "3"]
    umax: Float[Array, "3"]
    kaw: Float[Array, "3"]
    n1: Float[Array, "3"]
    n2: Float[Array, "3"]

    def __init__(self, p: Params, ref: Reference, k, ki, *, y_op, q_op, u_ff=None, umax=None,
                 kaw=None):
        self.k = jnp.broadcast_to(jnp.asarray(k, float), (3, 6))
        self.ki = jnp.broadcast_to(jnp.asarray(ki, float), (3,))
        self.ref = ref
        self.s_op = full_drive_states(jnp.asarray(y_op, float), p)
        self.q_op = jnp.asarray(q_op, float)
        self.u_ff = jnp.zeros(3) if u_ff is None else jnp.broadcast_to(jnp.asarray(u_ff, float), (3,))
        self.umax = voltage_limits(p) if umax is None else jnp.broadcast_to(jnp.asarray(umax, float), (3,))
        self.kaw = jnp.full(3, 20.0) if kaw is None else jnp.broadcast_to(jnp.asarray(kaw, float), (3,))
        self.n1 = motor_to_link_ratio(p)
        self.n2 = shaft_to_link_ratio(p)

    def init_state(self):
        return jnp.zeros(3)

    def __call__(self, t, y, w):
        q_ref, qd_ref, _ = self.ref(t)
        motor, shaft, link = jnp.array(MOTOR), jnp.array(SHAFT), jnp.array((2, 5, 8))
        s = jnp.stack([y[motor] / self.n1, y[shaft] / self.n2, y[link],
                       y[N_Q + motor] / self.n1, y[N_Q + shaft] / self.n2, y[N_Q + link]], axis=1)
        dq = (q_ref - self.q_op)[:, None]
        s_ref = self.s_op + jnp.concatenate([jnp.broadcast_to(dq, (3, 3)),
                                             jnp.broadcast_to(qd_ref[:, None], (3, 3))], axis=1)
        u_raw = self.u_ff - jnp.sum(self.k * (s - s_ref), axis=1) + w
        u = jnp.clip(u_raw, -self.umax, self.umax)
        dw = self.ki * (s_ref[:, 2] - s[:, 2]) + self.kaw * (u - u_raw)
        return u, dw


def drive_linearization(model, p: Params, y_op, u_op):
    r"""Per joint the 6×6 A and 6×1 B of the drive (θ1, θ2, x, rates) in link units
    (:func:`full_drive_states`), from :func:`robotau_jax.linearize.linearize` at (y_op, u_op)
    and :func:`~robotau_jax.linearize.joint_block`. NumPy, outside jit."""
    import numpy as np

    from .linearize import joint_block, linearize

    A, B = linearize(model, p, jnp.asarray(y_op, float), jnp.asarray(u_op, float))
    n1 = np.asarray(motor_to_link_ratio(p))
    n2 = np.asarray(shaft_to_link_ratio(p))
    out = []
    for k, j in enumerate(("base", "horizontal", "vertical")):
        a, b = joint_block(A, B, j)
        tm = np.diag(1.0 / np.array([n1[k], n2[k], 1.0, n1[k], n2[k], 1.0]))
        out.append((tm @ a @ np.linalg.inv(tm), tm @ b))
    return out


def lqi_augment(a, b):
    """[[A, 0], [−C, 0]] and [B; 0] with C picking the link position x (state 2): the integral
    state is ∫(x_ref − x) dt."""
    import numpy as np

    aa = np.zeros((7, 7))
    aa[:6, :6] = a
    aa[6, 2] = -1.0
    return aa, np.vstack([b, np.zeros((1, 1))])


LQR_DEFAULT_WEIGHTS = {
    # Bryson-style: Q_ii = w_i / (allowed deviation)², R = 1 / (voltage headroom)²
    "dx": 1e-3,      # link position allowed deviation [link units]: the 1 mm step
    "dv": 0.05,      # link speed scale [link units/s]: ≈ the no-load speed at the limit
    "ti": 0.05,      # integral time scale [s]: ∫e over 50 ms
    "w_belt": 1e-2,  # weight on motor/shaft positions relative to the link's
    "du": 37.0,      # voltage headroom above the hold voltage [V]
}


def lqr_weights(p: Params, joint: int, w: dict | None = None):
    """Q (7×7, augmented with the integral state) and R (1×1) of the LQI design, in link
    units. Only the link position x, link speed ẋ and ∫e are weighted strongly; the motor and
    shaft positions get ``w_belt`` times the link's weight (they must follow the link), the motor
    and shaft speeds nothing (the belts are stiff; penalising their speed only slows the
    drive)."""
    import numpy as np

    w = {**LQR_DEFAULT_WEIGHTS, **(w or {})}
    unit = 1.0 if joint > 0 else 0.02 / 1e-3          # base: the 0.02 rad step ~ the 1 mm step
    dx, dv = w["dx"] * unit, w["dv"] * unit
    q = np.diag([w["w_belt"] / dx**2, w["w_belt"] / dx**2, 1.0 / dx**2, 0.0, 0.0, 1.0 / dv**2,
                 1.0 / (dx * w["ti"]) ** 2])
    r = np.array([[1.0 / w["du"] ** 2]])
    return q, r


def lqr_drive_gains(model, p: Params, y_op, u_op, weights: dict | None = None, *,
                    integral: bool = True):
    r"""LQI gains per drive on the linearization at the operating point:
    ``scipy.linalg.solve_continuous_are`` on the augmented (x, ∫e) system with Q/R of
    :func:`lqr_weights`. Returns ``{"k": (3, 6), "ki": (3,)}`` for :class:`FullStateFeedback`
    (``ki = 0`` and plain LQR when ``integral=False``) and the closed-loop poles per joint."""
    import numpy as np
    import scipy.linalg

    ks, kis, cl = [], [], []
    for j, (a, b) in enumerate(drive_linearization(model, p, y_op, u_op)):
        q, r = lqr_weights(p, j, weights)
        if integral:
            aa, bb = lqi_augment(a, b)
        else:
            aa, bb, q = a, b, q[:6, :6]
        P = scipy.linalg.solve_continuous_are(aa, bb, q, r)
        K = np.linalg.solve(r, bb.T @ P)
        ks.append(K[0, :6])
        kis.append(-K[0, 6] if integral else 0.0)
        cl.append(np.linalg.eigvals(aa - bb @ K))
    return {"k": jnp.asarray(np.stack(ks)), "ki": jnp.asarray(np.array(kis))}, cl
