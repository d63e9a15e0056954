r"""Reverse-mode derivative of an adaptive Tsit5 solve, written out step by step.

diffrax's ``RecursiveCheckpointAdjoint`` differentiates the solver's while loop with JAX's
own reverse mode: every primitive of every Runge–Kutta step (stage buffer, error
estimate, step-size controller, dense output) is transposed, and on a small vector field
such as ours the per-kernel cost of that makes one gradient ~12 forward runs
(docs/gradient_profile.md). This module computes the same derivative, the exact
derivative of the discrete solution on the step sequence the forward solve took (diffrax
too stops gradients through the step-size controller), by hand:

Forward: the solve as usual, also storing the state at every accepted step (one
``ny``-vector per step: memory of the order of ``2 × max_steps × ny`` doubles, fixed by
``max_steps`` and independent of the run length; 18 MB for the bench's 21 states and
max_steps = 50 000, against diffrax's O(√max_steps) checkpoints, 0.7 MB).

Backward, step n = N−1 … 0, with λ = ∂L/∂y_{n+1} and F_i = f(t_n + c_i·h, Y_i) the stages
(Y_i = y_n + h·Σ_j a_ij·F_j, y_{n+1} = y_n + h·Σ_i b_i·F_i):

    F̄_i = h·b_i·λ + (dense-output terms of the samples inside the step)
    for i = 6 … 1:   Ȳ_i = (∂f/∂y)ᵀ(Y_i)·F̄_i;   F̄_j += h·a_ij·Ȳ_i  (j < i)
    λ ← λ + Σ_i Ȳ_i + Σ (samples in the step)

A sample at ``t = t_n + θh`` is ``y_n + h·Σ_i b_i(θ)·F_i`` (Tsit5's 5th-order dense output,
i = 1 … 7, F_7 = f(t_{n+1}, y_{n+1}), which is the next step's F_1: its cotangent is added
there). The stages are recomputed from the stored y_n; the state part of each stage's
VJP is taken at once, the parameter part ``Σ (∂f/∂θ)ᵀ·F̄_i`` is deferred and taken for
``BLOCK`` steps at a time by one vmapped VJP, so that the parameter leaves' cotangents are
summed once per block instead of six times per step.

Restrictions (``simulate`` falls back to diffrax's adjoint otherwise): Tsit5, and no
derivative with respect to the times. Inputs with jumps (zero-order hold) are handled: the
stages are evaluated where diffrax evaluated them (it ends a step just before a jump and
restarts just after it), and F_7, taken before a jump, gets its own VJP instead of sharing
the next step's F_1 (one VJP more per step).
"""

from __future__ import annotations

import abc

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

_TAB = diffrax.Tsit5.tableau
_A = [np.asarray(r, dtype=float) for r in _TAB.a_lower]      # rows of stages 2..7
_B = np.asarray(_TAB.b_sol, dtype=float)[:6]
_C = np.concatenate([[0.0], np.asarray(_TAB.c, dtype=float)])  # stage times, 7


def _dense_weights(theta):
    """Tsit5's dense-output weights b_i(θ), i = 1..7, from diffrax's own interpolation.

    Its ``y0 + Σ_i b_i(θ)·k_i`` with y0 = 0 and k = I reads the weights off directly.
    """
    interp = diffrax.Tsit5.interpolation_cls(t0=0.0, t1=1.0, y0=jnp.zeros(7), y1=jnp.zeros(7),
                                             k=jnp.eye(7))
    return jax.vmap(interp.evaluate)(theta).T


BLOCK = 128   # steps whose parameter cotangents are taken together (32 to 512 measured alike)


class AbstractAdjoint(eqx.Module):
    """How :func:`robotau_jax.simulate.simulate` solves, and so how ``jax.grad`` differentiates.

    ``solve`` returns ``(ys, result, num_steps)``: the states at ``ts`` (a pytree like
    ``state0`` with a leading time axis), diffrax's result code and the number of steps.
    """

    @abc.abstractmethod
    def solve(self, field, args, state0, ts, solver, stepsize_controller, *, dt0,
              max_steps: int):
        """Solve ``d state/dt = field(t, state, args)`` from ``ts[0]``, saved at ``ts``."""


