r"""Controller design: gains for the laws of :mod:`robotau_jax.controllers`.

* :func:`thesis_state_gains`: the thesis's K1 (eq. 98) by pole placement on its reduced
  vertical model (eqs. 88–95).
* :func:`lqr_drive_gains`: LQI on each drive's linearization at an operating point, for
  :class:`~robotau_jax.controllers.FullStateFeedback`.
* :func:`classical_pid_gains`, :func:`thesis_gains`, :func:`ctc_initial_gains`: classical
  rules on the rigid drive model; the starting points of gradient tuning
  (:mod:`identification.tune`).

NumPy/SciPy, outside jit: a design is computed once, then its gains are pytrees.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .drive import drive_reflected, motor_constants, motor_to_link_ratio, shaft_to_link_ratio
from .layout import OPERATING_POINT
from .params import Params


def thesis_state_gains(p: Params, poles=(-3.1, -6.0, -31.0)):
    """K1 of eq. 98 by pole placement on :func:`thesis_reduced_vertical` (``scipy.signal.place_poles``,
    the KNV/Tits–Yang method of MATLAB's ``place``), B's zero first column dropped.

    Returns ``(K, closed_loop_poles)``: K is 2×3 (rows: Uv, g), the thesis's K1 rows 2–3.
    Runs outside jit (NumPy/SciPy).
    """
    import scipy.signal

    from .models import thesis_reduced_vertical

    A, B = (np.asarray(m, dtype=float) for m in thesis_reduced_vertical(p))
    res = scipy.signal.place_poles(A, B, np.asarray(poles, dtype=float))
    K = res.gain_matrix
    return K, np.linalg.eigvals(A - B @ K)




def drive_linearization(model, p: Params, y_op, u_op):
    r"""Per joint the 6×6 A and 6×1 B of the drive (θ1, θ2, x, rates) in link units
    (:func:`full_drive_states`), from :func:`robotau_jax.linearize.linearize` at (y_op, u_op)
    and :func:`~robotau_jax.linearize.joint_block`. NumPy, outside jit."""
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


def classical_pid_gains(p: Params, wn=(15.0, 15.0, 15.0)) -> dict:
    r"""A classically tuned PID per joint (the baseline where the thesis design is not usable).

    Rigid drive model M·ẍ + B·ẋ = G·U with G = N·Kt/Ra, M and B the link, drive and back-EMF
    terms reflected to the link: PD for a critically damped ω_n (kp = M·ω_n²/G,
    kd = max(2·ζ·ω_n·M − B, 0)/G, so kd = 0 on these overdamped drives), then because the
    drives are so overdamped, kp is set for a first-order closed loop of bandwidth ω_n,
    kp = B·ω_n/G, and ki = kp·ω_n/4 (integral corner a quarter of the bandwidth, Ziegler–
    Nichols-like margin).
    """
    kt, ra = motor_constants(p)
    n = motor_to_link_ratio(p)
    m_d, b_d = drive_reflected(p)
    G = n * kt / ra
    B = b_d + n**2 * kt**2 / ra
    M = m_d + jnp.array([p.Izz1 + p.Izz2 + p.m2 * (p.D**2 + OPERATING_POINT[1] ** 2), p.m2, p.m2])
    wn = jnp.asarray(wn, float)
    kp = B * wn / G
    kd = jnp.maximum(2 * wn * M - B, 0.0) / G + 1e-3 * kp / wn
    ki = kp * wn / 4.0
    return {"kp": kp, "ki": ki, "kd": kd}


def thesis_gains(p: Params, k2: float = 100.0) -> dict:
    """The thesis's design as state gains k (rows b, h, v; columns θ1, θ̇1, θ2) and k2: K1 row 2
    (Uv) on the vertical drive with K2 = 100; base and horizontal (not designed in the thesis)
    get the equivalent of the classical PD (k on θ1 = kp/N, on θ̇1 = kd/N, a tiny θ2 term)."""
    K, _ = thesis_state_gains(p)
    c = classical_pid_gains(p)
    n = motor_to_link_ratio(p)
    k = jnp.stack([c["kp"] / n, c["kd"] / n, 1e-3 * c["kp"] / n], axis=1)
    k = k.at[2].set(jnp.asarray(K[0]))
    k2 = c["kp"].at[2].set(k2)
    return {"k": k, "k2": k2}


def ctc_initial_gains(wn=(15.0, 15.0, 15.0)) -> dict:
    wn = jnp.asarray(wn, float)
    return {"kp": wn**2, "kd": 2 * wn}


__all__ = ["LQR_DEFAULT_WEIGHTS", "classical_pid_gains", "ctc_initial_gains", "drive_linearization",
           "lqi_augment", "lqr_drive_gains", "lqr_weights", "thesis_gains", "thesis_state_gains"]
