r"""The scipy baseline of ``benchmarks/bench.py``: the closed loop in plain NumPy.

The full ``lagrange`` model (18 states) and the tracking PID of ``identification.sweep`` (3
integrator states, gains ``PID_KP/KI/KD``, gravity feedforward), written out by hand from the
same equations as the JAX code (:func:`numpy_model_rhs`, :func:`numpy_pid`, :func:`numpy_rhs`),
for ``scipy.integrate.solve_ivp`` (:func:`scipy_solve`). :func:`rhs_check` measures the largest
relative difference from the JAX closed loop (~1e-10).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from identification import sweep as S
from robotau_jax.equilibrium import static_equilibrium
from robotau_jax.models import LINK, Lagrange
from robotau_jax.params import Params

RTOL, ATOL = 1e-6, 1e-8   # every solver of the benchmark, the baseline's included


def _held(p: Params):
    """The benchmark's start: the lagrange model at rest, holding TRACK_Q0 against gravity."""
    return static_equilibrium(Lagrange(), p, S.TRACK_Q0)[0]


def numpy_params(p: Params) -> dict:
    """Per-joint NumPy vectors (order b, h, v) and scalars, computed once per parameter set."""
    g = lambda name: np.array([float(getattr(p, name + j)) for j in "bhv"])  # noqa: E731
    m2, D = float(p.m2), float(p.D)
    rp4 = g("rp4")
    s4 = np.array([1.0, 1.0 / rp4[1] ** 2, 1.0 / rp4[2] ** 2])   # pulley-4 rate per link rate, squared
    i = g("i")
    rp3 = g("rp3")
    P = dict(
        i=i, rp3=rp3, KT1=g("KT1"), KT2=g("KT2"), Kt=g("Kt"), Ra=g("Ra"),
        c1=g("cm") + g("c1"), c2=g("c2"), c3=g("c3") * s4,
        J1=g("Jm") + g("Jp1"), J2=g("Jp2") + g("Jp3"), J3=g("Jp4") * s4,
        m2=m2, D=D, g=float(p.g), Izz=float(p.Izz1) + float(p.Izz2),
        # PID (link units through the nominal ratio), gravity feedforward, limits
        N=np.array([i[0] ** 2, i[1] / rp3[1], i[2] / rp3[2]]),
        kp=np.array(S.PID_KP), ki=np.array(S.PID_KI), kd=np.array(S.PID_KD), kaw=20.0,
        umax=g("Umax"),
        uff=np.array([0.0, 0.0, float(p.Rav) * m2 * float(p.g) * rp3[2] / (i[2] * float(p.Ktv))]),
        q0=np.array(S.TRACK_Q0), dq=np.array(S.TRACK_DQ), w=2.0 * math.pi / S.TRACK_T,
    )
    return P


def numpy_model_rhs(P: dict, y: np.ndarray, u: np.ndarray) -> np.ndarray:
    r"""dy/dt of the 18-state Lagrange model in plain NumPy (independent of the JAX code).

    Per joint (θ1, θ2, x) with belt stretches e1 = θ2 − θ1/i and e2 = x − θ2/i (base) or
    rp3·θ2 − x (carriages): elastic forces [KT1·e1/i, −KT1·e1 + KT2·e2/i, −KT2·e2] (base),
    [KT1·e1/i, −KT1·e1 − rp3·KT2·e2, KT2·e2] (carriages); viscous −c·q̇; motor Kt(U − Kt·θ̇1)/Ra;
    arm: Coriolis −2·m2·r·ṙ·θ̇ on θ, +m2·r·θ̇² on r, gravity −m2·g on z; mass matrix diagonal
    but for the θ–r term m2·D.
    """
    q = y[:9].reshape(3, 3)       # rows: joints b, h, v; columns: θ1, θ2, x
    qd = y[9:].reshape(3, 3)
    th1, th2, x = q[:, 0], q[:, 1], q[:, 2]
    i, KT1, KT2, rp3 = P["i"], P["KT1"], P["KT2"], P["rp3"]
    e1 = th2 - th1 / i
    k1 = KT1 * e1
    f = np.empty((3, 3))
    f[:, 0] = k1 / i + P["Kt"] * (u - P["Kt"] * qd[:, 0]) / P["Ra"] - P["c1"] * qd[:, 0]
    e2b = x[0] - th2[0] / i[0]
    k2 = KT2[1:] * (rp3[1:] * th2[1:] - x[1:])
    f[0, 1] = -k1[0] + KT2[0] * e2b / i[0]
    f[0, 2] = -KT2[0] * e2b
    f[1:, 1] = -k1[1:] - rp3[1:] * k2
    f[1:, 2] = k2
    f[:, 1] -= P["c2"] * qd[:, 1]
    f[:, 2] -= P["c3"] * qd[:, 2]
    m2, D = P["m2"], P["D"]
    r, thd, rd = x[1], qd[0, 2], qd[1, 2]
    f[0, 2] -= 2.0 * m2 * r * rd * thd
    f[1, 2] += m2 * r * thd * thd
    f[2, 2] -= m2 * P["g"]
    M = np.column_stack([P["J1"], P["J2"], P["J3"]])
    M[0, 2] += P["Izz"] + m2 * (D * D + r * r)
    M[1, 2] += m2
    M[2, 2] += m2
    qdd = f / M
    a, b, mD = M[0, 2], M[1, 2], m2 * D
    det = a * b - mD * mD
    qdd[0, 2] = (b * f[0, 2] - mD * f[1, 2]) / det
    qdd[1, 2] = (a * f[1, 2] - mD * f[0, 2]) / det
    return np.concatenate([y[9:], qdd.ravel()])


