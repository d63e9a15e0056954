r"""Starts that put a drive's belt mode where the recording shows it.

Over a window of many cycles of a lightly damped belt mode, output error is a narrow dip in
that mode's frequency: a model whose mode is ten percent off explains the oscillation no
better than one without it, so the fit from there moves the mode out of the way (a motor
inertia far below the truth's puts it far above its frequency) and stops, and starts
drawn at random in ×[1/3, 3] rarely land in the dip. The recording says where the mode is:
the drive's residuals at its best fit are dominated by the oscillation the model misses, and
the peak of their spectrum is its frequency f*.

From a fit of that drive, each oscillatory mode of the model that belongs to the drive (one
that the drive's groups move) is moved to f* along the shortest path in the drive's log
groups z_d: Newton steps on the tracked mode's log-frequency,

    Δz_d = g · Δ / |g|²,   g = ∂ log f/∂z_d (finite differences),   Δ = log(f*/f) capped,

the minimum-norm change that moves log f by Δ; or (:meth:`ModePlacer.place_split`) by the
split of the drive's motor-side and intermediate-shaft inertia alone, their sum and the
stiffnesses kept (the minimum-norm path moves the first belt's stiffness too, and with it the
belt's stretch under the load, which the slow motion shows). The modes tracked are the
eigenvalues of the linearised closed loop at the starting equilibrium (as
:func:`identification.replay.oscillatory_modes_hz`) that the moved groups move: another
drive's mode, which the tracked one may cross, is not followed. The results are fitted like
any other start.

The residual's peak is the excitation line the missed mode amplifies most, near the mode but
not necessarily at it, so the split places the mode at several offsets from it
(:data:`identification.window_starts.SPLIT_TARGETS`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .replay import closed_loop_jacobian

MIN_CYCLES = 10        # a mode that makes fewer cycles in the window has a basin the starts' spread covers
STEP_LOG = 0.3         # largest change of log f per Newton step (the path has to track one mode)
TOL_LOG = 0.002        # placed: within 0.2 % of f*
MAX_STEPS = 25
FD_STEP = 0.01         # finite-difference step in log group value
OWN_MODE = 0.05        # |∂ log f/∂z_d| above which a mode belongs to the drive
MAX_LOCAL_STEP = 2.0   # largest change of a local coordinate per step (a log group, or the split's logit)


def residual_peak_hz(r, sample_rate: float, min_hz: float) -> float | None:
    """The frequency [Hz] of the largest peak above ``min_hz`` (and below Nyquist) of the summed
    power spectra of the residual signals ``r`` (n, S) (Hann window, zero-padded eight times);
    None where the window is too short to have one."""
    r = np.asarray(r, float)
    n = r.shape[0]
    if n < 8:
        return None
    x = (r - r.mean(axis=0)) * np.hanning(n)[:, None]
    power = np.sum(np.abs(np.fft.rfft(x, 8 * n, axis=0)) ** 2, axis=1)
    f = np.fft.rfftfreq(8 * n, 1.0 / sample_rate)
    band = (f >= min_hz) & (f < 0.5 * sample_rate)
    if not np.any(band):
        return None
    return float(f[band][np.argmax(power[band])])


class ModePlacer:
    """Oscillatory modes of ``problem``'s linearised loop as a function of its log groups, and
    the placement of one of them (see the module)."""

    def __init__(self, problem):
        model, setup = problem.model, problem.setup
        self._jac = jax.jit(jax.vmap(lambda z: closed_loop_jacobian(model, problem.params(z), setup)))

    def modes_hz(self, Z) -> list[np.ndarray]:
        """Each row of ``Z``'s oscillatory modes [Hz] (|Im λ| > 0.1·|Re λ|, one per pair), ascending."""
        out = []
        for a in np.asarray(self._jac(jnp.asarray(Z, dtype=jnp.float64))):
            if not np.all(np.isfinite(a)):
                out.append(np.zeros(0))
                continue
            lam = np.linalg.eigvals(a)
            out.append(np.sort(np.abs(lam[lam.imag > 0.1 * np.abs(lam.real)])) / (2 * np.pi))
        return out

    def _sensitivities(self, Z):
        """``(modes, g)``: the modes at ``Z[0]`` and, for each, ∂ log f/∂w_q by the nearest mode
        of each point ``Z[q + 1]`` = the base moved by :data:`FD_STEP` in local coordinate q;
        g None where a point has no oscillatory mode."""
        M = self.modes_hz(Z)
        g = np.zeros((len(M[0]), len(M) - 1))
        for q, Mq in enumerate(M[1:]):
            if not len(Mq):
                return M[0], None
            for j, f in enumerate(M[0]):
                g[j, q] = (math.log(Mq[np.argmin(np.abs(np.log(Mq / f)))]) - math.log(f)) / FD_STEP
        return M[0], g

    @staticmethod
    def _groups(z, idx):
        """Local coordinates: the log groups ``idx`` moved from ``z``."""
        z = np.asarray(z, float)

        def at(W):
            Z = np.tile(z, (len(W), 1))
            Z[:, idx] += W
            return Z
        return at, len(idx)

    @staticmethod
    def _split(z, i1: int, i2: int, g0):
        """Local coordinate: the logit of the share of groups ``i1`` and ``i2``'s summed inertia
        that ``i1`` holds, moved from ``z``'s (the sum kept)."""
        z = np.asarray(z, float)
        a, b = g0[i1] * math.exp(z[i1]), g0[i2] * math.exp(z[i2])
        total, u0 = a + b, math.log(a / b)

        def at(W):
            Z = np.tile(z, (len(W), 1))
            share = 1.0 / (1.0 + np.exp(-(u0 + np.asarray(W)[:, 0])))
            Z[:, i1] = np.log(share * total / g0[i1])
            Z[:, i2] = np.log((1.0 - share) * total / g0[i2])
            return Z
        return at, 1

    def own_modes(self, z, idx) -> np.ndarray:
        """The modes [Hz] at ``z`` that the groups ``idx`` move."""
        at, k = self._groups(z, idx)
        M, g = self._sensitivities(at(np.vstack([np.zeros(k), FD_STEP * np.eye(k)])))
        if g is None or not len(M):
            return np.zeros(0)
        return M[np.linalg.norm(g, axis=1) > OWN_MODE]

    def place(self, z, idx, f_from: float, target: float) -> np.ndarray | None:
        """``z`` with the groups ``idx`` changed so that its mode at ``f_from`` [Hz] sits at
        ``target``; None where the mode cannot be followed there (it stops oscillating, or
        stops moving)."""
        return self._track(*self._groups(z, idx), f_from, target)

    def place_split(self, z, i1: int, i2: int, g0, f_from: float, target: float) -> np.ndarray | None:
        """``z`` with the inertia of groups ``i1`` and ``i2`` (initial values ``g0``) split anew,
        their sum kept, so that its mode at ``f_from`` [Hz] sits at ``target``; None where no
        split puts it there. Unlike :meth:`place`, the stiffnesses stay as they are (and with
        them the belts' stretch under a load, which the slow motion shows)."""
        return self._track(*self._split(z, i1, i2, g0), f_from, target)

    def _track(self, at, k: int, f_from: float, target: float) -> np.ndarray | None:
        """Newton steps in the local coordinates w (``at(W)``: the points of rows W) that move
        the mode tracked from ``f_from`` to ``target``: the point, or None."""
        w = np.zeros(k)
        f = f_from
        for _ in range(MAX_STEPS):
            Z = at(w + np.vstack([np.zeros(k), FD_STEP * np.eye(k)]))
            M, g = self._sensitivities(Z)
            if g is None or not len(M):
                return None
            own = np.linalg.norm(g, axis=1) > OWN_MODE    # another drive's modes may be crossed
            if not np.any(own):
                return None
            j = int(np.argmin(np.where(own, np.abs(np.log(M / f)), np.inf)))
            if abs(math.log(M[j] / f)) > 0.5 * STEP_LOG:     # lost it
                return None
            f, gj = float(M[j]), g[j]
            err = math.log(target / f)
            if abs(err) <= TOL_LOG:
                return Z[0]
            step = float(np.clip(err, -STEP_LOG, STEP_LOG))
            dw = gj * step / (gj @ gj)
            scale = min(1.0, MAX_LOCAL_STEP / float(np.max(np.abs(dw))))
            w = w + scale * dw
            f *= math.exp(scale * step)
        return None


__all__ = ["MIN_CYCLES", "ModePlacer", "residual_peak_hz"]
