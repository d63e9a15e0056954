r"""Identification of the EMPS servo axis from its real recordings.

Three things live here, all on the benchmark's two files (``DATA_EMPS.mat`` for estimation,
``DATA_EMPS_PULSES.mat`` for validation):

* loading, with errors that name the file and the missing variable;
* IDIM-LS, the reference method: the inverse model ``gτ·vir = M·q̈ + Fv·q̇ + Fc·sign(q̇) +
  offset`` solved by least squares on Butterworth-filtered central-difference derivatives,
  decimated by 10 (the benchmark's recipe);
* output-error identification through the differentiable closed loop of
  :mod:`robotau_jax.emps_axis` (DIDIM-like: the model is simulated in the loop, driven by the
  reference ``qg`` and the recorded pulses, and its position and force are fitted to the
  recording), by Levenberg–Marquardt on the exact forward-mode Jacobian, with Gauss–Newton
  standard deviations and a separability analysis.

Measured velocity and acceleration (only for the error metrics and IDIM-LS): ``qm`` filtered
by a 4th-order, 100 Hz Butterworth low-pass run forward and backward
(``scipy.signal.filtfilt``, default odd padding), then differentiated twice by second-order
central differences (``numpy.gradient``: one-sided at the two end samples). The relative
errors ``100·‖y − ŷ‖/‖y‖`` skip the first and last ``BORDER`` = 50 samples, where the filter
and the differences have edge effects (the benchmark's script drops the first 50).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

FILTER_ORDER = 4
FILTER_HZ = 100.0
DECIMATE = 10
BORDER = 50

# Janot, Gautier & Brunot (2019): IDIM-LS estimates and the closed-loop simulation errors
# of those estimates, as ../shared/notes/emps.md quotes them.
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


def log(msg: str) -> None:
    """Progress for long work: stderr, so that stdout stays one JSON object."""
    print(f"[emps] {msg}", file=sys.stderr, flush=True)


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
    """``$ROBOTAU_EMPS_DIR`` or ``../shared/data/emps`` relative to the repository root."""
    env = os.environ.get("ROBOTAU_EMPS_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data" / "emps"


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


# --------------------------------------------------------------------------- IDIM-LS

IDIM_COLUMNS = {
    "rigid": ("M", "Fv", "Fc", "offset"),
    # all asymmetric terms, offset included: rank-deficient on purpose (separability check)
    "asym_full": ("M", "Fv_pos", "Fv_neg", "Fc_pos", "Fc_neg", "offset"),
    "asym": ("M", "Fv_pos", "Fv_neg", "Fc_pos", "Fc_neg"),
}


def _regressor(model, ddq, dq):
    pos = (dq > 0).astype(float)
    neg = (dq < 0).astype(float)
    cols = {
        "M": ddq, "Fv": dq, "Fc": np.sign(dq), "offset": np.ones_like(dq),
        "Fv_pos": dq * pos, "Fv_neg": dq * neg, "Fc_pos": pos, "Fc_neg": -neg,
    }
    return np.stack([cols[c] for c in IDIM_COLUMNS[model]], axis=1)


def _idim_system(data: EmpsData, model: str):
    import scipy.signal as ss

    _, dq, ddq = measured_derivatives(data)
    sl = slice(BORDER, data.n - BORDER)
    W = _regressor(model, ddq, dq)[sl]
    Y = data.force[sl]
    # parallel decimation: the same low-pass on both sides keeps the equation exact
    return ss.decimate(W, DECIMATE, axis=0), ss.decimate(Y, DECIMATE)


def idim_ls(data: EmpsData, model: str = "rigid", validate: EmpsData | None = None) -> dict:
    """IDIM-LS estimates, their σ, the condition number and the inverse-model force errors."""
    W, Y = _idim_system(data, model)
    theta, *_ = np.linalg.lstsq(W, Y, rcond=None)
    r = Y - W @ theta
    n, p = W.shape
    sv = np.linalg.svd(W, compute_uv=False)
    s2 = float(r @ r) / (n - p)
    cov = s2 * np.linalg.pinv(W.T @ W)
    names = IDIM_COLUMNS[model]
    out = {
        "parameters": {k: {"value": float(theta[i]), "std": float(math.sqrt(max(cov[i, i], 0.0)))}
                       for i, k in enumerate(names)},
        "cond": float(sv[0] / sv[-1]),
        "force_error": {"estimation": float(100 * np.linalg.norm(r) / np.linalg.norm(Y))},
    }
    if validate is not None:
        Wv, Yv = _idim_system(validate, model)
        out["force_error"]["validation"] = float(100 * np.linalg.norm(Yv - Wv @ theta) / np.linalg.norm(Yv))
    return out


# --------------------------------------------------------------------------- closed loop

def loop_of(data: EmpsData, timebase: str = "recorded"):
    from robotau_jax.emps_axis import Loop

    dt = {"recorded": data.dt, "benchmark": data.dt_benchmark}[timebase]
    return Loop(kp=data.kp, kv=data.kv, gtau=data.gtau, dt=dt)


def _inputs(data: EmpsData, timebase: str):
    """Reference and pulses on the controller's clock.

    ``recorded``: the samples as they are. ``benchmark``: resampled onto the Simulink
    script's clock k·(t(10) − t(9)), which drifts against the recording (by 0.4 ms over
    the estimation file) and is what the published position errors contain.
    """
    if timebase == "recorded":
        return data.qg, data.pulses
    tk = data.t[0] + np.arange(data.n) * data.dt_benchmark
    return np.interp(tk, data.t, data.qg), np.interp(tk, data.t, data.pulses)


def start_of(data: EmpsData):
    """Measured initial state ``(q0, v0, u0)`` for the simulation."""
    _, dq, _ = measured_derivatives(data)
    return float(data.qm[0]), float(dq[0]), float(data.vir[0])


def simulate_params(data: EmpsData, axis, params: dict, timebase: str = "recorded") -> dict:
    """Simulate physical ``params`` on ``data``'s reference; numpy outputs."""
    import jax.numpy as jnp

    from robotau_jax import emps_axis as ea

    qg, pulses = _inputs(data, timebase)
    q0, v0, u0 = start_of(data)
    p = {k: jnp.asarray(float(v)) for k, v in params.items()}
    out = ea.simulate(p, qg, pulses, loop_of(data, timebase), axis, q0, v0, u0)
    return {k: np.asarray(v) for k, v in out.items()}


