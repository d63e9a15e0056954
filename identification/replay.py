r"""The closed loop of a recording: the controller that ran, replayed with the model (DIDIM).

:func:`closed_loop` simulates the recorded controller (gains from the sidecar, see
:mod:`identification.recording`) in the loop with the model, driven by the recorded
references, from the static equilibrium whose motor encoders read the first reference sample
(:func:`robotau_jax.equilibrium.static_equilibrium`; the PID integrators start at the hold
voltage): the simulation stays next to the arm for
the whole recording however long it is, because the same feedback that held the real arm
holds the model; the voltages are an *output* of the simulation and are compared with the
logged ones.

A sampled-data controller that runs once per sample is replayed on the recorded encoders
(:func:`reads_recorded_encoders`): the replay's controller then computes, sample by sample,
the voltage the drive computed, from the readings the drive had, and the model's arm is driven
by it. The quantization's effect on the loop (a voltage jitter that moves the real arm by a
count or two, slowly and differently in every run) is then in the model's input as it was in
the arm's, and what is left in the residuals is the sensors' own noise.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from robotau_jax.controllers import PID
from robotau_jax.drive import motor_to_link_ratio, voltage_limits
from robotau_jax.equilibrium import static_equilibrium
from robotau_jax.layout import LINK, MOTOR
from robotau_jax.params import Params
from robotau_jax.references import AbstractReference, SampledReference
from robotau_jax.simulate import simulate

from .io import DataError
from .recording import EXC_COLS, MOTOR_COLS, REF_COLS, Recording, controller_cycles, vec3

# Sample-aligned fixed steps (:func:`closed_loop_fixed`): RK4 substeps per sample, as many as
# make dt·|λ|max ≤ H_LAMBDA for the fastest closed-loop mode at the start (9 on the shipped
# 200 Hz recording). The replay's error is then a few thousandths of the noise σ per sample
# (0.005σ at most, 0.0007σ rms on the shipped recording at its truth, against 60 substeps),
# which moves the estimates by less than σ/10 jointly; its Jacobian matches finite
# differences of the adaptive solve at rtol 1e-12 to 1e-3 (tests/test_identification.py);
# benchmarks/identification_profile.py times it against the adaptive solve.
H_LAMBDA = 1.0
# Replayed on the recorded encoders the model's arm is not held by the feedback, so the
# integration error accumulates over the recording instead of being corrected: on a 30 s,
# 1 kHz recording 2 substeps (dt·|λ| = 0.53) shift the first belts' estimates by up to 1.9σ
# against 8, which dt·|λ| ≤ 0.4 (3 substeps) brings to about a fifth of that (RK4: error ∝ dt⁴).
H_LAMBDA_RECORDED_ENCODERS = 0.4

SIM_RTOL = 1e-8
SIM_ATOL = 1e-10
TRUTH_RTOL = 1e-10     # the synthetic recording is integrated more accurately than it is fitted
TRUTH_ATOL = 1e-12


class LoopSetup(eqx.Module):
    """Everything the closed-loop replay needs, as arrays (a pytree, so it can be vmapped).

    ``cycles`` = 0: the continuous PID of :class:`robotau_jax.controllers.PID`. ``cycles`` ≥ 1:
    the sampled-data PID of :func:`closed_loop_fixed`, run ``cycles`` times per sample interval
    (controller period = sample period / cycles), its output applied ``delay`` controller
    periods late."""

    ts: jax.Array
    ref_q: jax.Array      # (n, 3)
    ref_qd: jax.Array     # (n, 3)
    kp: jax.Array
    ki: jax.Array
    kd: jax.Array
    kaw: jax.Array
    u_ff: jax.Array
    umax: jax.Array
    ratio: jax.Array | None = None              # encoder → link units; None: the params' nominal
    u_exc: jax.Array | None = None              # (n, 3) voltage added to the PID's output (sampled-data)
    measured: jax.Array | None = None           # (n, 3) motor encoders the sampled controller read (rad)
    cycles: int = eqx.field(static=True, default=0)
    delay: int = eqx.field(static=True, default=0)


def reference_velocity(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """What the controller uses as q̇_ref: central differences of the sampled reference."""
    return np.gradient(q, t, axis=0)


def reads_recorded_encoders(rec: Recording) -> bool:
    """Whether the recording holds every reading its controller acted on: a sampled-data
    controller that runs once per sample, and the three motor encoder columns (what it reads).

    Then the replay's controller reads those columns instead of the simulated encoders
    (``loop_setup(measured_feedback=True)``): its voltage is the one the drive computed, so the
    encoders' quantization, which went round the real loop as a voltage jitter and moved the
    arm, drives the model's arm in the same way, and the model has no error left but the
    sensors' own (the closed-loop identification's direct method)."""
    c = rec.meta.get("controller") or {}
    if not rec.closed_loop or c.get("sample_period_s") is None:
        return False
    return (controller_timing(c, float(np.median(np.diff(rec.t))))["cycles"] == 1
            and all(k in rec.columns for k in MOTOR_COLS))


def loop_setup(rec: Recording, p: Params, *, measured_feedback: bool = False) -> LoopSetup:
    if not rec.closed_loop:
        raise DataError(f"{rec.path}: identification needs the controller that ran (sidecar "
                        "'controller' with gains) and the reference columns; open-loop replay of "
                        "recorded voltages drifts (free integrators, gravity on z)")
    c = rec.meta["controller"]
    side = str(rec.sidecar)
    t = rec.t
    q = np.column_stack([rec.columns[k] for k in REF_COLS])
    lim = rec.meta.get("voltage_limit")
    umax = (np.asarray(vec3(lim, "voltage_limit", side)) if lim is not None
            else np.asarray(voltage_limits(p), float))
    timing = controller_timing(c, float(np.median(np.diff(t))))
    resolution = rec.meta.get("encoder_resolution", {})      # checked by load_recording
    if measured_feedback and not reads_recorded_encoders(rec):
        raise DataError(f"{side}: the recorded encoders are the controller's input only for a "
                        "sampled-data controller that runs once per sample, with all three motor "
                        "encoder columns")
    return LoopSetup(
        ts=jnp.asarray(t), ref_q=jnp.asarray(q), ref_qd=jnp.asarray(reference_velocity(t, q)),
        kp=jnp.asarray(vec3(c["kp"], "kp", side)), ki=jnp.asarray(vec3(c.get("ki", 0.0), "ki", side)),
        kd=jnp.asarray(vec3(c["kd"], "kd", side)),
        kaw=jnp.asarray(vec3(c.get("kaw", 20.0), "kaw", side)),
        u_ff=jnp.asarray(vec3(c.get("u_ff", 0.0), "u_ff", side)), umax=jnp.asarray(umax),
        ratio=(jnp.asarray(vec3(rec.meta["motor_to_link_ratio"], "motor_to_link_ratio", side))
               if "motor_to_link_ratio" in rec.meta else None),
        u_exc=(jnp.asarray(np.column_stack([rec.columns[k] for k in EXC_COLS]))
               if EXC_COLS[0] in rec.columns else None),
        measured=(jnp.asarray(np.column_stack([on_count_grid(rec.columns[k], resolution.get(k))
                                               for k in MOTOR_COLS]))
                  if measured_feedback else None),
        **timing)


def on_count_grid(x: np.ndarray, q: float | None, *, tol: float = 0.01) -> np.ndarray:
    """Readings ``x`` of an encoder with resolution ``q`` put back exactly on their grid
    ``q·(n + c)`` (``c``, the zero's fraction of a count, from the readings' circular mean);
    readings further than ``tol`` counts from any such grid, or no ``q``, are returned as they are.

    Replayed on its recorded encoders the model's arm runs open loop, driven by the voltage the
    controller computes from them: a file's rounding of the readings (``%.10g`` of a motor angle
    is 10⁻⁵ count) reaches that voltage through the derivative term, and integrated over a long
    recording it makes the replayed arm drift slowly, which the stiffest groups' estimates take
    up as bias."""
    if q is None:
        return x
    f = np.asarray(x, float) / q
    c = float(np.angle(np.mean(np.exp(2j * np.pi * f))) / (2 * np.pi))
    n = np.round(f - c)
    if np.max(np.abs(f - c - n)) > tol:
        return x
    return q * (n + c)


def encoder_reading(x, q, offset):
    """What an encoder of resolution ``q`` whose zero sits ``offset`` into a count reads at the
    true angle ``x``: ``round((x + offset)/q)·q − offset`` (NumPy or JAX arrays alike)."""
    return jnp.round((x + offset) / q) * q - offset


def controller_timing(c: dict, h: float) -> dict:
    """``cycles`` and ``delay`` of :class:`LoopSetup` from a sidecar's controller entry (checked
    by :func:`identification.recording.load_recording`): ``sample_period_s`` absent means a
    continuous controller."""
    Tc = c.get("sample_period_s")
    if Tc is None:
        return {"cycles": 0, "delay": 0}
    return {"cycles": controller_cycles(h, Tc), "delay": int(c.get("delay_samples", 0))}


def closed_loop(model, p: Params, setup: LoopSetup, *, adjoint=None, rtol: float = SIM_RTOL,
                atol: float = SIM_ATOL, max_steps: int = 200_000):
    """Simulate the recorded controller in the loop: returns ``(outputs (n, 9), ok)``.

    Outputs, in the order of :data:`OUTPUTS`: motor encoders (motor side), link positions,
    controller voltages.

    Tolerances: Tsit5 at rtol = 1e-8 (not the simulator's 1e-6 default), where the steps are
    limited by accuracy rather than by the stability of the belt modes, so the forward-mode
    sensitivities solved on the primal's steps agree with finite differences.
    """
    if setup.cycles or setup.u_exc is not None:
        raise ValueError("closed_loop: a sampled-data controller is replayed by closed_loop_fixed")
    y0, u_hold = static_equilibrium(model, p, setup.ref_q[0])
    ctrl = _pid(p, setup, u_hold - setup.u_ff)
    tr = simulate(model, p, y0, setup.ts, controller=ctrl, adjoint=adjoint, rtol=rtol, atol=atol,
                  max_steps=max_steps, throw=False)
    out = jnp.concatenate([tr.ys[:, jnp.array(MOTOR)], tr.ys[:, jnp.array(LINK)], tr.us], axis=1)
    return out, tr.ok


class _Segment(AbstractReference):
    """The sampled reference over one sample interval [t0, t0 + h]: linear, as
    :class:`~robotau_jax.references.SampledReference` interpolates it."""

    t0: jax.Array
    h: jax.Array
    q0: jax.Array
    q1: jax.Array
    v0: jax.Array
    v1: jax.Array

    def __call__(self, t):
        a = (t - self.t0) / self.h
        return self.q0 + a * (self.q1 - self.q0), self.v0 + a * (self.v1 - self.v0), jnp.zeros(3)


# RK4 as stages (c_i, a_i, b_i): stage i evaluates f at t + c_i·dt, s + a_i·dt·k_{i−1}
_RK4 = np.array([[0.0, 0.0, 1 / 6], [0.5, 0.5, 1 / 3], [0.5, 0.5, 1 / 3], [1.0, 1.0, 1 / 6]])


def _pid(p: Params, setup: LoopSetup, x0) -> PID:
    ref = SampledReference(setup.ts, setup.ref_q, setup.ref_qd, jnp.zeros_like(setup.ref_q))
    pid = PID(p, ref, setup.kp, setup.ki, setup.kd, umax=setup.umax, kaw=setup.kaw,
              u_ff=setup.u_ff, x0=x0)
    return pid if setup.ratio is None else eqx.tree_at(lambda c: c.ratio, pid, setup.ratio)


def substeps(model, p: Params, setup: LoopSetup) -> int:
    """RK4 substeps per sample (per controller period for a sampled-data controller) for
    :func:`closed_loop_fixed`: dt·|λ|max ≤ :data:`H_LAMBDA` (:data:`H_LAMBDA_RECORDED_ENCODERS`
    for a controller that reads the recorded encoders), λ the eigenvalues of the closed
    loop's Jacobian at the starting equilibrium (with the continuous PID: the fastest modes are
    the plant's own)."""
    lam = np.linalg.eigvals(np.asarray(closed_loop_jacobian(model, p, setup)))
    h = float(setup.ts[1] - setup.ts[0]) / max(setup.cycles, 1)    # per controller period
    bound = H_LAMBDA if setup.measured is None else H_LAMBDA_RECORDED_ENCODERS
    return max(1, int(np.ceil(h * float(np.max(np.abs(lam))) / bound)))


@eqx.filter_jit
def closed_loop_jacobian(model, p: Params, setup: LoopSetup):
    """∂ṡ/∂s of the closed loop (plant state and PID state s) at the starting equilibrium:
    its eigenvalues are the loop's modes."""
    y0, u_hold = static_equilibrium(model, p, setup.ref_q[0])
    pid = _pid(p, setup, u_hold - setup.u_ff)
    s0 = jnp.concatenate([y0, pid.init_state()])
    ny = model.n_y

    def field(s):
        u, dx = pid(setup.ts[0], s[:ny], s[ny:])
        return jnp.concatenate([model(p, s[:ny], u), dx])

    return jax.jacfwd(field)(s0)


def oscillatory_modes_hz(model, p: Params, setup: LoopSetup) -> list[float]:
    """Frequencies [Hz] of the closed loop's oscillatory modes at the starting equilibrium
    (eigenvalues λ of its Jacobian with |Im λ| > 0.1·|Re λ|, frequency |λ|/2π), ascending."""
    lam = np.linalg.eigvals(np.asarray(closed_loop_jacobian(model, p, setup)))
    return sorted({round(float(abs(l)) / (2 * np.pi), 1) for l in lam if abs(l.imag) > 0.1 * abs(l.real)})


def closed_loop_fixed(model, p: Params, setup: LoopSetup, *, n_sub: int, quantum=None):
    r""":func:`closed_loop` by classical RK4 with ``n_sub`` equal steps inside every sample
    interval (as a drive's own loop would be simulated), as one ``lax.scan``: the same
    outputs, a cost fixed in advance (no step-size control, so vmapped starts cost what one
    start costs), and forward- and reverse-mode derivatives of the discrete solution.

    With ``s = (y, x)`` the plant and PID states, each step is

        k1 = f(t, s),  k2 = f(t + dt/2, s + dt/2·k1),  k3 = f(t + dt/2, s + dt/2·k2),
        k4 = f(t + dt, s + dt·k3),   s ← s + dt/6·(k1 + 2k2 + 2k3 + k4),   dt = h/n_sub.

    A sampled-data controller (``setup.cycles`` ≥ 1) is replayed by :func:`_sampled_loop`
    instead, with ``n_sub`` RK4 steps per controller period and the voltage held between
    updates; ``quantum = (q, offset)`` (motor-encoder count and the encoder's zero within one
    count, rad, (3,) each) quantizes what it measures (for making recordings: a quantized
    replay has no useful derivatives).
    """
    if setup.cycles:
        return _sampled_loop(model, p, setup, n_sub=n_sub, quantum=quantum)
    y0, u_hold = static_equilibrium(model, p, setup.ref_q[0])
    pid = _pid(p, setup, u_hold - setup.u_ff)
    ny = model.n_y
    ts = setup.ts

    def f(ctrl, t, s):
        u, dx = ctrl(t, s[:ny], s[ny:])
        return jnp.concatenate([model(p, s[:ny], u), dx])

    def sample(s, k):
        t0, h = ts[k], ts[k + 1] - ts[k]
        seg = _Segment(t0, h, setup.ref_q[k], setup.ref_q[k + 1], setup.ref_qd[k], setup.ref_qd[k + 1])
        ctrl = eqx.tree_at(lambda c: c.ref, pid, seg)
        dt = h / n_sub

        def step(s, j):
            t = t0 + j * dt

            def stage(carry, cab):              # one RK4 stage: traced once, not four times
                k, acc = carry
                c, a, b = cab[0], cab[1], cab[2]
                k = f(ctrl, t + c * dt, s + a * dt * k)
                return (k, acc + b * k), None

            (_, acc), _ = jax.lax.scan(stage, (jnp.zeros_like(s), jnp.zeros_like(s)), _RK4)
            return s + dt * acc, None

        s, _ = jax.lax.scan(step, s, jnp.arange(n_sub, dtype=ts.dtype))
        return s, s

    s0 = jnp.concatenate([y0, pid.init_state()])
    _, ss = jax.lax.scan(sample, s0, jnp.arange(ts.shape[0] - 1))
    ss = jnp.concatenate([s0[None], ss])
    ys, xs = ss[:, :ny], ss[:, ny:]
    us = jax.vmap(lambda t, y, x: pid(t, y, x)[0])(ts, ys, xs)
    out = jnp.concatenate([ys[:, jnp.array(MOTOR)], ys[:, jnp.array(LINK)], us], axis=1)
    return out, jnp.all(jnp.isfinite(out))


def _sampled_loop(model, p: Params, setup: LoopSetup, *, n_sub: int, quantum=None):
    r"""The drive's discrete PID: at every controller instant ``t_c`` (period ``T = h/cycles``)

        q_c = Q(θ1(t_c))/N,   v_c = (q_c − q_{c−1})/T            (speed by backward difference)
        e_c = r(t_c) − q_c,   u_raw = kp·e_c + x_c + kd·(ṙ(t_c) − v_c) + u_ff,   u_c = clip(u_raw, ±umax)
        x_{c+1} = x_c + T·(ki·e_c + kaw·(u_c − u_raw))              (forward-Euler integrator, volts)

    (plus the injected voltage ``u_exc`` in ``u_raw``, when the recording has one);
    ``r, ṙ``: the ``*_ref`` columns and their central differences, linear between samples;
    ``Q``: the encoder's quantization (none with ``quantum=None``). The voltage ``u_c`` is held
    (zero-order hold) from ``t_c + delay·T`` for one period; the logged voltage of a sample is
    the ``u_c`` computed at its instant. At the start (the equilibrium) ``q_{−1} = q_0``,
    ``x_0`` = hold voltage − ``u_ff`` and the voltage pending from before the start is the hold
    voltage.
    """
    y0, u_hold = static_equilibrium(model, p, setup.ref_q[0])
    ratio = motor_to_link_ratio(p) if setup.ratio is None else setup.ratio
    ts, nc = setup.ts, setup.cycles
    motor = jnp.array(MOTOR)

    if setup.measured is not None and nc != 1:
        raise ValueError("closed_loop_fixed: the recorded encoders can be the controller's input "
                         "only where it runs once per sample")

    def measure(y, k):
        if setup.measured is not None:
            return setup.measured[k] / ratio
        th = y[motor]
        if quantum is not None:
            q, off = quantum
            th = encoder_reading(th, q, off)
        return th / ratio

    def control(c, y, k, frac, T, at=None):
        x, q_prev, u_pending = c
        q_ref = setup.ref_q[k] + frac * (setup.ref_q[k + 1] - setup.ref_q[k])
        qd_ref = setup.ref_qd[k] + frac * (setup.ref_qd[k + 1] - setup.ref_qd[k])
        q = measure(y, k if at is None else at)
        e = q_ref - q
        u_raw = setup.kp * e + x + setup.kd * (qd_ref - (q - q_prev) / T) + setup.u_ff
        if setup.u_exc is not None:
            u_raw = u_raw + setup.u_exc[k] + frac * (setup.u_exc[k + 1] - setup.u_exc[k])
        u = jnp.clip(u_raw, -setup.umax, setup.umax)
        x = x + T * (setup.ki * e + setup.kaw * (u - u_raw))
        applied = u if setup.delay == 0 else u_pending
        return (x, q, u), applied, u

    def hold(y, u, dt):                         # n_sub RK4 steps with the voltage held
        def step(y, _):
            def stage(carry, cab):
                k, acc = carry
                k = model(p, y + cab[1] * dt * k, u)
                return (k, acc + cab[2] * k), None

            (_, acc), _ = jax.lax.scan(stage, (jnp.zeros_like(y), jnp.zeros_like(y)), _RK4)
            return y + dt * acc, None

        return jax.lax.scan(step, y, None, length=n_sub)[0]

    def sample(carry, k):
        h = ts[k + 1] - ts[k]
        T = h / nc

        def cycle(carry, j):
            y, c = carry
            c, applied, u = control(c, y, k, j / nc, T)
            return (hold(y, applied, T / n_sub), c), u

        (y, c), us = jax.lax.scan(cycle, carry, jnp.arange(nc, dtype=ts.dtype))
        return (y, c), (carry[0], us[0])

    q0 = measure(y0, 0)
    c0 = (u_hold - setup.u_ff, q0, u_hold)
    (yN, cN), (ys, us) = jax.lax.scan(sample, (y0, c0), jnp.arange(ts.shape[0] - 1))
    # the last sample: its state and the voltage the controller computes there
    k_last = ts.shape[0] - 2
    _, _, uN = control(cN, yN, k_last, 1.0, (ts[-1] - ts[-2]) / nc, at=k_last + 1)
    ys = jnp.concatenate([ys, yN[None]])
    us = jnp.concatenate([us, uN[None]])
    out = jnp.concatenate([ys[:, motor], ys[:, jnp.array(LINK)], us], axis=1)
    return out, jnp.all(jnp.isfinite(out))
