r"""Recordings of the arm: the CSV + JSON-sidecar format and its validation.

Format
------
``REC.csv``: a header row, then one row per sample, comma separated, SI units:

=======================  =====================================================================
``t``                    time [s], strictly increasing, regular (one sample rate)
``u_b, u_h, u_v``        armature voltages [V] (as logged: the controller output, with ADC noise)
``theta, r, z``          link positions [rad, m, m] (any of them; link-side sensors)
``theta_mb/_mh/_mv``     motor encoders, motor side [rad] (any of them)
``theta_ref/r_ref/z_ref``  link references [rad, m, m] (all three, closed-loop recordings)
``u_exc_b/_h/_v``        voltage added to the controller's output before the limit [V] (all
                         three or none; sampled-data controllers)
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
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import DataError, check_outputs, read_json, read_table, write_json, write_table

FORMAT = "robotau-recording/1"
U_COLS = ("u_b", "u_h", "u_v")
LINK_COLS = ("theta", "r", "z")
MOTOR_COLS = ("theta_mb", "theta_mh", "theta_mv")
REF_COLS = ("theta_ref", "r_ref", "z_ref")
EXC_COLS = ("u_exc_b", "u_exc_h", "u_exc_v")   # voltage the drive adds to its controller's output
MEASURED_COLS = MOTOR_COLS + LINK_COLS
ALL_COLS = ("t",) + U_COLS + LINK_COLS + MOTOR_COLS + REF_COLS + EXC_COLS
CONTROLLER_TYPES = ("PID", "PD")

OUTPUTS = MOTOR_COLS + LINK_COLS + U_COLS   # the signals a closed-loop replay predicts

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


def refuse_copies(recs) -> None:
    """Refuse a recording given twice among ``recs``: by its path (symlinks and ``..`` resolved)
    or as a byte-identical copy of its data under another name. Fitted together, a copy counts
    the same noise twice and shrinks every σ by √2; the sidecar does not matter, the samples do."""
    data = [hashlib.sha256(Path(r.path).read_bytes()).digest() for r in recs]
    for k, rec in enumerate(recs):
        if any(Path(rec.path).resolve() == Path(o.path).resolve() for o in recs[:k]):
            raise DataError(f"{rec.path}: given twice; a recording counts once")
        same = [o for o, d in zip(recs[:k], data) if d == data[k]]
        if same:
            raise DataError(f"{rec.path}: the same data as {same[0].path} (a copy); a recording counts once")


def sidecar_path(csv_path: str | os.PathLike) -> Path:
    return Path(csv_path).with_suffix(".json")


def vec3(value, what: str, where: str) -> list[float]:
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
                      optional=LINK_COLS + MOTOR_COLS + REF_COLS + EXC_COLS, allow_other=False)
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
    present_exc = [c for c in EXC_COLS if c in cols]
    if present_exc and len(present_exc) != 3:
        raise DataError(f"{path}: injected-voltage columns must come as all three {list(EXC_COLS)}; "
                        f"found only {present_exc}")
    present_refs = [c for c in REF_COLS if c in cols]
    if present_refs and len(present_refs) != 3:
        raise DataError(f"{path}: reference columns must come as all three {list(REF_COLS)}; "
                        f"found only {present_refs}")

    side = sidecar_path(path)
    meta: dict = {}
    if side.exists():
        meta = read_json(side, "sidecar")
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


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_sidecar(path: Path, side: Path, cols: dict, meta: dict) -> None:
    t = cols["t"]
    fmt = meta.get("format", FORMAT)
    if fmt != FORMAT:
        raise DataError(f"{side}: unknown format {fmt!r}; expected {FORMAT!r}")
    if "sample_rate_hz" not in meta:
        raise DataError(f"{side}: sidecar lacks 'sample_rate_hz'")
    fs = meta["sample_rate_hz"]
    if not _is_number(fs) or not fs > 0:
        raise DataError(f"{side}: 'sample_rate_hz' must be a positive number; got {fs!r}")
    if t.size >= 2:
        fs_csv = 1.0 / float(np.median(np.diff(t)))
        if abs(fs_csv - fs) > 1e-3 * fs:
            raise DataError(f"{side}: sidecar says {fs:g} Hz but the CSV {path.name} is sampled at "
                            f"{fs_csv:.6g} Hz; the sidecar disagrees with the CSV")
    if "n_samples" in meta and (not isinstance(meta["n_samples"], int) or isinstance(meta["n_samples"], bool)):
        raise DataError(f"{side}: 'n_samples' must be an integer; got {meta['n_samples']!r}")
    if "columns" in meta and (not isinstance(meta["columns"], list)
                              or not all(isinstance(c, str) for c in meta["columns"])):
        raise DataError(f"{side}: 'columns' must be a list of column names; got {meta['columns']!r}")
    if "n_samples" in meta and meta["n_samples"] != t.size:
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
        if not _is_number(v) or not v > 0:
            raise DataError(f"{side}: encoder_resolution[{k!r}] must be a positive number; got {v!r}")
    noise = meta.get("voltage_noise_std", 0.0)
    if not _is_number(noise) or noise < 0:
        raise DataError(f"{side}: 'voltage_noise_std' must be a number >= 0; got {noise!r}")
    if "voltage_limit" in meta:
        lim = vec3(meta["voltage_limit"], "'voltage_limit'", str(side))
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
            vec3(ctrl[key], f"controller {key}", str(side))
        for key in ("ki", "kaw", "u_ff"):
            if key in ctrl:
                vec3(ctrl[key], f"controller {key}", str(side))
        _check_timing(side, ctrl, t)
        if any(c in cols for c in EXC_COLS) and ctrl.get("sample_period_s") is None:
            raise DataError(f"{side}: {path.name} has injected-voltage columns {list(EXC_COLS)}, "
                            "which a sampled-data controller adds to its output; the sidecar's "
                            "controller has no sample_period_s")
        if ctrl["type"] == "PD" and any(v != 0 for v in vec3(ctrl.get("ki", 0.0), "ki", str(side))):
            raise DataError(f"{side}: controller type PD with non-zero ki")
        missing = [c for c in REF_COLS if c not in cols]
        if missing:
            raise DataError(f"{side}: sidecar describes a closed-loop {ctrl['type']} controller but "
                            f"{path.name} lacks the reference column(s) {missing}; the sidecar "
                            "disagrees with the CSV")
    if "motor_to_link_ratio" in meta:
        ratio = vec3(meta["motor_to_link_ratio"], "'motor_to_link_ratio'", str(side))
        if not all(v > 0 for v in ratio):
            raise DataError(f"{side}: 'motor_to_link_ratio' must be positive; got {ratio!r}")
    ic = meta.get("initial_condition", "equilibrium")
    if ic != "equilibrium":
        raise DataError(f"{side}: initial_condition {ic!r} is not supported (only 'equilibrium')")


VELOCITY_ESTIMATES = {"continuous": ("exact",), "sampled": ("difference",)}


def controller_cycles(h: float, period: float) -> int:
    """Controller cycles per logged sample of period ``h``: ``period`` must divide it."""
    n = int(round(h / period))
    if n < 1 or abs(n * period - h) > 1e-6 * h:
        raise ValueError(f"the controller period {period:g} s must divide the sample period {h:g} s "
                         "(1, 2, 3, ... controller cycles per logged sample)")
    return n


def _check_timing(side: Path, ctrl: dict, t: np.ndarray) -> None:
    """The controller's timing keys: ``sample_period_s`` (absent: continuous), ``delay_samples``
    (0 or 1 controller periods) and ``velocity`` (how the derivative's speed is obtained)."""
    Tc = ctrl.get("sample_period_s")
    kind = "continuous" if Tc is None else "sampled"
    if Tc is not None:
        if not _is_number(Tc) or not Tc > 0:
            raise DataError(f"{side}: controller sample_period_s must be a positive number; got {Tc!r}")
        if t.size >= 2:
            try:
                controller_cycles(float(np.median(np.diff(t))), Tc)
            except ValueError as e:
                raise DataError(f"{side}: controller sample_period_s: {e}") from None
    d = ctrl.get("delay_samples", 0)
    if d not in (0, 1) or isinstance(d, bool) or (d and Tc is None):
        raise DataError(f"{side}: controller delay_samples must be 0 or 1 (controller periods, "
                        f"sampled-data controllers only); got {d!r}")
    v = ctrl.get("velocity", VELOCITY_ESTIMATES[kind][0])
    if v not in VELOCITY_ESTIMATES[kind]:
        raise DataError(f"{side}: controller velocity {v!r} is not supported for a {kind} controller; "
                        f"accepted: {list(VELOCITY_ESTIMATES[kind])}")


def save_recording(path: str | os.PathLike, columns: dict[str, np.ndarray], meta: dict, *,
                   protect=()) -> tuple[Path, Path]:
    """Write ``REC.csv`` and ``REC.json`` atomically (CSV first); refuse to overwrite ``protect``."""
    path = Path(path)
    side = sidecar_path(path)
    check_outputs([path, side], protect)
    order = [c for c in ALL_COLS if c in columns]
    meta = dict(meta, columns=order, n_samples=int(np.asarray(columns["t"]).size), format=FORMAT)
    write_table(path, {c: columns[c] for c in order}, protect=protect)
    write_json(side, meta)
    return path, side


def noise_sigmas(meta: dict, cols=OUTPUTS, *, measured_feedback: bool = False) -> np.ndarray:
    r"""Per-output measurement standard deviation implied by the sidecar: quantization q/√12 for
    the encoders, ``voltage_noise_std`` for the voltages.

    A sampled-data controller (``controller.sample_period_s`` = T) computes its voltage from
    quantized encoders, with the speed by backward difference, so the logged voltage also
    carries the quantization error e ~ U(±q/2) of every reading through the gains:
    ``σ_u² = σ_ADC² + (kp² + 2·kd²/T²)·q²/12``, q the motor encoder's resolution in link units
    (``encoder_resolution`` / ``motor_to_link_ratio``). The replay sees the exact encoder
    angle (rounding has no useful derivative), so this is the noise it cannot explain.
    ``measured_feedback``: the replay's controller reads the recorded encoders
    (:func:`identification.replay.loop_setup`), computes the voltage the drive computed, and the
    logged voltage differs from it by the ADC's noise alone.
    """
    res = meta.get("encoder_resolution", {})
    ctrl = meta.get("controller") or {}
    jitter = np.zeros(3)
    T = ctrl.get("sample_period_s")
    ratio = meta.get("motor_to_link_ratio")
    if T is not None and ratio is not None and not measured_feedback:
        kp = np.asarray(vec3(ctrl.get("kp", 0.0), "kp", "sidecar"))
        kd = np.asarray(vec3(ctrl.get("kd", 0.0), "kd", "sidecar"))
        q = np.array([float(res.get(c, 0.0)) for c in MOTOR_COLS]) / np.asarray(vec3(ratio, "ratio", "sidecar"))
        jitter = (kp ** 2 + 2.0 * kd ** 2 / float(T) ** 2) * q ** 2 / 12.0
    out = []
    for c in cols:
        if c in U_COLS:
            adc = max(float(meta.get("voltage_noise_std", 0.0)), 1e-3)
            out.append(math.sqrt(adc ** 2 + float(jitter[U_COLS.index(c)])))
        else:
            out.append(float(res.get(c, 1e-5 if c in ("r", "z") else 1e-4)) / math.sqrt(12.0))
    return np.asarray(out)