def numpy_pid(P: dict, t: float, y: np.ndarray, xi: np.ndarray):
    """PID on the motor encoders with anti-windup (same law as ``controllers.PID``)."""
    c = np.cos(P["w"] * t)
    s = np.sin(P["w"] * t)
    qref = P["q0"] + P["dq"] * 0.5 * (1.0 - c)
    qdref = P["dq"] * (0.5 * P["w"]) * s
    N = P["N"]
    e = qref - y[[0, 3, 6]] / N
    ed = qdref - y[[9, 12, 15]] / N
    u_raw = P["kp"] * e + xi + P["kd"] * ed + P["uff"]
    u = np.clip(u_raw, -P["umax"], P["umax"])
    return u, P["ki"] * e + P["kaw"] * (u - u_raw)


def numpy_rhs(t: float, s: np.ndarray, P: dict) -> np.ndarray:
    """Closed loop, state (y(18), PID integrators(3)), for ``scipy.integrate.solve_ivp``."""
    y, xi = s[:18], s[18:]
    u, dx = numpy_pid(P, t, y, xi)
    return np.concatenate([numpy_model_rhs(P, y, u), dx])


def scipy_solve(p: Params, ts: np.ndarray, method: str, rtol=RTOL, atol=ATOL):
    """One member with ``solve_ivp``; returns link positions (n, 3) and the RHS call count."""
    from scipy.integrate import solve_ivp

    P = numpy_params(p)
    y0 = np.concatenate([np.asarray(_held(p)), np.zeros(3)])
    sol = solve_ivp(numpy_rhs, (ts[0], ts[-1]), y0, method=method, t_eval=ts, args=(P,),
                    rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(f"solve_ivp({method}) failed: {sol.message}")
    return sol.y[list(LINK)].T, sol.nfev


def rhs_check(model, p: Params, n: int = 20, seed: int = 1) -> float:
    """Largest relative difference of :func:`numpy_rhs` and the JAX closed loop at random states."""
    rng = np.random.default_rng(seed)
    ctrl = S.tracking_controller(p)
    P = numpy_params(p)

    @jax.jit
    def jax_rhs(t, y, x):
        u, dx = ctrl(t, y, x)
        return jnp.concatenate([model(p, y, u), dx])

    y0 = np.asarray(_held(p))
    worst = 0.0
    for _ in range(n):
        t = rng.uniform(0, S.TRACK_T)
        y = y0 + rng.normal(size=18) * np.r_[np.full(9, 1e-3), np.full(9, 0.1)]
        x = rng.normal(size=3)
        a = np.asarray(jax_rhs(t, y, x))
        b = numpy_rhs(t, np.r_[y, x], P)
        worst = max(worst, float(np.max(np.abs(a - b) / (np.abs(a) + 1e-9 * np.max(np.abs(a))))))
    return worst


__all__ = ["ATOL", "RTOL", "numpy_model_rhs", "numpy_params", "numpy_pid", "numpy_rhs", "rhs_check",
           "scipy_solve"]