class DiscreteAdjoint(AbstractAdjoint):
    """Reverse mode written out for Tsit5 (:func:`solve`): simulate's default for Tsit5."""

    def solve(self, field, args, state0, ts, solver, stepsize_controller, *, dt0, max_steps):
        if not isinstance(solver, diffrax.Tsit5):
            raise ValueError(f"simulate: DiscreteAdjoint needs the Tsit5 solver, got {type(solver).__name__}")
        return solve(field, args, state0, ts, stepsize_controller, dt0=dt0, max_steps=max_steps)


class DiffraxAdjoint(AbstractAdjoint):
    """One of diffrax's adjoints (``RecursiveCheckpointAdjoint``, ``ForwardMode`` for
    ``jax.jacfwd``, ...) around ``diffeqsolve``."""

    adjoint: diffrax.AbstractAdjoint = diffrax.RecursiveCheckpointAdjoint()

    def solve(self, field, args, state0, ts, solver, stepsize_controller, *, dt0, max_steps):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field), solver, t0=ts[0], t1=ts[-1], dt0=dt0, y0=state0, args=args,
            saveat=diffrax.SaveAt(ts=ts), stepsize_controller=stepsize_controller,
            adjoint=self.adjoint, max_steps=max_steps, throw=False)
        return sol.ys, sol.result, sol.stats["num_steps"]


def default_adjoint(solver: diffrax.AbstractSolver) -> AbstractAdjoint:
    """:class:`DiscreteAdjoint` for Tsit5 (the same derivative as diffrax's
    ``RecursiveCheckpointAdjoint``, several times cheaper), diffrax's otherwise."""
    return DiscreteAdjoint() if isinstance(solver, diffrax.Tsit5) else DiffraxAdjoint()


def solve(field, args, state0, ts, stepsize_controller, *, dt0, max_steps: int):
    """Tsit5 solve of ``field(t, state, args)`` saved at ``ts``, reverse-differentiable by hand.

    Returns ``(ys, result, num_steps)`` like the parts of a diffrax solution that
    ``simulate`` uses (``ys`` a pytree like ``state0`` with a leading time axis).
    ``stepsize_controller`` must not depend on the differentiated arguments.
    """
    flat0, unravel = ravel_pytree(state0)
    # Everything traced goes in as an argument (a custom_vjp may not close over tracers):
    # d, the inexact arrays of args, is differentiated; the other arrays and the step-size
    # controller's arrays only ride along.
    d, rest = eqx.partition(args, eqx.is_inexact_array)
    other, static = eqx.partition(rest, eqx.is_array)
    ctl, ctl_static = eqx.partition(stepsize_controller, eqx.is_array)
    ts = jnp.asarray(ts, dtype=flat0.dtype)

    def f(t, y, d, other):
        return ravel_pytree(field(t, unravel(y), eqx.combine(d, other, static)))[0]

    def run(d, other, y0, ts, ctl, steps: bool):
        # the primal solve on the caller's pytree state, so that it is the very solve
        # diffrax's own adjoints would run (same error norm, same steps, same numbers)
        saveat = (diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(steps=True)])
                  if steps else diffrax.SaveAt(ts=ts))
        return diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, a: field(t, y, eqx.combine(*a, static))), diffrax.Tsit5(),
            t0=ts[0], t1=ts[-1], dt0=dt0, y0=y0, args=(d, other), saveat=saveat,
            stepsize_controller=eqx.combine(ctl, ctl_static), max_steps=max_steps, throw=False)

    @jax.custom_vjp
    def core(d, other, y0, ts, ctl):
        sol = run(d, other, y0, ts, ctl, False)
        return sol.ys, sol.result, sol.stats["num_steps"]

    def core_fwd(d, other, y0, ts, ctl):
        sol = run(d, other, y0, ts, ctl, True)
        out = (sol.ys[0], sol.result, sol.stats["num_steps"])
        ystep = jax.vmap(lambda y: ravel_pytree(y)[0])(sol.ys[1])      # (max_steps, ny)
        return out, (d, other, y0, ts, ctl, sol.ts[1], ystep, sol.stats["num_accepted_steps"])

    def core_bwd(res, cot):
        d, other, y0, ts, ctl, tstep, ystep, n = res
        jump_ts = getattr(eqx.combine(ctl, ctl_static), "jump_ts", None)
        ybar = jax.vmap(lambda y: ravel_pytree(y)[0])(cot[0])
        dbar, y0bar = _backward(lambda t, y, d: f(t, y, d, other), d, ravel_pytree(y0)[0], ts,
                                tstep, ystep, n, ybar, jump_ts)
        return dbar, _no_cotangent(other), unravel(y0bar), jnp.zeros_like(ts), _no_cotangent(ctl)

    core.defvjp(core_fwd, core_bwd)
    return core(d, other, state0, ts, ctl)


