r"""Identification experiments: what ``robotau design`` writes and ``robotau record
--excitation`` replays (the reference's Fourier series and the drives' multisine voltage, the
``EXC.csv`` + ``EXC.json`` format), and the Cramér–Rao bound an experiment's Fisher matrix
gives. The design itself is :mod:`identification.optimal_design`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .io import DataError, check_outputs, read_json, read_table, write_json, write_table
from .recording import EXC_COLS, REF_COLS, vec3
from .synthesis import FourierTrajectory

EXPERIMENT_FORMAT = "robotau-experiment/1"
TARGET_REL_STD = 0.02
N_LINES = 60               # multisine lines per joint, log-spaced up to 0.4 × the sample rate


def multisine(freqs, phases, amplitudes, t):
    """``u_j(t) = Σ_f A_jf·cos(2πf·t + φ_jf)`` (traceable): ``(n, 3)``."""
    arg = 2 * jnp.pi * t[:, None, None] * freqs[None, None, :] + phases[None]
    return jnp.sum(amplitudes[None] * jnp.cos(arg), axis=2)


@dataclass
class Multisine:
    r"""The voltage a drive adds to its controller's output: ``u_j(t) = Σ_f A_jf·cos(2πf·t + φ_jf)``,
    on the experiment period's frequency grid (so it repeats with the reference), Schroeder
    phases (a low crest factor for a given spectrum)."""

    freqs: np.ndarray          # (F,) [Hz]
    phases: np.ndarray         # (3, F) [rad]
    amplitudes: np.ndarray     # (3, F) [V]

    def __call__(self, t) -> np.ndarray:
        return np.asarray(multisine(jnp.asarray(self.freqs), jnp.asarray(self.phases),
                                    jnp.asarray(self.amplitudes), jnp.asarray(t, float)))

    @staticmethod
    def lines(period: float, sample_rate: float, n: int = N_LINES) -> np.ndarray:
        f = np.geomspace(max(2.0 / period, 1.0), 0.4 * sample_rate, n)
        return np.unique(np.maximum(np.round(f * period), 1.0)) / period

    @staticmethod
    def schroeder(freqs: np.ndarray) -> np.ndarray:
        F = freqs.size
        k = np.arange(1, F + 1)
        return np.stack([-np.pi * k * (k - 1) / F + j * 2 * np.pi / 3 for j in range(3)])

    def to_json(self) -> dict:
        return {"type": "multisine", "freqs_hz": self.freqs.tolist(), "phases": self.phases.tolist(),
                "amplitudes_v": self.amplitudes.tolist()}


@dataclass
class Experiment:
    """A designed experiment: the reference, and the voltage added on each drive (or none)."""

    reference: FourierTrajectory
    voltage: Multisine | None = None


def crb(F: np.ndarray) -> np.ndarray:
    """Relative standard deviations √(F⁻¹)ᵢᵢ (inf where F is singular in that direction)."""
    F = np.asarray(F, float)
    w, V = np.linalg.eigh(F)
    keep = w > np.finfo(float).eps * max(w.max(), 1e-300) * F.shape[0]
    inv = (V[:, keep] / w[keep]) @ V[:, keep].T
    var = np.diag(inv).copy()
    # a direction with no information leaves every group that loads on it undetermined
    dead = np.any(np.abs(V[:, ~keep]) > 1e-6, axis=1) if np.any(~keep) else np.zeros(len(var), bool)
    var[dead] = np.inf
    return np.sqrt(np.maximum(var, 0.0))


def save_experiment(path: str | Path, res: dict, *, protect=()) -> tuple[Path, Path]:
    """``EXC.csv`` (t and the three references a controller replays, at the sample rate) and
    its sidecar ``EXC.json`` (the series, the controller timing, the predicted σ per group: the
    Cramér–Rao bound before and after the design, and the simulated repeats' where the design has
    them; designed with recordings already made, ``given``, the bound of all of them together)."""
    path = Path(path)
    side = path.with_suffix(".json")
    check_outputs([path, side], protect)
    o = res["options"]
    t = res["t"]
    q, _ = res["trajectory"](t)
    cols = {"t": t, **{c: q[:, k] for k, c in enumerate(REF_COLS)}}
    volt = res["experiment"].voltage
    if volt is not None:
        u = volt(t)
        cols.update({c: u[:, k] for k, c in enumerate(EXC_COLS)})
    write_table(path, cols, protect=protect)
    rep = res.get("after_repeats")
    tog = res.get("after_together")
    groups = {n: {"rel_std_pct_before": _pct(b), "rel_std_pct_after": _pct(a),
                  "rel_std_pct_repeats": None if rep is None else _pct(rep[i]),
                  "identifiable": bool(a <= TARGET_REL_STD),
                  "rel_std_pct_together": None if tog is None else _pct(tog[i])}
              for i, (n, b, a) in enumerate(zip(res["names"], res["before"], res["after"]))}
    meta = {"format": EXPERIMENT_FORMAT, "duration_s": float(o.duration),
            "sample_rate_hz": float(o.sample_rate),
            "controller_period_s": o.controller_period, "periods": int(o.periods),
            "motor_counts_per_rev": int(o.record.motor_counts_per_rev),
            "highpass_hz": o.highpass_hz,
            "integration": res.get("integration"),
            "reference": res["trajectory"].to_json(),
            "voltage": None if volt is None else volt.to_json(),
            "criterion": _criterion(o.target, o.criterion),
            "limits": {"joint_margin_fraction": o.margin, "max_speed": list(o.max_speed),
                       "voltage_fraction": o.voltage_fraction},
            "feasibility": res["feasibility"],
            "predicted": groups,
            "identifiable_after": int(sum(g["identifiable"] for g in groups.values())),
            "identifiable_repeats": None if rep is None else int(np.sum(np.asarray(rep) <= TARGET_REL_STD)),
            "identifiable_before": int(sum(b <= TARGET_REL_STD for b in res["before"])),
            # the recordings already made that the design adds to, and the bound of all together
            "given": res.get("given_recordings"),
            "identifiable_together": None if tog is None else int(np.sum(np.asarray(tog) <= TARGET_REL_STD)),
            "wall_time_s": float(res["wall_s"]),
            "resumed_from_iteration": res.get("resumed_from_iteration")}
    write_json(side, meta)
    return path, side


def _criterion(target: str | None, criterion: str = "D") -> str:
    if target is not None:
        return (f"best for {target} alone: minimise log [(F + I)^-1]_tt, t = {target}, F the Fisher "
                "information of the noise-scaled outputs in the log groups, the other groups unknown too")
    d = (f"D-optimal, regularised at {100 * TARGET_REL_STD:g} % relative std: "
         "maximise sum_i log(lambda_i(F) + 1/s^2), F the Fisher information of the "
         "noise-scaled outputs in the log groups (a direction within s counts as "
         "log lambda_i, one far short of it hardly at all)")
    if criterion == "D":
        return d
    from .optimal_design import COUNT_WIDTH

    return (f"the most groups within {100 * TARGET_REL_STD:g} % relative std: maximise "
            f"sum_i logistic((log s - log s_i)/{COUNT_WIDTH:g}) + mean_i log(lambda_i(F) + 1/s^2), "
            "s_i^2 = [(F + I)^-1]_ii, F the Fisher information of the noise-scaled outputs in the "
            "log groups (a soft count of the groups within s, the regularised D-criterion as the "
            "tie-break; of the feasible iterates, the one with the most groups within s)")


def _pct(x) -> float | None:
    return float(100 * x) if math.isfinite(x) else None


def load_experiment(path: str | Path) -> tuple[Experiment, dict]:
    """The designed reference of ``EXC.csv``'s sidecar, as a trajectory ``record`` evaluates at
    any rate, and the sidecar.

    The series in the sidecar is what ``record`` replays; ``EXC.csv`` is what a real controller
    replays. The two must describe the same experiment: the CSV is read (columns, numbers,
    time) and compared with the series at its own time stamps (:func:`_check_agrees`), so that
    an edited CSV is not silently replaced by the sidecar's series."""
    path = Path(path)
    side = path.with_suffix(".json")
    if not path.is_file():
        raise DataError(f"{path}: experiment file not found")
    if not side.is_file():
        raise DataError(f"{path}: its sidecar {side.name} (written by robotau design) is not next to it")
    meta = read_json(side, "experiment sidecar")
    if not isinstance(meta, dict) or meta.get("format") != EXPERIMENT_FORMAT:
        raise DataError(f"{side}: not an experiment of robotau design (format {EXPERIMENT_FORMAT!r})")
    ref = meta.get("reference") or {}
    try:
        a, b = np.asarray(ref["a"], float), np.asarray(ref["b"], float)
        period, centre = float(ref["period_s"]), np.asarray(ref["centre"], float)
    except (KeyError, TypeError, ValueError):
        raise DataError(f"{side}: 'reference' must hold the Fourier series (a, b, period_s, centre)") from None
    if a.ndim != 2 or a.shape[0] != 3 or b.shape != a.shape or centre.shape != (3,) or not period > 0:
        raise DataError(f"{side}: 'reference' has the wrong shape: a, b must be 3 x K, centre 3 numbers")
    drift = ref.get("drift_per_s")
    if drift is not None:
        drift = np.asarray(vec3(drift, "'reference.drift_per_s' (rad/s, m/s, m/s)", str(side)))
    for k in ("duration_s", "sample_rate_hz"):
        if not isinstance(meta.get(k), (int, float)) or not meta[k] > 0:
            raise DataError(f"{side}: {k!r} must be a positive number")
    volt = None
    if meta.get("voltage") is not None:
        vj = meta["voltage"]
        try:
            volt = Multisine(np.asarray(vj["freqs_hz"], float), np.asarray(vj["phases"], float),
                             np.asarray(vj["amplitudes_v"], float))
        except (KeyError, TypeError, ValueError):
            raise DataError(f"{side}: 'voltage' must hold the multisine (freqs_hz, phases, amplitudes_v)") from None
        F = volt.freqs.shape
        if volt.freqs.ndim != 1 or volt.phases.shape != (3,) + F or volt.amplitudes.shape != (3,) + F:
            raise DataError(f"{side}: 'voltage' has the wrong shape: phases and amplitudes must be 3 x F")
        _finite(side, "voltage", freqs_hz=volt.freqs, phases=volt.phases, amplitudes_v=volt.amplitudes)
    _finite(side, "reference", a=a, b=b, period_s=period, centre=centre,
            **({} if drift is None else {"drift_per_s": drift}))
    exp = Experiment(FourierTrajectory(a, b, period, centre, drift), volt)
    _check_agrees(path, side, exp, meta)
    return exp, meta


