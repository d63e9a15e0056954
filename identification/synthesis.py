r"""Synthetic recordings made by the simulator (``robotau record``): a PID-controlled arm
tracking an exciting trajectory, logged as a real rig would log it.

Excitation: finite Fourier series per joint (Swevers et al.), at rest at the start of every
period, scaled to a given excursion about the workspace centre; several random draws are
simulated and the one with the best-conditioned noise-scaled sensitivity of the 24 base
groups is kept. Measurement: encoders quantized to their resolution, voltages with ADC
noise; the truth is integrated more tightly (:data:`~identification.replay.TRUTH_RTOL`)
than identification integrates the model.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from robotau_jax.drive import motor_to_link_ratio, voltage_limits
from robotau_jax.equilibrium import hold_voltage
from robotau_jax.models import Lagrange
from robotau_jax.params import Params

from .parametrization import BASE_GROUPS_UNKNOWN, scale_groups
from .recording import (EXC_COLS, FORMAT, LINK_COLS, MOTOR_COLS, REF_COLS, U_COLS, controller_cycles,
                        noise_sigmas)
from .replay import (TRUTH_ATOL, TRUTH_RTOL, LoopSetup, closed_loop, closed_loop_fixed, encoder_reading,
                     reference_velocity, substeps)

WORKSPACE_CENTRE = (math.pi / 2, 0.49, 0.52)
DEFAULT_AMPLITUDE = (0.12, 0.05, 0.05)     # peak excursion from the centre [rad, m, m]


def fourier_series(a, b, period, centre, t):
    """q(t), q̇(t) of :class:`FourierTrajectory`'s series (traceable): ``(n, 3)`` each."""
    k = jnp.arange(1, a.shape[1] + 1, dtype=t.dtype)
    w = 2 * jnp.pi / period
    arg = t[:, None] * (k * w)[None, :]
    s, c = jnp.sin(arg), jnp.cos(arg)
    return s @ (a / (k * w)).T - c @ (b / (k * w)).T + centre, c @ a.T + s @ b.T


@dataclass
class FourierTrajectory:
    r"""q_j(t) = c_j + Σ_k a_jk/(kω)·sin(kωt) − b_jk/(kω)·cos(kωt) + o_j + d_j·t, ω = 2π/period.

    Coefficients satisfy Σ_k a_jk = 0 and Σ_k k·b_jk = 0: zero acceleration at t = 0 (and at
    every period) and, without drift, zero velocity, so the arm starts from rest; ``o_j``
    centres the excursion. The drift ``d`` (per second, default none) moves each period a
    little along, so that the periods do not read the encoders at the same place within a count
    (:func:`identification.optimal_design.quantization_drift`).
    """

    a: np.ndarray          # (3, K)
    b: np.ndarray          # (3, K)
    period: float
    centre: np.ndarray     # (3,)
    drift: np.ndarray | None = None     # (3,) per second

    def __call__(self, t: np.ndarray):
        t = np.asarray(t, float)
        q, qd = fourier_series(jnp.asarray(self.a), jnp.asarray(self.b), self.period,
                               jnp.asarray(self.centre), jnp.asarray(t))
        q, qd = np.asarray(q), np.asarray(qd)
        if self.drift is not None:
            d = np.asarray(self.drift, float)
            q, qd = q + np.multiply.outer(t, d), qd + d
        return q, qd

    @staticmethod
    def random(rng: np.random.Generator, period: float, n_harmonics: int = 5,
               amplitude=DEFAULT_AMPLITUDE, centre=WORKSPACE_CENTRE) -> "FourierTrajectory":
        K = n_harmonics
        a = rng.normal(size=(3, K))
        b = rng.normal(size=(3, K))
        k = np.arange(1, K + 1)
        a -= a.mean(axis=1, keepdims=True)                       # Σ a = 0
        b -= np.outer(b @ k, k) / (k @ k)                         # Σ k·b = 0
        tr = FourierTrajectory(a, b, period, np.zeros(3))
        tt = np.linspace(0, period, 2001)
        q, _ = tr(tt)
        mid = 0.5 * (q.max(0) + q.min(0))
        half = 0.5 * (q.max(0) - q.min(0))
        scale = np.asarray(amplitude) / half
        tr.a *= scale[:, None]
        tr.b *= scale[:, None]
        tr.centre = np.asarray(centre) - mid * scale
        return tr

    def to_json(self) -> dict:
        out = {"type": "fourier", "period_s": self.period, "a": self.a.tolist(),
               "b": self.b.tolist(), "centre": self.centre.tolist()}
        if self.drift is not None:
            out["drift_per_s"] = np.asarray(self.drift, float).tolist()
        return out