# --------------------------------------------------------------------------- output error

class OutputError:
    """Weighted output-error residuals of the closed loop on one recording.

    ``r(z) = [(q_sim − qm)/s_q, (F_sim − F)/s_F]`` over the samples past ``BORDER``. The
    scales ``s_q, s_F`` are the rms residuals of the starting model, so that position and
    force carry equal weight whatever their units (one step of a maximum-likelihood
    estimate with unknown per-channel noise levels).
    """

    def __init__(self, data: EmpsData, axis, names=None, fixed=None, scales=None):
        import jax
        import jax.numpy as jnp

        from robotau_jax import emps_axis as ea

        self.data, self.axis = data, axis
        self.names = tuple(names or axis.names)
        self.fixed = {k: float(v) for k, v in (fixed or {}).items()}
        loop = loop_of(data)
        q0, v0, u0 = start_of(data)
        qg = jnp.asarray(data.qg)
        pulses = jnp.asarray(data.pulses)
        qm = jnp.asarray(data.qm[BORDER:])
        F = jnp.asarray(data.force[BORDER:])
        self.scales = scales
        names_, fixed_ = self.names, {k: jnp.asarray(v) for k, v in self.fixed.items()}

        def raw(z):
            p = {**fixed_, **ea.from_free(names_, z)}
            s = ea.simulate(p, qg, pulses, loop, axis, q0, v0, u0)
            return s["q"][BORDER:] - qm, s["force"][BORDER:] - F

        self._raw = jax.jit(raw)

        def res(z, sq, sf):
            eq, ef = raw(z)
            return jnp.concatenate([eq / sq, ef / sf])

        self._res = jax.jit(res)
        self._jac = jax.jit(jax.jacfwd(res))

    def set_scales(self, z):
        eq, ef = self._raw(z)
        self.scales = (float(np.sqrt(np.mean(np.asarray(eq) ** 2))),
                       float(np.sqrt(np.mean(np.asarray(ef) ** 2))))
        return self.scales

    def residuals(self, z):
        return np.asarray(self._res(z, *self.scales))

    def jacobian(self, z):
        return np.asarray(self._jac(z, *self.scales))

    def physical(self, z) -> dict:
        from robotau_jax import emps_axis as ea

        return {**self.fixed, **{k: float(v) for k, v in ea.from_free(self.names, np.asarray(z)).items()}}