# The CSV holds 10 significant digits (write_table): a value that differs from the series by
# more than this (relative to the column's scale) was not written from it
AGREE_RTOL = 1e-7


def _finite(side: Path, what: str, **arrays) -> None:
    for k, v in arrays.items():
        if not np.all(np.isfinite(np.asarray(v, float))):
            raise DataError(f"{side}: '{what}.{k}' holds NaN or inf")


def _check_agrees(path: Path, side: Path, exp: Experiment, meta: dict) -> None:
    """``EXC.csv`` has the experiment's time grid (``duration_s`` at ``sample_rate_hz``) and its
    columns equal the sidecar's series there (within :data:`AGREE_RTOL` of each column's range)."""
    cols = EXC_COLS if exp.voltage is not None else ()
    tab = read_table(path, required=("t",) + REF_COLS + cols, allow_other=False)
    t = tab["t"]
    fs, dur = float(meta["sample_rate_hz"]), float(meta["duration_s"])
    n = int(round(dur * fs)) + 1
    grid = np.arange(n) / fs
    # the CSV's 10 digits round t by up to 5e-10·t (k/1024 s is not a short decimal)
    if t.size != n or np.max(np.abs(t - grid)) > 1e-6 / fs + 1e-9 * dur:
        raise DataError(f"{path}: its time column is not the {dur:g} s at {fs:g} Hz ({n} samples from "
                        f"t = 0) that its sidecar {side.name} states ({t.size} samples, "
                        f"t = {t[0]:.6g} to {t[-1]:.6g} s)")
    q, _ = exp.reference(t)
    want = {c: q[:, k] for k, c in enumerate(REF_COLS)}
    if exp.voltage is not None:
        u = exp.voltage(t)
        want.update({c: u[:, k] for k, c in enumerate(EXC_COLS)})
    for c, w in want.items():
        scale = max(float(np.max(np.abs(w))), 1e-12)
        d = np.abs(tab[c] - w)
        k = int(np.argmax(d))
        if d[k] > AGREE_RTOL * scale:
            raise DataError(f"{path}: column {c!r} at row {k + 2} (t = {t[k]:.6g} s) is {tab[c][k]:.10g} "
                            f"but the series in its sidecar {side.name} gives {w[k]:.10g}: the CSV and its "
                            "sidecar describe different experiments (record replays the sidecar's series; "
                            "write both with robotau design)")


__all__ = ["EXPERIMENT_FORMAT", "Experiment", "Multisine", "TARGET_REL_STD", "crb", "load_experiment",
           "multisine", "save_experiment"]