@dataclass
class RecordOptions:
    duration: float = 6.0
    sample_rate: float = 200.0
    periods: int = 2
    n_harmonics: int = 8
    amplitude: tuple = DEFAULT_AMPLITUDE
    candidates: int = 6                          # 0: one random trajectory, not scored (tests)
    kp: tuple = (400.0, 4000.0, 4000.0)
    ki: tuple = (400.0, 4000.0, 4000.0)
    kd: tuple = (25.0, 150.0, 150.0)
    kaw: tuple = (20.0, 20.0, 20.0)
    voltage_limit: tuple | None = None          # default: the params' Umax
    motor_counts_per_rev: int = 8192             # 2048-line encoder, ×4
    link_counts_per_rev: int = 1 << 17           # base link encoder
    linear_resolution: float = 5e-6              # r, z linear scales [m]
    voltage_noise_std: float = 0.05              # ADC noise on the logged voltages [V]
    excitation_params: Params | None = None      # where the design is evaluated (default: truth)
    controller_period: float | None = None       # sampled-data PID at this period [s]; None: continuous
    delay: int = 0                               # its output applied this many periods late (0 or 1)
    excitation: object | None = None             # a designed experiment.Experiment instead of random draws
    notes: str = ""
    extra: dict = field(default_factory=dict)


def saturated_fraction(u, umax) -> float:
    """Share of the samples at which a voltage ``u`` (n, 3) sits at its limit ``umax`` (3,)."""
    return float(np.mean(np.abs(np.asarray(u)) >= np.asarray(umax) * (1 - 1e-9)))


def _round_like_csv(x: np.ndarray) -> np.ndarray:
    """Values exactly as ``write_table`` will store them (``%.10g``)."""
    return np.array([float(f"{v:.10g}") for v in np.ravel(x)]).reshape(np.shape(x))


def _cycles(opts: RecordOptions) -> int:
    if opts.controller_period is None:
        return 0
    try:
        return controller_cycles(1.0 / opts.sample_rate, opts.controller_period)
    except ValueError as e:
        raise ValueError(f"record: --controller-period: {e}") from None


def _design_setup(p: Params, traj, t: np.ndarray, opts: RecordOptions,
                  umax: np.ndarray, u_exc=None) -> LoopSetup:
    q, _ = traj(t)
    q = _round_like_csv(q)
    return LoopSetup(ts=jnp.asarray(t), ref_q=jnp.asarray(q), ref_qd=jnp.asarray(reference_velocity(t, q)),
                     kp=jnp.asarray(opts.kp, float), ki=jnp.asarray(opts.ki, float),
                     kd=jnp.asarray(opts.kd, float), kaw=jnp.asarray(opts.kaw, float),
                     u_ff=hold_voltage(p, q[0]), umax=jnp.asarray(umax),
                     ratio=motor_to_link_ratio(p), cycles=_cycles(opts),
                     u_exc=None if u_exc is None else jnp.asarray(u_exc),
                     delay=int(opts.delay) if opts.controller_period is not None else 0)


def _truth_run(model, p: Params, setup: LoopSetup, res: dict, offsets: dict):
    """The recorded run: the adaptive solve at the truth's tolerances for a continuous PID; for
    a sampled-data PID, its exact discrete loop on quantized encoders, RK4 at four times the
    substeps identification uses."""
    p = jax.tree_util.tree_map(jnp.asarray, p)     # traced, not compiled in as constants
    if not setup.cycles:
        return _continuous_run(model, p, setup)
    quantum = (jnp.asarray([res[c] for c in MOTOR_COLS]), jnp.asarray([offsets[c] for c in MOTOR_COLS]))
    return _sampled_run(model, p, setup, quantum, 4 * substeps(model, p, setup))


# compiled once for every recording of the same shape (noise seeds, truths)
@eqx.filter_jit
def _continuous_run(model, p, setup):
    return closed_loop(model, p, setup, rtol=TRUTH_RTOL, atol=TRUTH_ATOL, max_steps=2_000_000)


