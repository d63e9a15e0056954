r"""The EMPS recordings: loading, the published reference numbers, measured derivatives and
the benchmark's error metrics.

Measured velocity and acceleration (only for the error metrics and IDIM-LS): ``qm`` filtered
by a 4th-order, 100 Hz Butterworth low-pass run forward and backward
(``scipy.signal.filtfilt``, default odd padding), then differentiated twice by second-order
central differences (``numpy.gradient``: one-sided at the two end samples). The relative
errors ``100·‖y − ŷ‖/‖y‖`` skip the first and last ``BORDER`` = 50 samples, where the filter
and the differences have edge effects (the benchmark's script drops the first 50).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

FILTER_ORDER = 4
FILTER_HZ = 100.0
DECIMATE = 10
BORDER = 50

# Janot, Gautier & Brunot (2019), "Data set and reference models of EMPS" (Workshop on
# Nonlinear System Identification Benchmarks): the IDIM-LS estimates (value, σ) and the
# closed-loop simulation errors [%] of those estimates.
PUBLISHED = {
    "parameters": {
        "M": (95.1089, 0.1085),
        "Fv": (203.5034, 1.1460),
        "Fc": (20.3935, 0.1012),
        "offset": (-3.1648, 0.0444),
    },
    "estimation": {"position": 0.0138, "velocity": 0.229, "acceleration": 8.60, "force": 5.85},
    "validation": {"position": 0.0080, "velocity": 0.479, "acceleration": 19.8, "force": 8.94},
    "idim_force_error": {"estimation": 4.08, "validation": 5.98},
    "cond": 25.99,
}

REQUIRED = ("t", "qm", "qg", "vir", "kp", "kv", "gtau")
SIGNALS = ("t", "qm", "qg", "vir")


# --------------------------------------------------------------------------- loading

@dataclasses.dataclass(frozen=True)
class EmpsData:
    path: str
    t: np.ndarray
    qm: np.ndarray
    qg: np.ndarray
    vir: np.ndarray
    pulses: np.ndarray
    kp: float
    kv: float
    gtau: float

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def dt(self) -> float:
        """The recording's mean sampling interval (its clock jitters by ±20 ns)."""
        return float((self.t[-1] - self.t[0]) / (self.n - 1))

    @property
    def dt_benchmark(self) -> float:
        """The period the benchmark's Simulink script uses, ``t(10) − t(9)``."""
        return float(self.t[9] - self.t[8])

    @property
    def force(self) -> np.ndarray:
        return self.gtau * self.vir


def load_emps(path, require_pulses: bool = False) -> EmpsData:
    """Read one EMPS .mat file; every failure names the file and what is wrong with it."""
    import scipy.io

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"EMPS data file not found: {path}")
    try:
        mat = scipy.io.loadmat(path)
    except Exception as e:  # scipy raises several unrelated types for a bad file
        raise ValueError(f"{path}: not a readable MATLAB .mat file ({e.__class__.__name__}: {e})") from None
    need = REQUIRED + (("pulses_N",) if require_pulses else ())
    missing = [k for k in need if k not in mat]
    if missing:
        raise ValueError(f"{path}: missing variable(s) {', '.join(missing)} "
                         f"(an EMPS file holds {', '.join(need)})")
    sig = {}
    for k in SIGNALS + (("pulses_N",) if "pulses_N" in mat else ()):
        a = np.asarray(mat[k], dtype=np.float64).ravel()
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{path}: variable {k} has non-finite samples")
        sig[k] = a
    lengths = {k: len(v) for k, v in sig.items()}
    if len(set(lengths.values())) != 1 or lengths["t"] < 200:
        raise ValueError(f"{path}: signals must be equally long (≥ 200 samples), got {lengths}")
    consts = {}
    for k in ("kp", "kv", "gtau"):
        a = np.asarray(mat[k], dtype=np.float64).ravel()
        if a.size != 1 or not np.isfinite(a[0]):
            raise ValueError(f"{path}: variable {k} must be one finite number, got shape {np.shape(mat[k])}")
        consts[k] = float(a[0])
    return EmpsData(path=str(path), t=sig["t"], qm=sig["qm"], qg=sig["qg"], vir=sig["vir"],
                    pulses=sig.get("pulses_N", np.zeros_like(sig["t"])), **consts)


