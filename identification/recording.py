r"""Recordings of the arm: the CSV + JSON-sidecar format, its validation, the closed loop
that reproduces a recording, and synthetic recordings made by our own simulator.

Format
------
``REC.csv``: a header row, then one row per sample, comma separated, SI units:

=======================  =====================================================================
``t``                    time [s], strictly increasing, regular (one sample rate)
``u_b, u_h, u_v``        armature voltages [V] (as logged: the controller output, with ADC noise)
``theta, r, z``          link positions [rad, m, m] (any of them; link-side sensors)
``theta_mb/_mh/_mv``     motor encoders, motor side [rad] (any of them)
``theta_ref/r_ref/z_ref``  link references [rad, m, m] (all three, closed-loop recordings)
=======================  =====================================================================

At least one measured position (link or motor) is required; no other column is accepted
(a misspelt name is an error listing the accepted ones).

``REC.json`` (same stem), the sidecar::

    {"format": "robotau-recording/1",
     "sample_rate_hz": 200.0,
     "controller": {"type": "PID", "kp": [..3], "ki": [..3], "kd": [..3],
                    "kaw": [..3], "u_ff": [..3]},
     "encoder_resolution": {"theta_mb": rad/count, ..., "theta": rad, "r": m, "z": m},
     "voltage_limit": [Vb, Vh, Vv],
     "voltage_noise_std": 0.05,
     "initial_condition": "equilibrium",
     "synthetic": true, "notes": "..."}

The controller is the one that ran on the arm: :class:`robotau_jax.controllers.PID` on the
motor encoders (gains in V/rad for the base, V/m for r and z), its velocity reference the
central differences (``numpy.gradient``) of the ``*_ref`` columns, interpolated linearly,
output clipped at ``voltage_limit``. ``initial_condition = "equilibrium"``: the recording
starts with the arm at rest, holding the first reference sample with zero encoder error
(the PID integrator holds the z carriage against gravity, so the belts are pre-stretched
by an amount that depends on the unknown stiffnesses).

Closed loop (DIDIM)
-------------------
:func:`closed_loop` simulates that controller in the loop with the model, driven by the
recorded references, from the equilibrium above: the simulation stays next to the arm for
the whole recording however long it is, because the same feedback that held the real arm
holds the model; the voltages are an *output* of the simulation and are compared with the
logged ones.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import robotau_jax  # noqa: F401  (float64)
from robotau_jax._io import atomic_write_text
from robotau_jax.controllers import PID, motor_to_link_ratio
from robotau_jax.models.layout import LINK, MOTOR, N_Q, drive_coordinates
from robotau_jax.params import Params
from robotau_jax.references import SampledReference
from robotau_jax.simulate import Controller, simulate

from .csvio import DataError, read_table, write_table

FORMAT = "robotau-recording/1"
U_COLS = ("u_b", "u_h", "u_v")
LINK_COLS = ("theta", "r", "z")
MOTOR_COLS = ("theta_mb", "theta_mh", "theta_mv")
REF_COLS = ("theta_ref", "r_ref", "z_ref")
MEASURED_COLS = MOTOR_COLS + LINK_COLS
ALL_COLS = ("t",) + U_COLS + LINK_COLS + MOTOR_COLS + REF_COLS
CONTROLLER_TYPES = ("PID", "PD")

SIM_RTOL = 1e-8
SIM_ATOL = 1e-10
TRUTH_RTOL = 1e-10     # the synthetic recording is integrated more accurately than it is fitted
TRUTH_ATOL = 1e-12
# Smallest recording we try to identify anything from.
MIN_DURATION_S = 0.5
MIN_SAMPLES = 50
# Regular sampling: every step within this fraction of the median step.
DT_TOLERANCE = 1e-3
# Measured voltages may exceed the limit by this much (ADC noise).
VOLTAGE_SLACK_SIGMA = 6.0


# --- the recording --------------------------------------------------------------------------
@dataclass
class Recording:
    path: Path
    columns: dict[str, np.ndarray]
    meta: dict
    sidecar: Path | None = None

    @property
    def t(self) -> np.ndarray:
        return self.columns["t"]

    @property
    def n(self) -> int:
        return int(self.t.size)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def sample_rate(self) -> float:
        return float(self.meta.get("sample_rate_hz", 1.0 / np.median(np.diff(self.t))))

    @property
    def measured(self) -> tuple[str, ...]:
        """Measured position columns present, in the canonical order."""
        return tuple(c for c in MEASURED_COLS if c in self.columns)

    @property
    def closed_loop(self) -> bool:
        return "controller" in self.meta

    def fingerprint(self) -> str:
        h = hashlib.sha256()
        h.update(Path(self.path).read_bytes())
        if self.sidecar is not None:
            h.update(Path(self.sidecar).read_bytes())
        return h.hexdigest()[:16]


def sidecar_path(csv_path: str | os.PathLike) -> Path:
    return Path(csv_path).with_suffix(".json")


def _vec3(value, what: str, where: str) -> list[float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * 3
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise DataError(f"{where}: {what} must be a number or a list of 3 numbers (b, h, v); got {value!r}")
    if not all(math.isfinite(v) for v in value):
        raise DataError(f"{where}: {what} has a non-finite value {value!r}")
    return [float(v) for v in value]


def load_recording(path: str | os.PathLike, *, require_sidecar: bool = True) -> Recording:
    """Read and check ``REC.csv`` and its sidecar ``REC.json``; every error names the file.

    Checks: columns (required, misnamed), NaN, monotonic and regular time, a sidecar that
    disagrees with the CSV (sample rate, sample count, column list, encoder resolution keys,
    voltages beyond the limit, closed loop without references), and length.
    """
    path = Path(path)
    cols = read_table(path, required=("t",) + U_COLS,
                      optional=LINK_COLS + MOTOR_COLS + REF_COLS, allow_other=False)
    t = cols["t"]
    if not any(c in cols for c in MEASURED_COLS):
        raise DataError(f"{path}: no measured position column; need at least one of "
                        f"{list(MEASURED_COLS)}")
    if t.size >= 2:
        dt = np.diff(t)
        med = float(np.median(dt))
        dev = np.abs(dt - med) / med
        bad = np.flatnonzero(dev > DT_TOLERANCE)
        if bad.size:
            k = int(bad[0])
            raise DataError(
                f"{path}: irregular time step at row {k + 3}: dt = {dt[k]:.6g} s, the median step is "
                f"{med:.6g} s ({bad.size} irregular step(s)); recordings must have one sample rate")
    present_refs = [c for c in REF_COLS if c in cols]
    if present_refs and len(present_refs) != 3:
        raise DataError(f"{path}: reference columns must come as all three {list(REF_COLS)}; "
                        f"found only {present_refs}")

    side = sidecar_path(path)
    meta: dict = {}
    if side.is_file():
        try:
            meta = json.loads(side.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{side}: sidecar is not valid JSON ({e})") from None
        if not isinstance(meta, dict):
            raise DataError(f"{side}: sidecar must be a JSON object")
        _check_sidecar(path, side, cols, meta)
    elif require_sidecar:
        raise DataError(f"{path}: sidecar {side.name} not found next to it (sample rate, controller, "
                        "encoder resolution, voltage limit); see data/README.md")
    else:
        side = None

    rec = Recording(path=path, columns=cols, meta=meta, sidecar=side)
    if rec.n < MIN_SAMPLES or rec.duration < MIN_DURATION_S:
        raise DataError(
            f"{path}: recording too short to identify anything: {rec.n} samples over "
            f"{rec.duration:.3g} s; need at least {MIN_SAMPLES} samples and {MIN_DURATION_S} s")
    return rec


def _check_sidecar(path: Path, side: Path, cols: dict, meta: dict) -> None:
    t = cols["t"]
    fmt = meta.get("format", FORMAT)
    if fmt != FORMAT:
        raise DataError(f"{side}: unknown format {fmt!r}; expected {FORMAT!r}")
    if "sample_rate_hz" not in meta:
        raise DataError(f"{side}: sidecar lacks 'sample_rate_hz'")
    fs = meta["sample_rate_hz"]
    if not isinstance(fs, (int, float)) or isinstance(fs, bool) or not fs > 0:
        raise DataError(f"{side}: 'sample_rate_hz' must be a positive number; got {fs!r}")
    if t.size >= 2:
        fs_csv = 1.0 / float(np.median(np.diff(t)))
        if abs(fs_csv - fs) > 1e-3 * fs:
            raise DataError(f"{side}: sidecar says {fs:g} Hz but the CSV {path.name} is sampled at "
                            f"{fs_csv:.6g} Hz; the sidecar disagrees with the CSV")
    if "n_samples" in meta and int(meta["n_samples"]) != t.size:
        raise DataError(f"{side}: sidecar says n_samples = {meta['n_samples']} but {path.name} has "
                        f"{t.size} rows; the sidecar disagrees with the CSV")
    if "columns" in meta and list(meta["columns"]) != list(cols):
        raise DataError(f"{side}: sidecar lists columns {list(meta['columns'])} but {path.name} has "
                        f"{list(cols)}; the sidecar disagrees with the CSV")
    res = meta.get("encoder_resolution", {})
    if not isinstance(res, dict):
        raise DataError(f"{side}: 'encoder_resolution' must be an object {{column: resolution}}")
    for k, v in res.items():
        if k not in MEASURED_COLS:
            raise DataError(f"{side}: encoder_resolution names {k!r}, not a position column; "
                            f"accepted: {list(MEASURED_COLS)}")
        if k not in cols:
            raise DataError(f"{side}: encoder_resolution names {k!r} but {path.name} has no such "
                            "column; the sidecar disagrees with the CSV")
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
            raise DataError(f"{side}: encoder_resolution[{k!r}] must be a positive number; got {v!r}")
    noise = meta.get("voltage_noise_std", 0.0)
    if not isinstance(noise, (int, float)) or isinstance(noise, bool) or noise < 0:
        raise DataError(f"{side}: 'voltage_noise_std' must be a number >= 0; got {noise!r}")
    if "voltage_limit" in meta:
        lim = _vec3(meta["voltage_limit"], "'voltage_limit'", str(side))
        slack = VOLTAGE_SLACK_SIGMA * float(noise) + 1e-6
        for c, u_max in zip(U_COLS, lim):
            k = int(np.argmax(np.abs(cols[c])))
            if abs(cols[c][k]) > u_max + slack:
                raise DataError(
                    f"{side}: voltage_limit[{c}] = {u_max:g} V but {path.name} has {c} = "
                    f"{cols[c][k]:.6g} V at row {k + 2}; the sidecar disagrees with the CSV")
    ctrl = meta.get("controller")
    if ctrl is not None:
        if not isinstance(ctrl, dict) or ctrl.get("type") not in CONTROLLER_TYPES:
            raise DataError(f"{side}: 'controller' must be an object with type one of "
                            f"{list(CONTROLLER_TYPES)}; got {ctrl!r}")
        for key in ("kp", "kd"):
            if key not in ctrl:
                raise DataError(f"{side}: controller lacks gain {key!r}")
            _vec3(ctrl[key], f"controller {key}", str(side))
        for key in ("ki", "kaw", "u_ff"):
            if key in ctrl:
                _vec3(ctrl[key], f"controller {key}", str(side))
        if ctrl["type"] == "PD" and any(v != 0 for v in _vec3(ctrl.get("ki", 0.0), "ki", str(side))):
            raise DataError(f"{side}: controller type PD with non-zero ki")
        missing = [c for c in REF_COLS if c not in cols]
        if missing:
            raise DataError(f"{side}: sidecar describes a closed-loop {ctrl['type']} controller but "
                            f"{path.name} lacks the reference column(s) {missing}; the sidecar "
                            "disagrees with the CSV")
    ic = meta.get("initial_condition", "equilibrium")
    if ic != "equilibrium":
        raise DataError(f"{side}: initial_condition {ic!r} is not supported (only 'equilibrium')")


def save_recording(path: str | os.PathLike, columns: dict[str, np.ndarray], meta: dict, *,
                   protect=()) -> tuple[Path, Path]:
    """Write ``REC.csv`` and ``REC.json`` atomically (CSV first); refuse to overwrite ``protect``."""
    path = Path(path)
    side = sidecar_path(path)
    for q in protect:
        if Path(q).exists() and side.resolve() == Path(q).resolve():
            raise DataError(f"{side}: refusing to overwrite an input file")
    order = [c for c in ALL_COLS if c in columns]
    meta = dict(meta, columns=order, n_samples=int(np.asarray(columns["t"]).size), format=FORMAT)
    write_table(path, {c: columns[c] for c in order}, protect=protect)
    atomic_write_text(side, json.dumps(meta, indent=2) + "\n")
    return path, side


# --- the loop that ran ------------------------------------------------------------------------
class LoopSetup(eqx.Module):
    """Everything the closed-loop replay needs, as arrays (a pytree, so it can be vmapped)."""

    ts: jax.Array
    ref_q: jax.Array      # (n, 3)
    ref_qd: jax.Array     # (n, 3)
    kp: jax.Array
    ki: jax.Array
    kd: jax.Array
    kaw: jax.Array
    u_ff: jax.Array
    umax: jax.Array


def reference_velocity(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """What the controller uses as q̇_ref: central differences of the sampled reference."""
    return np.gradient(q, t, axis=0)


def loop_setup(rec: Recording, p: Params) -> LoopSetup:
    if not rec.closed_loop:
        raise DataError(f"{rec.path}: identification needs the controller that ran (sidecar "
                        "'controller' with gains) and the reference columns; open-loop replay of "
                        "recorded voltages drifts (free integrators, gravity on z)")
    c = rec.meta["controller"]
    side = str(rec.sidecar)
    t = rec.t
    q = np.column_stack([rec.columns[k] for k in REF_COLS])
    lim = rec.meta.get("voltage_limit")
    umax = (np.asarray(_vec3(lim, "voltage_limit", side)) if lim is not None
            else np.asarray([p.Umaxb, p.Umaxh, p.Umaxv], float))
    return LoopSetup(
        ts=jnp.asarray(t), ref_q=jnp.asarray(q), ref_qd=jnp.asarray(reference_velocity(t, q)),
        kp=jnp.asarray(_vec3(c["kp"], "kp", side)), ki=jnp.asarray(_vec3(c.get("ki", 0.0), "ki", side)),
        kd=jnp.asarray(_vec3(c["kd"], "kd", side)),
        kaw=jnp.asarray(_vec3(c.get("kaw", 20.0), "kaw", side)),
        u_ff=jnp.asarray(_vec3(c.get("u_ff", 0.0), "u_ff", side)), umax=jnp.asarray(umax))


class _WithInitialState(Controller):
    """A controller whose own state starts at ``x0`` (e.g. a PID integrator already holding)."""

    inner: Controller
    x0: jax.Array

    def init_state(self):
        return self.x0

    def __call__(self, t, y, x):
        return self.inner(t, y, x)


def holding_voltage(p: Params) -> jax.Array:
    """Voltages that hold the arm at rest: only z carries a load, m2·g through rp3v and iv."""
    tau_v = p.m2 * p.g * p.rp3v / p.iv
    return jnp.stack([0.0 * tau_v, 0.0 * tau_v, tau_v * p.Rav / p.Ktv])


def equilibrium_state(p: Params, q_enc: jax.Array) -> jax.Array:
    """Plant state at rest with the motor encoders reading link positions ``q_enc``.

    Lagrange model: only the z drive is loaded (m2·g). Its belts stretch by
    e2 = rp3v·θ2v − z = m2·g/KT2v and e1 = θ2v − θ1v/iv = −m2·g·rp3v/KT1v, so the carriage
    hangs below what the encoder reports by m2·g·(1/KT2v + rp3v²/KT1v).
    """
    q = drive_coordinates(p, q_enc)                   # unstretched, motor at N·q_enc
    th1v = q[MOTOR[2]]
    w = p.m2 * p.g
    th2v = th1v / p.iv - w * p.rp3v / p.KT1v
    z = p.rp3v * th2v - w / p.KT2v
    q = q.at[MOTOR[2] + 1].set(th2v).at[LINK[2]].set(z)
    return jnp.concatenate([q, jnp.zeros(N_Q)])


def closed_loop(model, p: Params, setup: LoopSetup, *, adjoint=None, rtol: float = SIM_RTOL,
                atol: float = SIM_ATOL, max_steps: int = 200_000):
    """Simulate the recorded controller in the loop: returns ``(outputs (n, 9), ok)``.

    Outputs, in the order of :data:`OUTPUTS`: motor encoders (motor side), link positions,
    controller voltages.

    Tolerances: Tsit5 at rtol = 1e-8 (not the simulator's 1e-6 default). Measured on the
    shipped recording: at 1e-6 the steps sit on Tsit5's stability limit of the belt modes and
    the forward-mode sensitivities (solved on the primal's steps) blow up, 10⁶× off finite
    differences; at 1e-8 the steps are accuracy-limited and the sensitivities agree. (That
    blow-up is what ``robotau_jax.stability``'s step cap, simulate's default since, removes at
    any tolerance; the identification floors were measured at 1e-8 and it stays.)
    """
    ref = SampledReference(setup.ts, setup.ref_q, setup.ref_qd, jnp.zeros_like(setup.ref_q))
    pid = PID(p, ref, setup.kp, setup.ki, setup.kd, umax=setup.umax, kaw=setup.kaw, u_ff=setup.u_ff)
    y0 = equilibrium_state(p, setup.ref_q[0])
    ctrl = _WithInitialState(pid, holding_voltage(p) - setup.u_ff)
    tr = simulate(model, p, y0, setup.ts, controller=ctrl, adjoint=adjoint, rtol=rtol, atol=atol,
                  max_steps=max_steps, throw=False)
    out = jnp.concatenate([tr.ys[:, jnp.array(MOTOR)], tr.ys[:, jnp.array(LINK)], tr.us], axis=1)
    return out, tr.ok


OUTPUTS = MOTOR_COLS + LINK_COLS + U_COLS


# --- exciting trajectories (Swevers et al.: finite Fourier series) ------------------------------
WORKSPACE_CENTRE = (math.pi / 2, 0.49, 0.52)
DEFAULT_AMPLITUDE = (0.12, 0.05, 0.05)     # peak excursion from the centre [rad, m, m]


@dataclass
class FourierTrajectory:
    r"""q_j(t) = c_j + Σ_k a_jk/(kω)·sin(kωt) − b_jk/(kω)·cos(kωt) + o_j, ω = 2π/period.

    Coefficients satisfy Σ_k a_jk = 0 and Σ_k k·b_jk = 0: zero velocity and acceleration at
    t = 0 (and at every period), so the arm starts from rest; ``o_j`` centres the excursion.
    """

    a: np.ndarray          # (3, K)
    b: np.ndarray          # (3, K)
    period: float
    centre: np.ndarray     # (3,)

    def __call__(self, t: np.ndarray):
        t = np.asarray(t, float)[:, None]
        k = np.arange(1, self.a.shape[1] + 1)[None, :]
        w = 2 * np.pi / self.period
        q = np.zeros((t.shape[0], 3))
        qd = np.zeros_like(q)
        for j in range(3):
            s, c = np.sin(k * w * t), np.cos(k * w * t)
            q[:, j] = (self.a[j] / (k * w) * s - self.b[j] / (k * w) * c).sum(1)
            qd[:, j] = (self.a[j] * c + self.b[j] * s).sum(1)
        return q + self.centre, qd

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
        return {"type": "fourier", "period_s": self.period, "a": self.a.tolist(),
                "b": self.b.tolist(), "centre": self.centre.tolist()}


# --- synthesis ------------------------------------------------------------------------------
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
    notes: str = ""
    extra: dict = field(default_factory=dict)


def _round_like_csv(x: np.ndarray) -> np.ndarray:
    """Values exactly as ``write_table`` will store them (``%.10g``)."""
    return np.array([float(f"{v:.10g}") for v in np.ravel(x)]).reshape(np.shape(x))


def _design_setup(p: Params, traj: FourierTrajectory, t: np.ndarray, opts: RecordOptions,
                  umax: np.ndarray) -> LoopSetup:
    q, _ = traj(t)
    q = _round_like_csv(q)
    return LoopSetup(ts=jnp.asarray(t), ref_q=jnp.asarray(q), ref_qd=jnp.asarray(reference_velocity(t, q)),
                     kp=jnp.asarray(opts.kp, float), ki=jnp.asarray(opts.ki, float),
                     kd=jnp.asarray(opts.kd, float), kaw=jnp.asarray(opts.kaw, float),
                     u_ff=jnp.asarray(np.asarray(holding_voltage(p))), umax=jnp.asarray(umax))


def excitation_score(model, p: Params, setup: LoopSetup, groups, sigma: np.ndarray) -> dict:
    """Condition number of the noise-scaled sensitivity ∂outputs/∂log g of the groups ``groups``."""
    groups = tuple(tuple(g) for g in groups)
    J = np.asarray(_score_jac(model, groups)(jnp.zeros(len(groups)), p, setup, jnp.asarray(sigma)))
    s = np.linalg.svd(J, compute_uv=False)
    return {"cond": float(s[0] / s[-1]), "logdet": float(2 * np.sum(np.log(s)))}


@functools.lru_cache(maxsize=8)
def _score_jac(model, groups):
    def out(z, p, setup, sigma):
        pp = p.replace(**{n: getattr(p, n) * jnp.exp(z[k]) for k, g in enumerate(groups) for n in g})
        y, _ = closed_loop(model, pp, setup, adjoint=diffrax.ForwardMode())
        return (y / sigma).ravel()

    return jax.jit(jax.jacfwd(out))


def noise_sigmas(meta: dict, cols=OUTPUTS) -> np.ndarray:
    """Per-output measurement standard deviation implied by the sidecar (quantization q/√12)."""
    res = meta.get("encoder_resolution", {})
    out = []
    for c in cols:
        if c in U_COLS:
            out.append(max(float(meta.get("voltage_noise_std", 0.0)), 1e-3))
        else:
            out.append(float(res.get(c, 1e-5 if c in ("r", "z") else 1e-4)) / math.sqrt(12.0))
    return np.asarray(out)


def synthesize(p_true: Params, *, seed: int = 0, opts: RecordOptions | None = None,
               model=None, progress=None) -> tuple[dict[str, np.ndarray], dict]:
    """A realistic closed-loop recording of ``p_true``: returns ``(columns, sidecar meta)``.

    PID on every joint (motor encoders, gravity feedforward on z, voltage limit) tracks a
    Fourier-series trajectory chosen among ``opts.candidates`` random ones for the smallest
    condition number of the noise-scaled sensitivity matrix of the unknown base parameters;
    encoders are quantized, the logged voltages carry ADC noise.
    """
    from robotau_jax.models import Lagrange

    opts = opts or RecordOptions()
    model = model or Lagrange()
    rng = np.random.default_rng(seed)
    n = int(round(opts.duration * opts.sample_rate)) + 1
    t = _round_like_csv(np.arange(n) / opts.sample_rate)
    umax = (np.asarray(opts.voltage_limit, float) if opts.voltage_limit is not None
            else np.asarray([p_true.Umaxb, p_true.Umaxh, p_true.Umaxv], float))
    ratio = np.asarray(motor_to_link_ratio(p_true))
    res = {"theta_mb": 2 * np.pi / opts.motor_counts_per_rev,
           "theta_mh": 2 * np.pi / opts.motor_counts_per_rev,
           "theta_mv": 2 * np.pi / opts.motor_counts_per_rev,
           "theta": 2 * np.pi / opts.link_counts_per_rev,
           "r": opts.linear_resolution, "z": opts.linear_resolution}
    meta_noise = {"encoder_resolution": res, "voltage_noise_std": opts.voltage_noise_std}
    sigma = noise_sigmas(meta_noise)
    p_design = opts.excitation_params or p_true
    from .identify import BASE_GROUPS_UNKNOWN  # the base parameters to be identified
    design_groups = list(BASE_GROUPS_UNKNOWN)
    period = opts.duration / opts.periods
    sim = jax.jit(lambda pp, s: closed_loop(model, pp, s))
    best = None
    tried = []
    lo = np.array([p_true.theta_min, p_true.r_min, p_true.z_min])
    hi = np.array([p_true.theta_max, p_true.r_max, p_true.z_max])
    for c in range(max(1, opts.candidates)):
        traj = FourierTrajectory.random(rng, period, opts.n_harmonics, opts.amplitude)
        setup = _design_setup(p_design, traj, t, opts, umax)
        y, ok = sim(p_design, setup)
        y = np.asarray(y)
        link = y[:, 3:6]
        sat = float(np.mean(np.abs(y[:, 6:9]) >= umax * (1 - 1e-9)))
        entry = {"candidate": c, "ok": bool(ok), "saturated_fraction": sat}
        feasible = bool(ok) and np.all(link >= lo) and np.all(link <= hi) and sat < 0.05
        if feasible and opts.candidates > 0:
            entry.update(excitation_score(model, p_design, setup, design_groups, sigma))
        tried.append(entry)
        if progress:
            progress(entry)
        if feasible and (best is None or entry.get("cond", 0.0) < best[0].get("cond", 0.0)):
            best = (entry, traj)
    if best is None:
        raise RuntimeError("record: no candidate trajectory stayed inside the workspace without "
                           f"saturating more than 5% of the time ({tried}); lower the amplitude")
    entry, traj = best
    setup = _design_setup(p_true, traj, t, opts, umax)
    y, ok = jax.jit(lambda pp, s: closed_loop(model, pp, s, rtol=TRUTH_RTOL, atol=TRUTH_ATOL,
                                              max_steps=2_000_000))(p_true, setup)
    if not bool(ok):
        raise RuntimeError("record: the closed-loop simulation of the true parameters failed")
    y = np.asarray(y)
    cols: dict[str, np.ndarray] = {"t": t}
    for k, c in enumerate(U_COLS):
        cols[c] = y[:, 6 + k] + opts.voltage_noise_std * rng.normal(size=n)
    for k, c in enumerate(LINK_COLS):
        cols[c] = np.round(y[:, 3 + k] / res[c]) * res[c]
    for k, c in enumerate(MOTOR_COLS):
        cols[c] = np.round(y[:, k] / res[c]) * res[c]
    for k, c in enumerate(REF_COLS):
        cols[c] = np.asarray(setup.ref_q)[:, k]
    meta = {
        "format": FORMAT,
        "synthetic": True,
        "sample_rate_hz": float(opts.sample_rate),
        "controller": {"type": "PID", "kp": list(opts.kp), "ki": list(opts.ki), "kd": list(opts.kd),
                       "kaw": list(opts.kaw),
                       "u_ff": [float(v) for v in np.asarray(setup.u_ff)],
                       "feedback": "motor encoders, converted to link units by the nominal ratio",
                       "reference_velocity": "central differences of the *_ref columns"},
        "encoder_resolution": res,
        "voltage_limit": [float(v) for v in umax],
        "voltage_noise_std": float(opts.voltage_noise_std),
        "initial_condition": "equilibrium",
        "motor_to_link_ratio": ratio.tolist(),
        "excitation": {**traj.to_json(), "selected": entry, "candidates": tried,
                       "criterion": "condition number of the noise-scaled sensitivity of the 24 "
                                    "base parameters (smaller is better)"},
        "seed": int(seed),
        "notes": ("SYNTHETIC recording made by `robotau record` with the robotau_jax Lagrange "
                  "model (not a real arm). " + opts.notes).strip(),
        **opts.extra,
    }
    return cols, meta