def levenberg_marquardt(fun, jac, z0, max_iter=40, tol=1e-10, progress=None):
    """Levenberg–Marquardt (Marquardt's diagonal scaling) on an exact Jacobian.

    Returns ``(z, r, J, info)`` at the solution, J being the Jacobian there (used for σ).
    """
    z = np.asarray(z0, dtype=float).copy()
    r = fun(z)
    cost = 0.5 * float(r @ r)
    lam = 1e-3
    n_fev, n_jev = 1, 0
    J = jac(z)
    n_jev += 1
    for it in range(max_iter):
        g = J.T @ r
        A = J.T @ J
        d = np.diag(A).copy()
        improved = False
        for _ in range(12):
            try:
                step = -np.linalg.solve(A + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            z_new = z + step
            r_new = fun(z_new)
            n_fev += 1
            cost_new = 0.5 * float(r_new @ r_new)
            if np.isfinite(cost_new) and cost_new < cost:
                rel = (cost - cost_new) / cost
                z, r, cost = z_new, r_new, cost_new
                lam = max(lam / 5, 1e-12)
                improved = True
                break
            lam *= 10
        if progress:
            progress(it, cost, lam)
        if not improved:
            break
        J = jac(z)
        n_jev += 1
        if rel < tol or np.max(np.abs(step)) < 1e-9:
            break
    return z, r, J, {"iterations": it + 1, "cost": cost, "n_fev": n_fev, "n_jev": n_jev}


def gauss_newton_cov(J, r):
    """Covariance of the free coordinates, ``s²·(JᵀJ)⁻¹`` with ``s² = ‖r‖²/(N − p)``."""
    n, p = J.shape
    s2 = float(r @ r) / (n - p)
    return s2 * np.linalg.pinv(J.T @ J)


def separability(J, names, threshold=0.95) -> dict:
    """Which parameters the data cannot tell apart, from the Gauss–Newton geometry.

    Reports the condition number of the column-scaled Jacobian, the pairs whose estimates
    are correlated beyond ``threshold`` and the least-determined direction.
    """
    norms = np.linalg.norm(J, axis=0)
    dead = [names[i] for i in range(len(names)) if not norms[i] > 0]
    Js = J / np.where(norms > 0, norms, 1.0)
    u, s, vt = np.linalg.svd(Js, full_matrices=False)
    cov = np.linalg.pinv(Js.T @ Js)
    sd = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sd, sd)
    pairs = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(corr[i, j]) > threshold:
                pairs.append({"a": names[i], "b": names[j], "correlation": float(corr[i, j])})
    weak = vt[-1]
    return {
        "cond": float(s[0] / s[-1]) if s[-1] > 0 else float("inf"),
        "correlated": pairs,
        "no_influence": dead,
        "weakest_direction": {names[i]: float(weak[i]) for i in np.argsort(-np.abs(weak))[:3]},
    }


def identify(data: EmpsData, axis, start: dict, fixed=None, max_iter=40, tag=""):
    """Output-error identification of ``axis`` on ``data`` from physical ``start`` values."""
    from robotau_jax import emps_axis as ea

    names = tuple(n for n in axis.names if n not in (fixed or {}))
    prob = OutputError(data, axis, names, fixed)
    z0 = np.asarray(ea.to_free(names, start))
    t0 = time.perf_counter()
    prob.set_scales(z0)

    def progress(it, cost, lam):
        log(f"{tag} LM iter {it + 1}: cost {cost:.6g}  λ {lam:.1e}  ({time.perf_counter() - t0:.1f} s)")

    z, r, J, info = levenberg_marquardt(prob.residuals, prob.jacobian, z0, max_iter, progress=progress)
    # re-balance the two channels at the solution and polish (the ML weights are the
    # residual levels of the fitted model, not of the start)
    prob.set_scales(z)
    z, r, J, info2 = levenberg_marquardt(prob.residuals, prob.jacobian, z, max_iter, progress=progress)
    info = {"iterations": info["iterations"] + info2["iterations"], "cost": info2["cost"],
            "n_fev": info["n_fev"] + info2["n_fev"], "n_jev": info["n_jev"] + info2["n_jev"],
            "wall_s": time.perf_counter() - t0, "scales": prob.scales}
    cov = gauss_newton_cov(J, r)
    dz = np.asarray(ea.dphys_dfree(names, z))
    phys = prob.physical(z)
    params = {}
    for i, n in enumerate(names):
        params[n] = {"value": phys[n], "std": float(abs(dz[i]) * math.sqrt(max(cov[i, i], 0.0)))}
    for n, v in (fixed or {}).items():
        params[n] = {"value": float(v), "std": 0.0, "fixed": True}
    return {"parameters": params, "info": info, "separability": separability(J, names),
            "z": z, "names": names, "problem": prob}