def default_data_dir() -> Path:
    """The folder holding ``DATA_EMPS.mat`` and ``DATA_EMPS_PULSES.mat``:
    ``$ROBOTAU_EMPS_DIR``, else ``../shared/data/emps`` beside the repository root."""
    env = os.environ.get("ROBOTAU_EMPS_DIR")
    if env:
        return Path(env)
    # identification/emps/data.py → the repository root is parents[2]
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "emps"


# --------------------------------------------------------------------------- signals

def butter_filtfilt(x):
    import scipy.signal as ss

    b, a = ss.butter(FILTER_ORDER, FILTER_HZ / 500.0)
    return ss.filtfilt(b, a, x, axis=0)


def measured_derivatives(data: EmpsData):
    """``(q_f, q̇_f, q̈_f)``: filtered position and its central differences (see module doc)."""
    qf = butter_filtfilt(data.qm)
    dq = np.gradient(qf, data.dt)
    ddq = np.gradient(dq, data.dt)
    return qf, dq, ddq


def controller_residual(data: EmpsData) -> float:
    """RMS [V] of ``vir − (kv·(kp·(qg − qm) − v) + pulses)`` from the recorded signals.

    Checks that the file's ``vir(k)`` is the command computed from ``qm(k)`` (lag 0), which
    is the alignment :func:`robotau_jax.emps_axis.simulate` reproduces.
    """
    qm = data.qm
    qf = 0.5 * qm[1:] + 0.5 * qm[:-1]
    v = np.diff(qf) / data.dt
    nu = data.kv * (data.kp * (data.qg[2:] - qm[2:]) - v)
    r = data.vir[2:] - (np.clip(nu, -10, 10) + data.pulses[2:])
    return float(np.sqrt(np.mean(r**2)))


# --------------------------------------------------------------------------- errors

def relative_errors(data: EmpsData, sim: dict, border: int = BORDER) -> dict:
    """E: relative errors in percent of the simulation against the measurement."""
    qf, dq, ddq = measured_derivatives(data)
    sl = slice(border, data.n - border)
    out = {}
    for key, meas, s in (("position", qf, sim["q"]), ("velocity", dq, sim["v"]),
                         ("acceleration", ddq, sim["a"]), ("force", data.force, sim["force"])):
        m = meas[sl]
        e = np.asarray(s)[sl] - m
        out[key] = float(100.0 * np.linalg.norm(e) / np.linalg.norm(m))
    return out


def acceleration_like_for_like(data: EmpsData, sim: dict, border: int = BORDER) -> float:
    """Acceleration error with the simulated position put through the measurement's own
    pipeline (filtfilt + two central differences) instead of the model's raw q̈.

    The benchmark compares the raw model acceleration with a 100 Hz zero-phase filtered
    measurement, so a model that were exact would still show the filter's rounding of
    every step of force (the pulses); this variant removes that limit.
    """
    qf = butter_filtfilt(np.asarray(sim["q"]))
    a = np.gradient(np.gradient(qf, data.dt), data.dt)
    m = measured_derivatives(data)[2]
    sl = slice(border, data.n - border)
    return float(100 * np.linalg.norm(a[sl] - m[sl]) / np.linalg.norm(m[sl]))


__all__ = ["BORDER", "DECIMATE", "FILTER_HZ", "FILTER_ORDER", "PUBLISHED", "REQUIRED", "SIGNALS",
           "EmpsData", "acceleration_like_for_like", "butter_filtfilt", "controller_residual",
           "default_data_dir", "load_emps", "measured_derivatives", "relative_errors"]
