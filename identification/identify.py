r"""Output-error identification of ROBOTAU's unknown drive parameters from a recording.

Method (DIDIM-style, Gautier et al.)
------------------------------------
The recorded controller (gains from the sidecar) runs in the loop with the differentiable
model (:func:`identification.recording.closed_loop`), driven by the recorded references,
from the equilibrium the arm held when the recording started. The residuals are the
differences between simulated and measured outputs, each divided by its measurement
standard deviation (quantization step/√12 for encoders, the ADC noise for voltages):

    r(z) = [(ŷ_s(t_k; p(z)) − y_s(t_k)) / σ_s]   for every sample k and signal s

over the motor encoders, the link positions and the logged voltages (the controller output
is an output of the closed loop; DIDIM fits the actuator effort in the same way).

Parameters: base parameters in log space. Quantities that enter the model only as sums
(Jm + Jp1, Jp2 + Jp3, cm + c1 on each drive) are one parameter, ``g = Σ members``, scaled
as ``g = g₀·exp(z)`` with the split between members fixed at the initial ratio.

Solver: optimistix Levenberg–Marquardt on r(z) (forward-mode Jacobian through diffrax with
``ForwardMode``), vmapped over several starts perturbed from the initial guess; optax
(Adam on ½‖r‖², reverse mode) as an option for large batches. A checkpoint after every
iteration (the complete solver state of every start) lets ``--resume`` continue exactly.

Uncertainty: Gauss–Newton covariance at the optimum with the residual variance,
``cov(z) = σ̂²·(JᵀJ)⁺``, ``σ̂² = ‖r‖²/(m − P)``; a group's relative standard deviation is the
standard deviation of its z. Identifiability: the singular values of the scaled Jacobian J
(dimensionless: ∂r/∂log g). A direction whose standard deviation σ̂/s_i exceeds
:data:`REL_STD_MAX` is one the data cannot pin down; its dominant components name the
parameters the data cannot separate.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import robotau_jax  # noqa: F401  (float64)
from robotau_jax._io import atomic_savefig, atomic_write_text, pyplot
from robotau_jax.models import get_model
from robotau_jax.params import JOINTS, PARAM_NAMES, UNKNOWN_NAMES, Params, load_params, preset

from .csvio import DataError
from .recording import (OUTPUTS, SIM_ATOL, SIM_RTOL, Recording, closed_loop,
                        load_recording, loop_setup, noise_sigmas)

# Structural sums: these enter the equations of motion only together (belt.py).
SUMS = tuple((f"Jm{j}", f"Jp1{j}") for j in JOINTS) + \
    tuple((f"Jp2{j}", f"Jp3{j}") for j in JOINTS) + \
    tuple((f"cm{j}", f"c1{j}") for j in JOINTS)

# The 24 base parameters of the 33 unknowns: 8 per drive.
BASE_GROUPS_UNKNOWN: tuple[tuple[str, ...], ...] = tuple(
    g for j in JOINTS for g in (
        (f"Jm{j}", f"Jp1{j}"), (f"Jp2{j}", f"Jp3{j}"), (f"Jp4{j}",),
        (f"cm{j}", f"c1{j}"), (f"c2{j}",), (f"c3{j}",), (f"KT1{j}",), (f"KT2{j}",))
)

REL_STD_MAX = 0.005          # identifiable: relative standard deviation below 0.5 %
BIG_RESIDUAL = 1e3           # residual of a failed solve, after scaling (LM rejects the step)
DEFAULT_MAX_ITER = 150       # starts off by ×3 converged in 30–105 iterations (benchmarks/identification_floors.py)
PRIOR_SIGMA = 1.0            # weak log-normal prior on every group, centred at its initial guess
STALL_ITERS = 6              # convergence: cost change over this many iterations ...
XTOL = 1e-6             # largest log-parameter change over STALL_ITERS iterations that counts as stopped
OPTAX_MIN_ITER = 50
FTOL = 0.5                   # ... below FTOL·σ̂²


def group_name(g: Sequence[str]) -> str:
    return "+".join(g)


def parse_estimate(spec: str | Sequence[str] | None) -> list[tuple[str, ...]]:
    """``"unknown"`` (default): the 24 base parameters. Else names, comma separated; ``A+B``
    is one group; two members of a structural sum named separately are merged into one."""
    if spec is None or spec == "unknown" or spec == ["unknown"]:
        return [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    groups: list[tuple[str, ...]] = []
    for it in items:
        it = it.strip()
        if not it:
            continue
        if it == "unknown":
            groups.extend(tuple(g) for g in BASE_GROUPS_UNKNOWN)
            continue
        groups.append(tuple(s.strip() for s in it.split("+")))
    names = [n for g in groups for n in g]
    bad = sorted(set(n for n in names if n not in PARAM_NAMES))
    if bad:
        raise ValueError(f"--estimate: unknown parameter name(s) {bad}; valid names: "
                         f"{', '.join(PARAM_NAMES)} (the thesis's unknowns: {', '.join(UNKNOWN_NAMES)};"
                         " or 'unknown')")
    dup = sorted(set(n for n in names if names.count(n) > 1))
    if dup:
        raise ValueError(f"--estimate: parameter(s) {dup} named more than once")
    if not groups:
        raise ValueError("--estimate: no parameter named")
    # merge structural sums named separately
    merged: list[tuple[str, ...]] = []
    for g in groups:
        for s in SUMS:
            if len(g) == 1 and g[0] in s:
                other = [h for h in merged if len(h) == 1 and h[0] in s and h[0] != g[0]]
                if other:
                    merged.remove(other[0])
                    g = tuple(s)
        merged.append(g)
    return merged


# --- the problem ------------------------------------------------------------------------------
class Problem:
    """Weighted output-error residuals of one recording as a function of log group values."""

    def __init__(self, rec: Recording, p0: Params, groups: Sequence[Sequence[str]], *,
                 model: str = "lagrange", rtol: float = SIM_RTOL, atol: float = SIM_ATOL,
                 max_steps: int = 100_000):
        self.rec = rec
        self.p0 = p0
        self.groups = [tuple(g) for g in groups]
        self.names = [group_name(g) for g in self.groups]
        self.model_name = model
        if model != "lagrange":
            raise ValueError(f"--model {model!r}: identification supports the energy-consistent "
                             "'lagrange' model (its equilibrium start is known in closed form)")
        self.model = get_model(model)
        self.rtol, self.atol = rtol, atol
        self.max_steps = max_steps
        self.setup = loop_setup(rec, p0)
        self.signals = tuple(c for c in OUTPUTS if c in rec.columns)
        self.idx = np.array([OUTPUTS.index(c) for c in self.signals])
        self.sigma = noise_sigmas(rec.meta, self.signals)
        self.meas = np.column_stack([rec.columns[c] for c in self.signals])
        g0 = []
        for g in self.groups:
            vals = [float(getattr(p0, n)) for n in g]
            if any(v <= 0 for v in vals):
                bad = [n for n, v in zip(g, vals) if v <= 0]
                raise ValueError(f"--estimate: initial value of {bad} is {min(vals)}; parameters are "
                                 "estimated in log space and need a positive starting value "
                                 "(give one with --init)")
            g0.append(sum(vals))
        self.g0 = np.asarray(g0)
        self.P = len(self.groups)
        self.m = int(self.meas.size)
        if self.m <= self.P:
            raise DataError(f"{rec.path}: recording too short to identify anything: "
                            f"{self.m} residuals for {self.P} parameters")
        self._meas = jnp.asarray(self.meas)
        self._w = jnp.asarray(1.0 / self.sigma)
        self._compiled: dict = {}
        self._primal = jax.jit(lambda z: self.residual(z, forward=False))
        self._sim = jax.jit(lambda z: self.simulate(z))
        self._jac = jax.jit(jax.jacfwd(lambda z: self.residual(z, forward=True)))

    def primal_residual(self, z):
        """Weighted residuals (jitted, reverse-mode-capable solve)."""
        return self._primal(jnp.asarray(z))

    def jacobian(self, z) -> np.ndarray:
        """∂r/∂z by forward mode through the solver (jitted)."""
        return np.asarray(self._jac(jnp.asarray(z)))

    def sim(self, z):
        return self._sim(jnp.asarray(z))

    def params(self, z) -> Params:
        ch = {}
        for k, g in enumerate(self.groups):
            for n in g:
                ch[n] = getattr(self.p0, n) * jnp.exp(z[k])
        return self.p0.replace(**ch)

    def values(self, z) -> np.ndarray:
        return self.g0 * np.exp(np.asarray(z))

    def simulate(self, z, *, forward: bool = False):
        adj = diffrax.ForwardMode() if forward else None
        return closed_loop(self.model, self.params(z), self.setup, adjoint=adj,
                           rtol=self.rtol, atol=self.atol, max_steps=self.max_steps)

    def residual(self, z, *, forward: bool = True, scale=1.0):
        """Weighted residuals times ``scale``; a failed solve gives :data:`BIG_RESIDUAL` each."""
        y, ok = self.simulate(z, forward=forward)
        r = ((y[:, self.idx] - self._meas) * self._w).ravel() * scale
        return jnp.where(ok, r, BIG_RESIDUAL)

    def fingerprint(self, extra=()) -> str:
        h = hashlib.sha256()
        h.update(self.rec.fingerprint().encode())
        h.update(json.dumps([self.names, self.g0.tolist(), self.model_name, self.rtol, self.atol,
                             list(extra)]).encode())
        h.update(json.dumps({k: float(v) for k, v in self.p0.to_dict().items()}).encode())
        return h.hexdigest()[:16]


# --- progress and checkpoints --------------------------------------------------------------------
class Progress:
    """A one-line progress bar with the loss on stderr."""

    def __init__(self, total: int, enabled: bool = True, stream=None):
        self.total, self.enabled = total, enabled
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()

    def update(self, it: int, loss: float, done: int, n: int):
        if not self.enabled:
            return
        w = 24
        k = int(w * min(it, self.total) / max(self.total, 1))
        bar = "█" * k + "·" * (w - k)
        self.stream.write(f"\ridentify [{bar}] it {it:3d}/{self.total}  loss {loss:.6e}  "
                          f"converged {done}/{n}  {time.perf_counter() - self.t0:6.1f} s")
        self.stream.flush()

    def close(self):
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def _save_checkpoint(path: Path, **arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.npz")
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _load_checkpoint(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def _leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_array))]


def _restore(fresh, leaves: list[np.ndarray]):
    dyn, static = eqx.partition(fresh, eqx.is_array)
    old = jax.tree_util.tree_leaves(dyn)
    if len(old) != len(leaves) or any(o.shape != l.shape for o, l in zip(old, leaves)):
        raise ValueError("checkpoint does not match this solver state")
    dyn = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(dyn),
                                       [jnp.asarray(l, dtype=o.dtype) for o, l in zip(old, leaves)])
    return eqx.combine(dyn, static)


# --- solvers ---------------------------------------------------------------------------------------
def start_points(P: int, n_starts: int, spread: float, seed: int) -> np.ndarray:
    """Start 0 is the initial guess; the others are log-uniform within a factor ``spread``."""
    rng = np.random.default_rng(seed)
    Z = rng.uniform(-math.log(spread), math.log(spread), size=(n_starts, P))
    Z[0] = 0.0
    return Z


def _solver_functions(problem: "Problem", optimizer: str, rtol: float, atol: float, lr: float,
                      w_prior: float):
    """Vmapped, jitted ``init(Z, (C, scale))`` and ``step(Z, state, (C, scale))``, cached on the
    problem so that successive runs on the same recording compile once."""
    key = (optimizer, rtol, atol, lr, w_prior)
    if key in problem._compiled:
        return problem._compiled[key]
    P = problem.P
    f_struct = jax.ShapeDtypeStruct((problem.m + P,), jnp.float64)
    tags = frozenset()
    if optimizer == "lm":
        solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)

        def fn(z, args):
            c, scale = args
            r = problem.residual(z, forward=True, scale=scale)
            return jnp.concatenate([r, w_prior * scale * (z - c)]), None

        def init1(z, args):
            return solver.init(fn, z, args, {}, f_struct, None, tags)

        def step1(z, s, args):
            z2, s2, _ = solver.step(fn, z, args, {}, s, tags)
            # "done" here: this step was accepted (see the stall test in _run); also the size
            # of the step LM will try next and how many it has rejected in a row
            accepted = s2.num_steps_since_acceptance == 0
            proposal = jnp.max(jnp.abs(s2.y_eval - z2))
            return (z2, s2, accepted, 0.5 * jnp.sum(s2.f_info.residual[:problem.m] ** 2),
                    proposal, s2.num_steps_since_acceptance)
    elif optimizer == "optax":
        import optax

        opt = optax.adam(lr)

        def obj(z, args):
            c, scale = args
            r = problem.residual(z, forward=False, scale=scale)
            return 0.5 * jnp.sum(r ** 2) + 0.5 * jnp.sum((w_prior * scale * (z - c)) ** 2)

        def init1(z, args):
            return (opt.init(z), obj(z, args), jnp.asarray(jnp.inf))

        def step1(z, s, args):
            ost, _, prev = s
            val, g = jax.value_and_grad(obj)(z, args)
            upd, ost = opt.update(g, ost, z)
            z2 = optax.apply_updates(z, upd)
            return z2, (ost, val, val), jnp.asarray(True), val, jnp.asarray(jnp.inf), jnp.asarray(0)
    else:
        raise ValueError(f"unknown optimizer {optimizer!r}; use 'lm' or 'optax'")
    out = (eqx.filter_jit(eqx.filter_vmap(init1)), eqx.filter_jit(eqx.filter_vmap(step1)))
    problem._compiled[key] = out
    return out


def _run(problem: Problem, Z0: np.ndarray, *, optimizer: str, max_iter: int, rtol: float,
         atol: float, lr: float, checkpoint: Path | None, resume: bool, progress: bool,
         callback: Callable | None, fingerprint: str, prior_center: np.ndarray | None = None,
         prior_sigma: float | None = None) -> dict:
    """Run every start in lockstep (vmapped); the prior on start i is centred at prior_center[i]."""
    n, P = Z0.shape
    prior_sigma = PRIOR_SIGMA if prior_sigma is None else prior_sigma
    C = jnp.zeros((n, P)) if prior_center is None else jnp.asarray(prior_center)
    w_prior = 0.0 if not prior_sigma else 1.0 / prior_sigma

    # LM's damping starts at 1 (optimistix): scale each start's residuals so that ‖r(z₀)‖ = 1;
    # a unit step in log space is then of the order of the first Gauss–Newton step.
    r0 = [np.asarray(problem.primal_residual(z)) for z in Z0]
    scale = jnp.asarray([1.0 / max(float(np.linalg.norm(r)), 1e-300) for r in r0])
    init_v, step_v = _solver_functions(problem, optimizer, rtol, atol, lr, w_prior)

    Z = jnp.asarray(Z0)
    it0 = 0
    hist_loss: list[np.ndarray] = []
    hist_z: list[np.ndarray] = []
    done_at = np.full(n, -1)
    elapsed0 = 0.0
    resumed = False
    t0 = time.perf_counter()
    if resume and checkpoint is not None and checkpoint.is_file():
        ck = _load_checkpoint(checkpoint)
        if str(ck["fingerprint"]) != fingerprint:
            raise ValueError(f"{checkpoint}: checkpoint belongs to a different run (recording, "
                             "parameters, options or starts differ); delete it or drop --resume")
        Z = jnp.asarray(ck["Z"])
        fresh = init_v(Z, (C, scale))
        state = _restore(fresh, [ck[f"s{k}"] for k in range(int(ck["n_state"]))])
        it0 = int(ck["iteration"])
        hist_loss = list(ck["hist_loss"])
        hist_z = list(ck["hist_z"])
        done_at = ck["done_at"].copy()
        elapsed0 = float(ck["elapsed"])
        resumed = True
    else:
        state = init_v(Z, (C, scale))
        hist_loss = [np.array([0.5 * float(r @ r) for r in r0])]
        hist_z = [np.asarray(Z)]
    bar = Progress(max_iter, progress)
    it = it0
    try:
        while it < max_iter and not np.all(done_at >= 0):
            Zn, state, done, loss, proposal, rejections = step_v(Z, state, (C, scale))
            Z = Zn
            it += 1
            accepted = np.asarray(done)
            hist_loss.append(np.asarray(loss) / np.asarray(scale) ** 2)
            # Converged: the cost has stopped moving statistically, i.e. over the last
            # STALL_ITERS iterations it fell by less than FTOL·σ̂² (σ̂² = 2·cost/m): the
            # parameters moved by a small fraction of a standard deviation, and the last LM
            # step was accepted. (A run of rejected LM steps, where y does not move, is not
            # convergence: the trust region is shrinking to a step that will be accepted.
            # optimistix's own Cauchy test fires there too, far from the optimum, so it is
            # not used.)
            # (on the best cost so far: Adam's cost is not monotone; Adam also needs
            # OPTAX_MIN_ITER iterations before a stall means anything)
            min_it = STALL_ITERS if optimizer == "lm" else max(STALL_ITERS, OPTAX_MIN_ITER)
            if len(hist_loss) > min_it:
                best_now = np.min(np.asarray(hist_loss), axis=0)
                best_before = np.min(np.asarray(hist_loss[:-STALL_ITERS]), axis=0)
                stalled = (best_before - best_now) <= FTOL * 2.0 * best_now / problem.m
                # On (nearly) noiseless data σ̂² itself shrinks every iteration, so also stop
                # once the log-parameters have stopped moving.
                recent = np.asarray(hist_z[-STALL_ITERS:])
                moved = np.max(np.abs(recent - np.asarray(Z)[None]), axis=(0, 2))
                # (moved > 0: some step in the window was accepted, so this is not a run of
                # rejections far from the optimum)
                # At the floor set by the simulation's own error (noiseless data) LM can also
                # reject every step: once it has rejected STALL_ITERS in a row and the step it
                # would try next is below XTOL, no step the simulation resolves lowers the cost.
                floor = (np.asarray(rejections) >= STALL_ITERS) & (np.asarray(proposal) <= XTOL)
                done = (stalled & accepted) | ((moved <= XTOL) & (moved > 0)) | floor
            else:
                done = np.zeros_like(accepted)
            done_at = np.where((done_at < 0) & done, it, done_at)
            hist_z.append(np.asarray(Z))
            if checkpoint is not None:
                leaves = _leaves(state)
                _save_checkpoint(
                    checkpoint, Z=np.asarray(Z), n_state=len(leaves), iteration=it,
                    hist_loss=np.asarray(hist_loss), hist_z=np.asarray(hist_z), done_at=done_at,
                    elapsed=elapsed0 + time.perf_counter() - t0, fingerprint=fingerprint,
                    **{f"s{k}": leaf for k, leaf in enumerate(leaves)})
            bar.update(it, float(np.nanmin(hist_loss[-1])), int(np.sum(done_at >= 0)), n)
            if callback is not None:
                callback(it, np.asarray(Z), hist_loss[-1])
    finally:
        bar.close()
    return {"Z": np.asarray(Z), "loss": hist_loss[-1], "hist_loss": np.asarray(hist_loss),
            "hist_z": np.asarray(hist_z), "done_at": done_at, "iterations": it,
            "elapsed": elapsed0 + time.perf_counter() - t0, "resumed": resumed, "resumed_at": it0}


# --- statistics --------------------------------------------------------------------------------------
def covariance(J: np.ndarray, r: np.ndarray) -> dict:
    """Gauss–Newton covariance with the residual variance, and the SVD of J."""
    m, P = J.shape
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    dof = max(m - P, 1)
    s2 = float(r @ r) / dof
    tol = s[0] * 1e-13 if s.size else 0.0
    inv = np.where(s > tol, 1.0 / np.where(s > tol, s, 1.0) ** 2, np.inf)
    cov = (Vt.T * np.where(np.isfinite(inv), inv, 0.0)) @ Vt * s2
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    std = np.where(np.any(~np.isfinite(inv)[None, :] & (np.abs(Vt.T) > 1e-8), axis=1), np.inf, std)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    np.fill_diagonal(corr, 1.0)
    return {"cov": cov, "std": std, "corr": corr, "sigma2": s2, "s": s, "Vt": Vt}


def identifiability(names: Sequence[str], groups, stats: dict, rel_std_max: float = REL_STD_MAX,
                    p0: Params | None = None) -> tuple[list[str], list[dict]]:
    s, Vt, std = stats["s"], stats["Vt"], stats["std"]
    sig = math.sqrt(stats["sigma2"])
    identifiable = [n for n, e in zip(names, std) if e < rel_std_max]
    unid: list[dict] = []
    covered: set[str] = set()
    for i in range(len(s) - 1, -1, -1):
        dir_std = sig / s[i] if s[i] > 0 else math.inf
        if dir_std <= rel_std_max:
            continue
        v = Vt[i]
        big = [k for k in np.argsort(-np.abs(v)) if abs(v[k]) >= 0.3] or [int(np.argmax(np.abs(v)))]
        comp = " ".join(f"{v[k]:+.2f}·log({names[k]})" for k in big)
        unid.append({
            "names": [names[k] for k in big],
            "reason": (f"the data determine this direction only to {100 * min(dir_std, 1e9):.3g} % "
                       f"(singular value {s[i] / s[0]:.2e} of the largest): {comp} cannot be told "
                       "apart from the others"),
            "singular_value_ratio": float(s[i] / s[0]),
        })
        covered.update(names[k] for k in big)
    for n, e in zip(names, std):
        if e >= rel_std_max and n not in covered:
            unid.append({"names": [n], "reason": f"poorly determined: relative std {100 * e:.3g} % "
                                                 f"> {100 * rel_std_max:g} %"})
    for g in groups:
        if len(g) > 1:
            share = ""
            if p0 is not None:
                vals = [float(getattr(p0, n)) for n in g]
                share = " (split fixed at the initial ratio " + ":".join(f"{v / sum(vals):.3g}" for v in vals) + ")"
            unid.append({"names": list(g),
                         "reason": f"{' and '.join(g)} enter the equations of motion only as the sum "
                                   f"{' + '.join(g)}; estimated as one base parameter{share}"})
    return identifiable, unid


def relative_errors(sim: np.ndarray, meas: np.ndarray, signals: Sequence[str]) -> dict:
    """100·‖ŷ − y‖/‖y − ȳ‖ per signal (normalized by the signal's variation, not its offset)."""
    out = {}
    for k, c in enumerate(signals):
        y = meas[:, k]
        den = np.linalg.norm(y - y.mean())
        out[c] = float(100 * np.linalg.norm(sim[:, k] - y) / den) if den > 0 else float("nan")
    return out


# --- the whole thing ---------------------------------------------------------------------------------
def identify(rec_path: str | os.PathLike, *, estimate=None, init: str | os.PathLike | Params | None = None,
             preset_name: str = "thesis_tables", model: str = "lagrange", out: str | os.PathLike | None = None,
             plot: str | os.PathLike | None = None, resume: bool = False, n_starts: int = 4,
             spread: float = 1.5, seed: int = 0, optimizer: str = "lm", max_iter: int = DEFAULT_MAX_ITER,
             rtol: float = 1e-6, atol: float = 1e-8, sim_rtol: float = SIM_RTOL, sim_atol: float = SIM_ATOL,
             lr: float = 0.05, progress: bool = True, checkpoint: str | os.PathLike | None = None,
             callback: Callable | None = None) -> dict:
    """Identify ``estimate`` from the recording; write RESULT.json atomically; return it."""
    t_start = time.perf_counter()
    rec = load_recording(rec_path)
    if isinstance(init, Params):
        p0 = init
    elif init is not None:
        p0 = load_params(init, base=preset_name)
    else:
        p0 = preset(preset_name)
    groups = parse_estimate(estimate)
    prob = Problem(rec, p0, groups, model=model, rtol=sim_rtol, atol=sim_atol)
    if out is not None:
        outp = Path(out)
        for q in (rec.path, rec.sidecar) + ((Path(init),) if isinstance(init, (str, os.PathLike)) else ()):
            if q is not None and Path(q).exists() and outp.resolve() == Path(q).resolve():
                raise DataError(f"{outp}: refusing to overwrite an input file")
    ck = Path(checkpoint) if checkpoint is not None else (
        Path(str(out) + ".ckpt.npz") if out is not None else None)
    Z0 = start_points(prob.P, n_starts, spread, seed)
    fp = prob.fingerprint(extra=(optimizer, n_starts, spread, seed, rtol, atol, lr, Z0.tolist()))
    run = _run(prob, Z0, optimizer=optimizer, max_iter=max_iter, rtol=rtol, atol=atol, lr=lr,
               checkpoint=ck, resume=resume, progress=progress, callback=callback, fingerprint=fp)
    result = finish(prob, run, Z0, optimizer=optimizer, t_start=t_start)
    if out is not None:
        atomic_write_text(out, json.dumps(result, indent=2) + "\n")
        if ck is not None and ck.exists():
            ck.unlink()
    if plot is not None:
        plot_identification(plot, prob, run, result)
    return result


def finish(prob: Problem, run: dict, Z0: np.ndarray, *, optimizer: str, t_start: float) -> dict:
    final = np.asarray(run["loss"], float)
    final = np.where(np.isfinite(final), final, np.inf)
    best = int(np.argmin(final))
    z = run["Z"][best]
    J = prob.jacobian(z)
    sim, ok = prob.sim(z)
    sim = np.asarray(sim)[:, prob.idx]
    r = ((sim - prob.meas) / prob.sigma).ravel()
    st = covariance(J, r)
    ident, unid = identifiability(prob.names, prob.groups, st, p0=prob.p0)
    vals = prob.values(z)
    params: dict = {}
    groups: dict = {}
    for k, (g, name) in enumerate(zip(prob.groups, prob.names)):
        rel = float(st["std"][k])
        groups[name] = {"value": float(vals[k]), "std": _f(vals[k] * rel), "initial": float(prob.g0[k]),
                        "rel_std_pct": _f(100 * rel), "members": list(g)}
        for n in g:
            v0 = float(getattr(prob.p0, n))
            share = v0 / prob.g0[k]
            params[n] = {"value": float(vals[k] * share), "std": _f(vals[k] * share * rel),
                         "initial": v0, "group": name, "share": float(share)}
    default = preset("thesis_tables")
    fixed = {n: float(getattr(prob.p0, n)) for n in PARAM_NAMES
             if n not in params and float(getattr(prob.p0, n)) != float(getattr(default, n))}
    for n, v in fixed.items():
        params[n] = {"value": v, "std": None, "initial": v, "fixed": True}
    done_at = run["done_at"]
    starts = [{"start": i, "initial_scale": [float(x) for x in np.exp(Z0[i])], "final_cost": _f(final[i]),
               "converged": bool(done_at[i] >= 0), "iterations": int(done_at[i]) if done_at[i] >= 0 else run["iterations"],
               "values": [float(x) for x in prob.values(run["Z"][i])]}
              for i in range(Z0.shape[0])]
    return {
        "recording": str(prob.rec.path), "recording_fingerprint": prob.rec.fingerprint(),
        "model": prob.model_name, "optimizer": optimizer,
        "signals": list(prob.signals), "n_residuals": prob.m,
        "estimated": prob.names,
        "parameters": params,
        "groups": groups,
        "correlation": {"names": prob.names, "matrix": np.round(st["corr"], 6).tolist()},
        "identifiable": ident,
        "unidentifiable": unid,
        "singular_values": (st["s"] / st["s"][0]).tolist(),
        "fit": {"rel_err_pct": relative_errors(sim, prob.meas, prob.signals),
                "cost": _f(0.5 * float(r @ r)), "sigma_hat": math.sqrt(st["sigma2"]),
                "simulation_ok": bool(ok)},
        "converged": bool(done_at[best] >= 0),
        "iterations": int(done_at[best]) if done_at[best] >= 0 else int(run["iterations"]),
        "best_start": best,
        "starts": starts,
        "resumed_from_iteration": int(run["resumed_at"]) if run["resumed"] else None,
        "optimizer_wall_time_s": float(run["elapsed"]),
        "wall_time_s": float(time.perf_counter() - t_start),
    }


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


# --- validation -----------------------------------------------------------------------------------------
def validate(rec_path, params_path, *, preset_name: str = "thesis_tables", model: str = "lagrange",
             plot=None) -> dict:
    """Simulate the recording's closed loop with ``params_path`` and compare with the measurements."""
    rec = load_recording(rec_path)
    p = load_params(params_path, base=preset_name)
    prob = Problem(rec, p, [("Jmb",)], model=model)
    sim, ok = prob.sim(jnp.zeros(1))
    if not bool(ok):
        raise RuntimeError(f"{rec_path}: the closed-loop simulation with {params_path} failed")
    sim = np.asarray(sim)[:, prob.idx]
    errs = relative_errors(sim, prob.meas, prob.signals)
    if plot is not None:
        _plot_signals(plot, prob, sim, title=f"validate {Path(rec_path).name} with {Path(params_path).name}")
    return {"recording": str(rec_path), "params": str(params_path), "model": model,
            "rel_err_pct": errs, "n_samples": rec.n}


# --- plots -----------------------------------------------------------------------------------------------
_UNITS = {"theta_mb": "rad", "theta_mh": "rad", "theta_mv": "rad", "theta": "rad", "r": "m",
          "z": "m", "u_b": "V", "u_h": "V", "u_v": "V"}


def _plot_signals(path, prob: Problem, sim: np.ndarray, title: str = "", extra=None):
    plt = pyplot()
    n = len(prob.signals)
    rows = 2 * math.ceil(n / 3) + (2 if extra else 0)
    fig = plt.figure(figsize=(14, 2.1 * rows))
    gs = fig.add_gridspec(rows, 3)
    t = prob.rec.t
    for k, c in enumerate(prob.signals):
        row, col = 2 * (k // 3), k % 3
        ax = fig.add_subplot(gs[row, col])
        ax.plot(t, prob.meas[:, k], "k", lw=1.0, label="measured")
        ax.plot(t, sim[:, k], "r--", lw=0.9, label="simulated")
        ax.set_ylabel(f"{c} [{_UNITS[c]}]")
        if k == 0:
            ax.legend(fontsize=7)
        ax2 = fig.add_subplot(gs[row + 1, col])
        ax2.plot(t, sim[:, k] - prob.meas[:, k], "b", lw=0.6)
        ax2.set_ylabel(f"residual [{_UNITS[c]}]", fontsize=8)
    if extra:
        extra(fig, gs, rows)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def plot_identification(path, prob: Problem, run: dict, result: dict):
    z = run["Z"][result["best_start"]]
    sim, _ = prob.sim(z)
    sim = np.asarray(sim)[:, prob.idx]

    def extra(fig, gs, rows):
        ax = fig.add_subplot(gs[rows - 2:, 0])
        hl = run["hist_loss"]
        for i in range(hl.shape[1]):
            ax.semilogy(np.maximum(hl[:, i], 1e-300), lw=1)
        ax.set_xlabel("iteration")
        ax.set_ylabel("cost ½‖r‖²")
        ax.set_title("convergence (every start)", fontsize=9)
        ax = fig.add_subplot(gs[rows - 2:, 1])
        hz = run["hist_z"][:, result["best_start"], :]
        vals = prob.g0[None, :] * np.exp(hz)
        for k in range(vals.shape[1]):
            ax.semilogy(vals[:, k] / vals[-1, k], lw=0.8)
        ax.set_xlabel("iteration")
        ax.set_ylabel("value / final value")
        ax.set_title("parameter convergence (best start)", fontsize=9)
        ax = fig.add_subplot(gs[rows - 2:, 2])
        c = np.asarray(result["correlation"]["matrix"])
        im = ax.imshow(c, vmin=-1, vmax=1, cmap="RdBu_r")
        ax.set_xticks(range(len(prob.names)))
        ax.set_xticklabels(prob.names, rotation=90, fontsize=5)
        ax.set_yticks(range(len(prob.names)))
        ax.set_yticklabels(prob.names, fontsize=5)
        ax.set_title("correlation", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046)

    _plot_signals(path, prob, sim, title=f"identify {Path(prob.rec.path).name}", extra=extra)


# --- the shipped demo --------------------------------------------------------------------------------------
DATA_DIR = Path(__file__).resolve().parent.parent / "data"
SHIPPED = DATA_DIR / "robotau_synthetic_01.csv"
SHIPPED_TRUTH = DATA_DIR / "robotau_synthetic_01_true_params.json"


def demo(out_dir, *, quick: bool = True) -> dict:
    """Identify the shipped synthetic recording; write ``identify_result.json`` and
    ``identify.png`` into ``out_dir``; return a summary with estimate/truth per identifiable group.

    ``quick=True``: one start from a guess off by up to a factor 2 in every base parameter
    (truth × exp(U(−ln 2, ln 2)), numpy seed 0: the same draw every time), at most 40
    iterations: about 4 minutes on 2 cores. ``quick=False``: from the thesis's own guesses
    (damping 100–450× too high), 4 starts, up to 150 iterations: much longer.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res_path = out_dir / "identify_result.json"
    fig_path = out_dir / "identify.png"
    truth_p = load_params(SHIPPED_TRUTH)
    if quick:
        rng = np.random.default_rng(0)
        f = np.exp(rng.uniform(-math.log(2.0), math.log(2.0), len(BASE_GROUPS_UNKNOWN)))
        init = truth_p.replace(**{n: getattr(truth_p, n) * fk for g, fk in zip(BASE_GROUPS_UNKNOWN, f)
                                  for n in g})
        res = identify(SHIPPED, estimate="unknown", init=init, out=res_path, plot=fig_path,
                       n_starts=1, max_iter=40, progress=True)
    else:
        res = identify(SHIPPED, estimate="unknown", out=res_path, plot=fig_path, n_starts=4,
                       max_iter=150, progress=True)
    ratio = {}
    for name in res["identifiable"]:
        g = res["groups"][name]
        true = sum(float(getattr(truth_p, n)) for n in g["members"])
        ratio[name] = g["value"] / true
    return {"result": str(res_path), "plot": str(fig_path), "quick": quick,
            "identifiable": res["identifiable"],
            "unidentifiable": [u["names"] for u in res["unidentifiable"]],
            "estimate_over_truth": ratio,
            "rel_std_pct": {n: res["groups"][n]["rel_std_pct"] for n in res["identifiable"]},
            "fit_rel_err_pct": res["fit"]["rel_err_pct"], "sigma_hat": res["fit"]["sigma_hat"],
            "converged": res["converged"], "iterations": res["iterations"],
            "wall_time_s": res["wall_time_s"]}