def scipy_comparison(prob: OutputError, z0, ours_wall_s: float, max_nfev=400) -> dict:
    """Wall time of scipy ``least_squares`` with 2-point finite differences, same problem.

    Same residual function (jitted, so both pay only for simulations), same start and
    weights; scipy's own Levenberg–Marquardt (MINPACK) with its default tolerances.
    """
    import scipy.optimize as so

    calls = {"n": 0}

    def fun(z):
        calls["n"] += 1
        return prob.residuals(z)

    t0 = time.perf_counter()
    sol = so.least_squares(fun, np.asarray(z0, float), jac="2-point", method="lm", max_nfev=max_nfev)
    wall = time.perf_counter() - t0
    return {
        "scipy_wall_s": wall,
        "ours_wall_s": ours_wall_s,
        "ratio": wall / ours_wall_s,
        "scipy_cost": 0.5 * float(sol.fun @ sol.fun),
        "scipy_nfev": calls["n"],
        "scipy_status": int(sol.status),
    }


# --------------------------------------------------------------------------- the study

# Starting values beyond the friction of the asym fit. two_mass: a resonance above the
# loop's ≈25 Hz closed-loop mode, half the mass on each side, lightly damped. compliant:
# a deflection of ~0.2 mm under 100 N that settles in ~0.1 s.
EXTRA_START = {"two_mass": {"alpha": 0.5, "f_res": 30.0, "zeta": 0.2},
               "compliant": {"k": 5e5, "tau_c": 0.1}}


def acceleration_like_for_like(data: EmpsData, sim: dict, border: int = BORDER) -> float:
    """Acceleration error with the simulated position put through the measurement's own
    pipeline (filtfilt + two central differences) instead of the model's raw q̈.

    The benchmark compares the raw model acceleration with a 100 Hz zero-phase filtered
    measurement, so a model that were exact would still show the filter's rounding of
    every step of force (the pulses); this variant removes that floor.
    """
    qf = butter_filtfilt(np.asarray(sim["q"]))
    a = np.gradient(np.gradient(qf, data.dt), data.dt)
    m = measured_derivatives(data)[2]
    sl = slice(border, data.n - border)
    return float(100 * np.linalg.norm(a[sl] - m[sl]) / np.linalg.norm(m[sl]))


def evaluate(est: EmpsData, val: EmpsData, axis, params: dict) -> dict:
    """R without the parameters: E on both files, plus the like-for-like acceleration."""
    out = {}
    for key, d in (("estimation", est), ("validation", val)):
        s = simulate_params(d, axis, params)
        e = relative_errors(d, s)
        e["acceleration_filtered"] = acceleration_like_for_like(d, s)
        out[key] = e
    return out


def _values(params: dict) -> dict:
    return {k: v["value"] for k, v in params.items()}