def _no_cotangent(tree):
    """Zero cotangents for arguments that are not differentiated (float0 for integer arrays)."""
    def zero(x):
        if jnp.issubdtype(x.dtype, jnp.inexact):
            return jnp.zeros_like(x)
        return np.zeros(x.shape, dtype=jax.dtypes.float0)
    return jax.tree.map(zero, tree)


def _backward(f, d, y0, ts, tstep, ystep, n, ybar, jump_ts):
    """(∂L/∂d, ∂L/∂y0) by the reverse sweep described in the module docstring.

    ``ystep`` (max_steps, ny): the state after each step; everything here is flat.

    ``jump_ts``: times where the input jumps (or None). diffrax then ends a step at
    prevbefore(J) and restarts it at nextafter(J), which is the time it stores; a step's F_7
    (before the jump) is then not the next step's F_1 (after it), so it gets its own VJP.
    """
    jumps = jump_ts is not None
    ny = y0.shape[0]
    tk = jnp.concatenate([ts[:1], tstep])                 # t_0 … t_N (start times), inf after N
    if jumps:
        jt = jnp.sort(jnp.asarray(jump_ts, dtype=tstep.dtype))
        j = jnp.clip(jnp.searchsorted(jt, tstep, side="left") - 1, 0, jt.shape[0] - 1)
        bumped = jnp.nextafter(jt[j], jnp.inf) == tstep
        ends = jnp.where(bumped, jnp.nextafter(jt[j], -jnp.inf), tstep)
    else:
        ends = tstep
    te = jnp.concatenate([ts[:1], ends])                  # te[m+1]: where step m really ended

    yk = jnp.concatenate([y0[None], ystep])               # y_0 … y_N (a select instead is slower)

    # the step of each sample: the first n with t_{n+1} ≥ t_sample; its dense-output weights
    s = jnp.clip(jnp.searchsorted(tstep, ts, side="left"), 0, jnp.maximum(n - 1, 0))
    hs = te[s + 1] - tk[s]
    theta = jnp.where(hs > 0, (ts - tk[s]) / jnp.where(hs > 0, hs, 1.0), 0.0)
    w = _dense_weights(theta).T * hs[:, None]             # (ns, 7)
    # the cotangents each sample sends to y_n and to F_1..F_7 of its step, summed per step
    # by differences of running sums (first[m]: index of the first sample in step m)
    contrib = jnp.concatenate([ybar[:, None, :], w[:, :, None] * ybar[:, None, :]], axis=1)
    cum = jnp.concatenate([jnp.zeros((1, 8, ny)), jnp.cumsum(contrib, axis=0)])
    first = jnp.searchsorted(s, jnp.arange(tstep.shape[0] + 2), side="left")

    def samples_of(m):
        """(Σ ȳ, Σ h·b_i(θ)·ȳ for i = 1..7) over the samples in step m (zero for m < 0)."""
        lo = first[jnp.clip(m, 0, first.shape[0] - 1)]
        hi = first[jnp.clip(m + 1, 0, first.shape[0] - 1)]
        g = jnp.where(m >= 0, cum[hi] - cum[lo], 0.0)
        return g[0], g[1:]

    def state_vjp(t, y):
        return jax.vjp(lambda y: f(t, y, d), y)

    def param_grad(bt, by, bu):
        def pairing(dd):
            return jnp.sum(bu * jax.vmap(lambda t, y: f(t, y, dd))(bt, by))
        return jax.grad(pairing)(d)

    rows = 7 if jumps else 6                              # parameter-VJP rows per step
    if jumps:
        lam, dbar = jnp.zeros_like(y0), jax.tree.map(jnp.zeros_like, d)
        pend = samples_of(n - 1)
    else:
        # F_7 of the last step, at (t_N, y_N), belongs to no later step
        ys_last, w_last = samples_of(n - 1)
        _, vjp = state_vjp(te[n], yk[n])
        lam = vjp(w_last[6])[0]
        dbar = param_grad(te[n][None], yk[n][None], w_last[6][None])
        pend = (ys_last, w_last)

    def step(k, carry, b):
        lam, pend, buf = carry
        i = b * BLOCK + k
        valid = i < n
        m = jnp.maximum(n - 1 - i, 0)
        t0 = tk[m]
        h = jnp.where(valid, te[m + 1] - t0, 0.0)
        y = yk[m]
        ysum, wm = pend                                   # samples of step m, gathered last step
        ys_prev, w_prev = samples_of(jnp.where(valid, m - 1, -1))
        t_stage = t0 + jnp.asarray(_C) * h                # as diffrax: t0 + c_i·(t1 − t0)
        extra_t, extra_y, extra_u = [], [], []
        if jumps:                                         # F_7 = f(t_1−, y_{m+1}) on its own
            _, v7 = state_vjp(t_stage[6], yk[m + 1])
            lam = lam + v7(wm[6])[0]
            extra_t, extra_y, extra_u = [t_stage[6]], [yk[m + 1]], [wm[6]]
        fs, vjps, stages = [], [], []
        for j in range(6):
            yj = y
            for q in range(j):
                yj = yj + (h * _A[j - 1][q]) * fs[q]
            fj, vj = state_vjp(t_stage[j], yj)
            fs.append(fj)
            vjps.append(vj)
            stages.append(yj)
        ub = [h * _B[j] * lam + wm[j] for j in range(6)]
        if not jumps:
            ub[0] = ub[0] + w_prev[6]                      # F_7 of step m−1 is F_1 here
        gsum = jnp.zeros_like(y)
        for j in reversed(range(6)):
            (gy,) = vjps[j](ub[j])
            gsum = gsum + gy
            for q in range(j):
                ub[q] = ub[q] + (h * _A[j - 1][q]) * gy
        bt, by, bu = buf
        r = rows * k
        bt = jax.lax.dynamic_update_slice(bt, jnp.stack([*t_stage[:6], *extra_t]), (r,))
        by = jax.lax.dynamic_update_slice(by, jnp.stack(stages + extra_y), (r, 0))
        bu = jax.lax.dynamic_update_slice(bu, jnp.stack(ub + extra_u), (r, 0))
        return lam + gsum + ysum, (ys_prev, w_prev), (bt, by, bu)

    def one_block(b, carry):
        lam, dbar, pend = carry
        buf = (jnp.zeros(rows * BLOCK), jnp.zeros((rows * BLOCK, ny)), jnp.zeros((rows * BLOCK, ny)))
        lam, pend, buf = jax.lax.fori_loop(0, BLOCK, lambda k, c: step(k, c, b), (lam, pend, buf))
        return lam, jax.tree.map(jnp.add, dbar, param_grad(*buf)), pend

    n_blocks = (n + BLOCK - 1) // BLOCK
    lam, dbar, _ = jax.lax.fori_loop(0, n_blocks, one_block, (lam, dbar, pend))
    return dbar, lam


__all__ = ["DiscreteAdjoint", "solve"]