@eqx.filter_jit
def _sampled_run(model, p, setup, quantum, n_sub: int):
    return closed_loop_fixed(model, p, setup, n_sub=n_sub, quantum=quantum)


def excitation_score(model, p: Params, setup: LoopSetup, groups, sigma: np.ndarray) -> dict:
    """Condition number of the noise-scaled sensitivity ∂outputs/∂log g of the groups ``groups``."""
    groups = tuple(tuple(g) for g in groups)
    J = np.asarray(_score_jac(model, groups)(jnp.zeros(len(groups)), p, setup, jnp.asarray(sigma)))
    s = np.linalg.svd(J, compute_uv=False)
    return {"cond": float(s[0] / s[-1]), "logdet": float(2 * np.sum(np.log(s)))}


@functools.lru_cache(maxsize=8)
def _score_jac(model, groups):
    def out(z, p, setup, sigma):
        y, _ = closed_loop(model, scale_groups(p, groups, z), setup, adjoint=diffrax.ForwardMode())
        return (y / sigma).ravel()

    return jax.jit(jax.jacfwd(out))


def _encoder_resolution(opts: RecordOptions) -> dict[str, float]:
    motor = 2 * np.pi / opts.motor_counts_per_rev
    return {"theta_mb": motor, "theta_mh": motor, "theta_mv": motor,
            "theta": 2 * np.pi / opts.link_counts_per_rev,
            "r": opts.linear_resolution, "z": opts.linear_resolution}


def _choose_excitation(model, p_design: Params, t, opts: RecordOptions, umax, sigma, rng, progress):
    """Among ``opts.candidates`` random Fourier trajectories, the feasible one (inside the
    joint limits, saturated less than 5 % of the time) with the best-conditioned noise-scaled
    sensitivity of the 24 base groups: ``(entry, trajectory, every entry tried)``."""
    period = opts.duration / opts.periods
    sim = jax.jit(lambda pp, s: closed_loop(model, pp, s))
    lo = np.array([p_design.theta_min, p_design.r_min, p_design.z_min])
    hi = np.array([p_design.theta_max, p_design.r_max, p_design.z_max])
    best, tried = None, []
    for c in range(max(1, opts.candidates)):
        traj = FourierTrajectory.random(rng, period, opts.n_harmonics, opts.amplitude)
        # screened and scored with the continuous PID (the sampled one at a fast rate is close)
        setup = _design_setup(p_design, traj, t, replace(opts, controller_period=None), umax)
        y, ok = sim(p_design, setup)
        y = np.asarray(y)
        link = y[:, 3:6]
        sat = saturated_fraction(y[:, 6:9], umax)
        entry = {"candidate": c, "ok": bool(ok), "saturated_fraction": sat}
        feasible = bool(ok) and np.all(link >= lo) and np.all(link <= hi) and sat < 0.05
        if feasible and opts.candidates > 0:
            entry.update(excitation_score(model, p_design, setup, BASE_GROUPS_UNKNOWN, sigma))
        tried.append(entry)
        if progress:
            progress(entry)
        if feasible and (best is None or entry.get("cond", 0.0) < best[0].get("cond", 0.0)):
            best = (entry, traj)
    if best is None:
        raise RuntimeError("record: no candidate trajectory stayed inside the workspace without "
                           f"saturating more than 5% of the time ({tried}); lower the amplitude")
    return best[0], best[1], tried


def _measure(y: np.ndarray, setup: LoopSetup, t, res: dict, offsets: dict, opts: RecordOptions,
             rng) -> dict:
    """What the sensors log: quantized encoders, voltages with ADC noise, the references."""
    cols: dict[str, np.ndarray] = {"t": t}
    for k, c in enumerate(U_COLS):
        cols[c] = y[:, 6 + k] + opts.voltage_noise_std * rng.normal(size=t.size)
    for k, c in enumerate(LINK_COLS):
        cols[c] = np.asarray(encoder_reading(y[:, 3 + k], res[c], offsets[c]))
    for k, c in enumerate(MOTOR_COLS):
        cols[c] = np.asarray(encoder_reading(y[:, k], res[c], offsets[c]))
    for k, c in enumerate(REF_COLS):
        cols[c] = np.asarray(setup.ref_q)[:, k]
    return cols