def run_study(est: EmpsData, val: EmpsData, models=("rigid", "asym", "compliant")) -> dict:
    """Everything ``robotau emps`` reports (see identification/commands/emps.py)."""
    from robotau_jax.emps_axis import Axis

    t_all = time.perf_counter()
    log(f"controller check: vir − ν(qm) rms {controller_residual(est) * 1e3:.1f} mV (estimation), "
        f"{controller_residual(val) * 1e3:.1f} mV (validation, pulses included)")
    out = {}

    log("IDIM-LS (rigid inverse model, filtered, decimated by 10)")
    idim = idim_ls(est, "rigid", validate=val)
    out["idim_ls"] = {"parameters": idim["parameters"], **evaluate(est, val, Axis("rigid"), _values(idim["parameters"])),
                      "cond": idim["cond"], "inverse_model_force_error": idim["force_error"]}

    log("published parameters in our closed loop")
    pub = {k: v[0] for k, v in PUBLISHED["parameters"].items()}
    out["published"] = {
        "parameters": {k: {"value": v[0], "std": v[1]} for k, v in PUBLISHED["parameters"].items()},
        **evaluate(est, val, Axis("rigid"), pub),
        # the benchmark's Simulink clock, t(10) − t(9), drifts against the recording; on
        # that clock our loop reproduces the published position errors as well
        "benchmark_clock": {
            "dt_s": {"estimation": est.dt_benchmark, "validation": val.dt_benchmark},
            "estimation": relative_errors(est, simulate_params(est, Axis("rigid"), pub, "benchmark")),
            "validation": relative_errors(val, simulate_params(val, Axis("rigid"), pub, "benchmark")),
        },
        "reported": {"estimation": PUBLISHED["estimation"], "validation": PUBLISHED["validation"]},
    }

    fits = {}
    out["models"] = {}
    start_rigid = _values(idim["parameters"])
    idim_asym = idim_ls(est, "asym")
    start_asym = _values(idim_asym["parameters"])
    for name in models:
        log(f"output-error identification, {name} model")
        axis = Axis(name)
        if name == "rigid":
            start, fixed = start_rigid, None
        elif name == "asym":
            # the offset is absorbed in Fc± (see separability): fixed at 0
            start, fixed = start_asym, {"offset": 0.0}
        else:
            base = _values(fits["asym"]["parameters"]) if "asym" in fits else start_asym
            start = {**{k: v for k, v in base.items() if k != "offset"}, **EXTRA_START[name]}
            fixed = {"offset": 0.0}
        fit = identify(est, axis, start, fixed=fixed, tag=name)
        fits[name] = fit
        out["models"][name] = {
            "parameters": fit["parameters"],
            **evaluate(est, val, axis, _values(fit["parameters"])),
            "fit": {k: fit["info"][k] for k in ("iterations", "n_fev", "n_jev", "wall_s")},
            "separability": fit["separability"],
        }

    # A fit can exploit integration error where a model is stiff (two_mass drives its
    # encoder-side mass towards 0): re-simulate with 4× the substeps, and only a model whose
    # estimation force error moves by < 1 % of itself may be "best". Among those, the one
    # the estimation data prefers (its force error): the validation file plays no part.
    for name, R in out["models"].items():
        axis = Axis(name, n_sub=4 * Axis(name).n_sub)
        f4 = relative_errors(est, simulate_params(est, axis, _values(R["parameters"])))["force"]
        R["substep_check"] = {"force_4x_substeps": f4,
                              "converged": abs(f4 - R["estimation"]["force"]) < 0.01 * R["estimation"]["force"]}
    eligible = [k for k, R in out["models"].items() if R["substep_check"]["converged"]] or list(out["models"])
    best = min(eligible, key=lambda k: out["models"][k]["estimation"]["force"])
    out["best"] = {"model": best, **out["models"][best]}

    log("separability: asymmetric model with the offset left free")
    if "asym" in fits:
        free = identify(est, Axis("asym"), {**start_asym, "offset": 0.0}, tag="asym+offset")
        sep = free["separability"]
    else:
        sep = None
    idim_full = idim_ls(est, "asym_full")
    out["separability"] = {
        "idim_asym_with_offset_cond": idim_full["cond"],
        "oe_asym_with_offset": sep,
        "handling": "offset fixed at 0 in the asymmetric models: while the axis moves, "
                    "Fc+·[q̇>0] − Fc−·[q̇<0] + offset takes only two values, so only Fc+ + offset "
                    "and Fc− − offset are identifiable, and those are what Fc+ and Fc− then "
                    "estimate; the rigid model keeps the published Fc, offset pair",
    }
    out["wall_s"] = time.perf_counter() - t_all
    return out
