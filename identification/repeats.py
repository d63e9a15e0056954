r"""The experiment repeated in simulation: what the encoders' quantization inside the loop does
to the estimates.

A controller that reads quantized encoders feeds their quantization error back: the voltage
it computes, and so the arm's motion, depend on where each reading fell within its count, and
the error of the next reading depends on that motion. Two runs of the same experiment on the
same arm differ only in where the encoders' zeros fall within a count, and over such runs the
quantization error at a given instant does not average to zero: it has a pattern that follows
the experiment. The Gauss–Newton covariance, which treats the errors as independent of
everything, then misses a bias of the estimates and understates their spread, most on the
groups the quantization error moves most (measured in docs/experiment_design.md).

:func:`simulated_repeats` measures both at the estimate p̂, as a parametric bootstrap: ``n``
repeats of the recorded experiment (the drive's discrete loop of
:func:`~identification.replay.closed_loop_fixed` at p̂, on encoders quantized to the sidecar's
resolutions with their zeros drawn uniformly within a count; the voltages logged with the
ADC's noise), each replayed on its own encoders exactly as the recording is (which gives the
repeat's own outputs back: :func:`repeat_residuals`), and the
linearised estimate error of each,

    δ_s = −J⁺ r_s,        J = ∂r/∂z at the estimate,

gives the estimator's bias ``b = mean δ_s`` and its covariance ``cov δ_s`` at p̂ (the bias and
the spread vary slowly with the parameters: at p̂ they are those at the truth).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .recording import LINK_COLS, MOTOR_COLS, U_COLS
from .parallel import run_all
from .replay import closed_loop_fixed, encoder_reading

N_REPEATS = 64
BATCH = 8            # repeats vmapped together (small loops run faster batched than one by one);
                     # the batches run side by side (identification.parallel)
# the bias is removed along the directions the data determine to this relative σ (log units)
# or better; beyond it the linearised δ_s say little. The directions of a shaft's damping c2
# against its motor's cm + c1 lie at 0.05–0.3 and carry the largest bias: cut at 0.1, it stayed
# in wherever such a direction fell just above (a motor's damping 4.5σ off), and over recordings
# at two truths the estimates' RMS error was 1.24σ against 1.00σ cut at 0.3
# (benchmarks/bias_directions.py, docs/experiment_design.md)
BIAS_DIRECTIONS_STD = 0.3


def simulated_repeats(prob, z: np.ndarray, J: np.ndarray, *, n: int = N_REPEATS,
                      seed: int = 0) -> dict:
    """Bias and covariance of the log-group estimates of ``prob`` (an
    :class:`identification.identify.Problem` replayed on its recorded encoders) at ``z``, from
    ``n`` simulated repeats of its experiment: ``{"bias": (P,), "cov": (P, P), "n": n}``, in the
    units of ``z`` (log group values), for the noise the sidecar states (scale ``cov`` by σ̂²
    where the residuals say more)."""
    return linearised_errors([repeat_residuals(prob, z, n=n, seed=seed)], J)


def linearised_errors(residuals: list[np.ndarray], J: np.ndarray) -> dict:
    """The linearised estimate errors δ_s = −J⁺ r_s of repeats whose residuals are ``residuals``
    (one ``(n, m_k)`` array per recording, the recordings' residuals stacked in the order of
    J's rows, independent from one recording to the next): their mean and covariance,
    ``{"bias", "cov", "n"}``."""
    pinv = np.linalg.pinv(J, rcond=1e-13)
    d, row = 0.0, 0
    for R in residuals:
        d = d - R @ pinv[:, row:row + R.shape[1]].T
        row += R.shape[1]
    if row != J.shape[0]:
        raise ValueError(f"linearised_errors: {row} residuals for a Jacobian of {J.shape[0]} rows")
    return {"bias": d.mean(axis=0), "cov": np.cov(d, rowvar=False), "n": int(d.shape[0])}


def repeat_run(prob) -> Callable:
    """One repeat of ``prob``'s experiment (an :class:`identification.identify.Problem`
    replayed on its recorded encoders): ``run(p, offsets, key) -> (y, meas, ok)``, the drive's
    discrete loop at ``p`` on encoders quantized to the resolutions the residuals' σ = q/√12
    state, each encoder's zero at ``offsets`` (6,: motor then link encoders, in counts) within
    a count; ``y`` (n, 9) its outputs, ``meas`` (n, 9) what its sensors record (the encoders'
    readings, the voltages with the ADC's noise drawn from ``key``)."""
    if not prob.measured_feedback:
        raise ValueError("simulated_repeats: only a replay on the recorded encoders (a sampled-data "
                         "controller that runs once per sample) has its quantization inside the loop")
    q = {c: s * math.sqrt(12.0) for c, s in zip(prob.signals, prob.sigma) if c not in U_COLS}
    qm = jnp.asarray([q[c] for c in MOTOR_COLS])
    links = [c for c in LINK_COLS if c in prob.signals]
    ql = jnp.asarray([q[c] for c in links])
    li = jnp.asarray([3 + LINK_COLS.index(c) for c in links], dtype=int)
    ui = jnp.asarray([6 + U_COLS.index(c) for c in U_COLS if c in prob.signals], dtype=int)
    su = jnp.asarray([s for c, s in zip(prob.signals, prob.sigma) if c in U_COLS])
    free = dataclasses.replace(prob.setup, measured=None)

    def run(p, offsets, key):
        offm, offl = offsets[:3] * qm, offsets[3:3 + len(links)] * ql
        y, ok = closed_loop_fixed(prob.model, p, free, n_sub=prob.n_sub, quantum=(qm, offm))
        meas = y.at[:, :3].set(encoder_reading(y[:, :3], qm, offm))
        meas = meas.at[:, li].set(encoder_reading(y[:, li], ql, offl))
        meas = meas.at[:, ui].add(su * jax.random.normal(key, (y.shape[0], ui.shape[0])))
        return y, meas, ok
    return run


def repeat_residuals(prob, z: np.ndarray, *, n: int = N_REPEATS, seed: int = 0) -> np.ndarray:
    """The noise-scaled residuals ``(n, m)`` of ``prob``'s model at ``z`` against ``n`` simulated
    repeats of its experiment at ``z`` (:func:`repeat_run`), each as its replay on its own
    quantized encoders gives them.

    That replay is the repeat's own run: its controller reads the readings the repeat's
    controller read, so the same parameters and steps drive the same arm, and its outputs are
    the repeat's ``y`` (to rounding: 1e-7 σ on a 30 s, 1 kHz recording). So the residuals are
    ``y`` against what the sensors recorded, without a second simulation."""
    run = repeat_run(prob)

    @jax.jit
    @functools.partial(jax.vmap, in_axes=(None, 0, 0))
    def residual(p, offsets, key):
        y, meas, ok = run(p, offsets, key)
        return prob.weighted(y, meas[:, prob.idx]), ok

    return batched_repeats(residual, prob.params(jnp.asarray(z)), n=n, seed=seed)


def repeat_draws(n: int, seed: int) -> tuple[jax.Array, jax.Array]:
    """The encoder zeros ``(m, 6)`` (in counts) and noise keys ``(m,)`` of repeats 0 … m−1
    (``m``: ``n`` rounded up to whole batches), the same for every ``n`` up to ``m``."""
    m = -(-n // BATCH) * BATCH
    return (jnp.asarray(np.random.default_rng([seed, 11]).uniform(size=(m, 6))),
            jax.random.split(jax.random.PRNGKey(seed), m))


def batched_repeats(residual: Callable, p, *, n: int, seed: int) -> np.ndarray:
    """``residual(p, offsets, keys) -> (r, ok)`` (batched over the repeats) of ``n`` repeats
    drawn by :func:`repeat_draws`, in batches of :data:`BATCH` side by side: ``(n, residuals)``."""
    offsets, keys = repeat_draws(n, seed)
    out = run_all(lambda s: residual(p, offsets[s:s + BATCH], keys[s:s + BATCH]),
                  range(0, offsets.shape[0], BATCH))
    if not all(bool(np.all(ok)) for _, ok in out):
        raise RuntimeError("simulated repeats: the closed loop fails at the estimate")
    return np.concatenate([np.asarray(r) for r, _ in out])[:n]


def corrected(z: np.ndarray, stats: dict, rep: dict, *,
              directions_std: float = BIAS_DIRECTIONS_STD) -> tuple[np.ndarray, np.ndarray]:
    """The estimate less the repeats' bias, and its relative σ.

    The bias is removed only along the directions the data determine (right singular vectors
    of J whose σ is at most ``directions_std``, :data:`BIAS_DIRECTIONS_STD`): in the others the linearisation
    means little and the bias estimate is mostly the repeats' own scatter. σ: the repeats'
    spread, scaled by σ̂ like the Gauss–Newton covariance and widened by the bias estimate's
    own uncertainty (cov/n); infinite where the Gauss–Newton σ is (a direction the data do
    not see)."""
    s, Vt, s2 = stats["s"], stats["Vt"], stats["sigma2"]
    with np.errstate(divide="ignore"):
        det = math.sqrt(s2) / np.where(s > 0, s, np.nan) <= directions_std
    V = Vt[det].T
    b = V @ (V.T @ rep["bias"])
    std = np.sqrt(np.maximum(np.diag(rep["cov"]), 0.0) * s2 * (1.0 + 1.0 / rep["n"]))
    return z - b, np.where(np.isfinite(stats["std"]), std, np.inf)