def synthesize(p_true: Params, *, seed: int = 0, opts: RecordOptions | None = None,
               model=None, progress=None) -> tuple[dict[str, np.ndarray], dict]:
    """A realistic closed-loop recording of ``p_true``: returns ``(columns, sidecar meta)``.

    PID on every joint (motor encoders, gravity feedforward on z, voltage limit) tracks a
    Fourier-series trajectory chosen among ``opts.candidates`` random ones for the smallest
    condition number of the noise-scaled sensitivity matrix of the unknown base parameters;
    encoders are quantized, the logged voltages carry ADC noise.
    """
    opts = opts or RecordOptions()
    _cycles(opts)                                # a controller period that fits, before any work
    model = model or Lagrange()
    rng = np.random.default_rng(seed)
    n = int(round(opts.duration * opts.sample_rate)) + 1
    t = _round_like_csv(np.arange(n) / opts.sample_rate)
    umax = (np.asarray(opts.voltage_limit, float) if opts.voltage_limit is not None
            else np.asarray(voltage_limits(p_true), float))
    res = _encoder_resolution(opts)
    sigma = noise_sigmas({"encoder_resolution": res, "voltage_noise_std": opts.voltage_noise_std})
    u_exc = None
    if opts.excitation is not None:
        traj = opts.excitation.reference
        entry, tried = {"designed": True}, []
        if opts.excitation.voltage is not None:
            if not _cycles(opts):
                raise ValueError("record: the experiment adds a voltage on the drives, which needs a "
                                 "sampled-data controller (--controller-period)")
            u_exc = _round_like_csv(opts.excitation.voltage(t))
    else:
        entry, traj, tried = _choose_excitation(model, opts.excitation_params or p_true, t, opts,
                                                umax, sigma, rng, progress)
    setup = _design_setup(p_true, traj, t, opts, umax, u_exc)
    # A drive's encoders have their zero somewhere within a count, so a repeat of the run
    # quantizes differently (without it every noise seed would see the same quantization
    # errors). Drawn from their own stream, and only for sampled-data controllers: a continuous
    # recording of a seed stays what it has always been.
    off_rng = np.random.default_rng([seed, 7])
    offsets = {c: float(off_rng.uniform(0.0, q)) if setup.cycles else 0.0 for c, q in res.items()}
    y, ok = _truth_run(model, p_true, setup, res, offsets)
    if not bool(ok):
        raise RuntimeError("record: the closed-loop simulation of the true parameters failed")
    if opts.excitation is not None:
        entry["saturated_fraction"] = saturated_fraction(np.asarray(y)[:, 6:9], umax)
    cols = _measure(np.asarray(y), setup, t, res, offsets, opts, rng)
    if u_exc is not None:
        cols.update({c: u_exc[:, k] for k, c in enumerate(EXC_COLS)})
    controller = {"type": "PID", "kp": list(opts.kp), "ki": list(opts.ki), "kd": list(opts.kd),
                  "kaw": list(opts.kaw),
                  "u_ff": [float(v) for v in np.asarray(setup.u_ff)],
                  "feedback": "motor encoders, converted to link units by motor_to_link_ratio",
                  "reference_velocity": "central differences of the *_ref columns"}
    if setup.cycles:
        controller.update(sample_period_s=float(opts.controller_period), delay_samples=setup.delay,
                          velocity="difference")
    else:
        controller["velocity"] = "exact"
    excitation = traj.to_json()
    if u_exc is not None:
        excitation["voltage"] = opts.excitation.voltage.to_json()
    excitation.update({"selected": entry, "candidates": tried,
                       "criterion": "condition number of the noise-scaled sensitivity of the 24 "
                                    "base parameters (smaller is better)"} if opts.excitation is None
                      else {"selected": entry, "source": "designed (robotau design)"})
    meta = {
        "format": FORMAT,
        "synthetic": True,
        "sample_rate_hz": float(opts.sample_rate),
        "controller": controller,
        "encoder_resolution": res,
        "voltage_limit": [float(v) for v in umax],
        "voltage_noise_std": float(opts.voltage_noise_std),
        "initial_condition": "equilibrium",
        "motor_to_link_ratio": np.asarray(motor_to_link_ratio(p_true)).tolist(),
        "excitation": excitation,
        "seed": int(seed),
        "notes": ("SYNTHETIC recording made by `robotau record` with the robotau_jax Lagrange "
                  "model (not a real arm). " + opts.notes).strip(),
        **opts.extra,
    }
    return cols, meta
