r"""The multi-start least-squares loop shared by every output-error fit.

A *problem* is anything with ``P`` (parameters), ``m`` (data residuals), ``residual(z, *,
forward, scale)`` (noise-scaled residuals; ``forward=True`` for forward-mode Jacobians) and
``primal_residual(z)``, plus a ``_compiled`` dict where the compiled solver functions are cached
(with :func:`run`'s ``residual_args``, both residual methods also take ``args=``).

Solver: Levenberg–Marquardt (:mod:`identification.lm`: one jitted iteration, forward-mode
Jacobian) on the residuals and a weak prior, vmapped over several starts; optax (Adam on
½‖r‖², reverse mode) as an option for large batches. The loop owns the stop rule
(:func:`converged`), the progress bar and the checkpoints.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import lm, parallel
from .io import DataError, restore_tree, resume_checkpoint, save_checkpoint, tree_arrays
from .progress import progress_bar

BIG_RESIDUAL = float("inf")  # residual of a failed solve: LM rejects the step
DEFAULT_MAX_ITER = 150       # starts off by ×3 converge in 26–52 iterations (docs/identification.md)
PRIOR_SIGMA = 1.0            # weak log-normal prior on every group, centred at its initial guess
STALL_ITERS = 6              # convergence: cost change over this many iterations ...
FTOL = 0.05                  # ... below FTOL·σ̂²
XTOL = 1e-6                  # largest log-parameter change over STALL_ITERS iterations that counts as stopped
DTOL = 0.005                 # or: Gauss–Newton decrement below DTOL·σ̂², i.e. within √(2·DTOL) = 0.1σ of the minimum
OPTAX_MIN_ITER = 50
CHECKPOINT_KEYS = ("Z", "n_state", "iteration", "hist_loss", "hist_z", "done_at", "elapsed",
                   "fingerprint")


def compiled_solver(problem, optimizer: str, lr: float,
                      w_prior: float, with_args: bool = False, starts: int = 2):
    """Vmapped, jitted ``init(Z, (C, scale))`` and ``step(Z, state, (C, scale))``, cached on the
    problem so that successive runs on the same recording compile once (call it ahead of a
    timed run to leave compilation out). ``with_args``: the functions take ``(C, scale, A)``
    and pass ``args=A`` (per start) to ``problem.residual`` (see :func:`run`'s
    ``residual_args``). ``starts=1``: the same functions on one start, compiled without the
    batch dimension (a vmapped simulation takes longer to compile); with LM on a CPU with
    several cores its Jacobian then in parts side by side (:func:`_columns_in_parts`)."""
    single = starts == 1
    # one start's Jacobian in as many parts as the cores (_columns_in_parts), or in one
    columns = len(parallel.column_bases(problem.P)) if single and optimizer == "lm" else 1
    key = ((optimizer, lr, w_prior) + (("args",) if with_args else ()) + (("single",) if single else ())
           + (("columns", columns),))
    if key in problem._compiled:
        return problem._compiled[key]

    def residual(z, args, forward):
        if with_args:
            return problem.residual(z, forward=forward, scale=args[1], args=args[2])
        return problem.residual(z, forward=forward, scale=args[1])
    if optimizer == "lm":
        def fn(z, args):
            c, scale = args[0], args[1]
            r = residual(z, args, True)
            return jnp.concatenate([r, w_prior * scale * (z - c)])

        def init1(z, args):
            return lm.init(z)

        def step1(z, s, args, tries):
            return _lm_outputs(lm.step(fn, z, s, args, tries), problem.m)
    elif optimizer == "optax":
        import optax

        opt = optax.adam(lr)

        def obj(z, args):
            c, scale = args[0], args[1]
            r = residual(z, args, False)
            return 0.5 * jnp.sum(r ** 2) + 0.5 * jnp.sum((w_prior * scale * (z - c)) ** 2)

        def init1(z, args):
            return opt.init(z)

        def step1(z, ost, args, tries):
            val, g = jax.value_and_grad(obj)(z, args)
            upd, ost = opt.update(g, ost, z)
            return (optax.apply_updates(z, upd), ost, jnp.asarray(True), val,
                    jnp.asarray(jnp.inf), jnp.asarray(0), jnp.asarray(jnp.inf), None)
    else:
        raise ValueError(f"unknown optimizer {optimizer!r}; use 'lm' or 'optax'")
    # in_axes None: shared by all starts (the step's last argument, the most damped steps to try)
    if single:
        def batched(f, in_axes):
            def one(*a):
                a = tuple(x if ax is None else jax.tree_util.tree_map(lambda y: y[0], x)
                          for x, ax in zip(a, in_axes))
                return jax.tree_util.tree_map(lambda y: y[None], f(*a))
            return eqx.filter_jit(one)
    else:
        def batched(f, in_axes):
            return eqx.filter_jit(eqx.filter_vmap(f, in_axes=in_axes))
    out = (batched(init1, (0, 0)), batched(step1, (0, 0, 0, None)))
    if columns > 1:
        out = (out[0], _columns_in_parts(fn, problem.m))
    problem._compiled[key] = out
    return out


def _lm_outputs(out, m: int):
    """What the solver loop takes from :func:`identification.lm.step`'s results, the data
    residuals (the first ``m``) apart from the prior's."""
    z2, s2, accepted, r2, r, J = out
    return (z2, s2, accepted, 0.5 * jnp.sum(r2[:m] ** 2), s2.step, s2.rejections,
            s2.decrement, (r[:m], J[:m]))


def _columns_in_parts(fn, m: int):
    """One start's LM iteration (``step1``'s arguments and results, with the batch axis of
    one) with the Jacobian's columns computed in parts side by side, one per core: a single
    start is one computation, which XLA runs on one core of a CPU, and the Jacobian is most of
    an iteration's work (:mod:`identification.parallel`)."""
    jac = eqx.filter_jit(lambda z, args, basis: lm.residual_and_jacobian(fn, z, args, basis))
    rest = eqx.filter_jit(lambda z, s, args, tries, r, J: _lm_outputs(lm.step_from(fn, z, s, args, r, J, tries), m))
    bases: list = []                     # the parts' tangents, made at the first call

    def step(Z, S, args, tries):
        z, s, a = (jax.tree_util.tree_map(lambda y: y[0], x) for x in (Z, S, args))
        if not bases:
            bases.extend(B.astype(z.dtype) for B in parallel.column_bases(z.shape[0]))
            # the first part alone first: its compilation serves every part, where parts
            # started together could each compile it
            cols = [jax.block_until_ready(jac(z, a, bases[0]))] + parallel.run_all(
                lambda B: jac(z, a, B), bases[1:])
        else:
            cols = parallel.run_all(lambda B: jac(z, a, B), bases)
        J = jnp.concatenate([c[1] for c in cols], axis=1)[:, :z.shape[0]]
        return jax.tree_util.tree_map(lambda y: y[None], rest(z, s, a, tries, cols[0][0], J))
    return step


def converged(hist_loss, hist_z, Z, accepted, proposal, rejections, m: int, optimizer: str,
              ftol: float = FTOL, xtol: float = XTOL, decrement=None, dtol: float = DTOL):
    """The stop rule, per start.

    Converged at once when the Gauss–Newton decrement at the last Jacobian
    (:func:`identification.lm.decrement`, LM only) is below ``dtol·σ̂²``: the local quadratic
    model puts its minimum within √(2·dtol) standard deviations (jointly, in the metric of the
    covariance) of the current point, and no further iteration would change the estimate by
    more than that. Otherwise converged when the cost has stopped moving statistically, i.e. over the last
    STALL_ITERS iterations it fell by less than FTOL·σ̂² (σ̂² = 2·cost/m): the
    parameters moved by a small fraction of a standard deviation, and the last LM
    step was accepted (a run of rejected LM steps, where z does not move, is not
    convergence: the damping is growing towards a step that will be accepted). The cost
    compared is the best so far: Adam's is not monotone, and Adam needs OPTAX_MIN_ITER
    iterations before a stall means anything.
    """
    min_it = STALL_ITERS if optimizer == "lm" else max(STALL_ITERS, OPTAX_MIN_ITER)
    near = np.zeros_like(accepted)
    if decrement is not None and hist_loss:
        near = np.asarray(decrement) <= dtol * 2.0 * np.asarray(hist_loss[-1]) / m
    if len(hist_loss) <= min_it:
        return near
    best_now = np.min(np.asarray(hist_loss), axis=0)
    best_before = np.min(np.asarray(hist_loss[:-STALL_ITERS]), axis=0)
    with np.errstate(invalid="ignore"):        # a start whose every simulation failed: inf − inf
        stalled = (best_before - best_now) <= ftol * 2.0 * best_now / m
    # On (nearly) noiseless data σ̂² itself shrinks every iteration, so also stop
    # once the log-parameters have stopped moving.
    recent = np.asarray(hist_z[-STALL_ITERS:])
    moved = np.max(np.abs(recent - np.asarray(Z)[None]), axis=(0, 2))
    # (moved > 0: some step in the window was accepted, so this is not a run of
    # rejections far from the optimum)
    # At the limit set by the simulation's own error (noiseless data) LM can also
    # reject every step: once it has rejected STALL_ITERS in a row and the step it
    # would try next is below XTOL, no step the simulation resolves lowers the cost.
    at_limit = (np.asarray(rejections) >= STALL_ITERS) & (np.asarray(proposal) <= xtol)
    done = (stalled & accepted) | ((moved <= xtol) & (moved > 0)) | at_limit | near
    return done


def run(problem, Z0: np.ndarray, *, optimizer: str, max_iter: int, lr: float, checkpoint: Path | None, resume: bool, progress: bool,
         callback: Callable | None, fingerprint: str, prior_center: np.ndarray | None = None,
         prior_sigma: float | None = None, residual_args=None, ftol: float | None = None,
         xtol: float | None = None, damping0: float | None = None, part: int | None = None) -> dict:
    """Run every start in lockstep (vmapped) until each has converged or ``max_iter``; the
    prior on start i is centred at ``prior_center[i]``. With ``checkpoint``, the complete solver
    state of every start is saved after every iteration; ``resume`` continues from it exactly
    (``fingerprint`` must match the run that wrote it).

    ``residual_args``: a pytree of arrays the residuals depend on without being parameters
    (e.g. per-channel weights), passed as ``args=`` to ``problem.residual`` and
    ``problem.primal_residual``; traced, so that a new value does not recompile.
    ``ftol``, ``xtol``: the stop rule's tolerances (:func:`converged`; default :data:`FTOL`,
    :data:`XTOL`). ``damping0``: LM's starting damping (default :data:`identification.lm.LAMBDA0`),
    e.g. where a fit of the same problem on part of the recording ended (``run["damping"]``):
    the damping is relative to the largest curvature, and each taken step lowers it by at most
    3×, so a fit whose curvatures span ten decades would otherwise spend its first dozen
    iterations only shrinking it. ``part``: the starts computed together, in parts run side by
    side (:mod:`identification.parallel`; default: the batch split evenly over the cores);
    several runs on one problem with one ``part`` compile once."""
    n, P = Z0.shape
    prior_sigma = PRIOR_SIGMA if prior_sigma is None else prior_sigma
    C = jnp.zeros((n, P)) if prior_center is None else jnp.asarray(prior_center)
    w_prior = 0.0 if not prior_sigma else 1.0 / prior_sigma

    with_args = residual_args is not None
    if optimizer == "lm":
        # LM's damping is relative to the curvature, so the residuals' scale cancels: no solve
        # before the first iteration (which reports the starting cost).
        r0, scale = None, jnp.ones(n)
    else:
        # Adam's step does not depend on the scale either, but its loss history reads better
        # in units where ‖r(z₀)‖ = 1
        r0 = [np.asarray(problem.primal_residual(z, args=residual_args) if with_args
                         else problem.primal_residual(z)) for z in Z0]
        scale = jnp.asarray([1.0 / max(float(np.linalg.norm(r)), 1e-300) for r in r0])
    # compiled for a part of the batch: the parts run side by side (identification.parallel)
    part = parallel.parts(n, part)[1]
    init_p, step_p = compiled_solver(problem, optimizer, lr, w_prior, with_args, starts=part)

    def init_v(Z, args):
        return parallel.batched(init_p, (Z, args), (), n, part)

    def step_v(Z, state, args, tries):
        return parallel.batched(step_p, (Z, state, args), (tries,), n, part)
    args = (C, scale)
    if with_args:
        args += (jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)),
                                        residual_args),)
    ftol = FTOL if ftol is None else ftol
    tries = jnp.asarray(lm.TRIES, jnp.int32)
    xtol = XTOL if xtol is None else xtol

    Z = jnp.asarray(Z0)
    it0 = 0
    hist_loss: list[np.ndarray] = []
    hist_z: list[np.ndarray] = []
    done_at = np.full(n, -1)
    elapsed0 = 0.0
    resumed = False
    t0 = time.perf_counter()
    ck = resume_checkpoint(checkpoint, fingerprint, CHECKPOINT_KEYS,
                           "run (recording, parameters, options or starts differ)") if resume else None
    if ck is not None:
        Z = jnp.asarray(ck["Z"])
        if Z.shape != Z0.shape:
            raise DataError(f"{checkpoint}: the checkpoint holds {Z.shape} start values, this run "
                            f"{Z0.shape}; delete it to start over, or run without --resume")
        fresh = init_v(Z, args)
        state_keys = [f"s{k}" for k in range(int(ck["n_state"]))]
        if any(k not in ck for k in state_keys):
            raise DataError(f"{checkpoint}: the checkpoint is incomplete (solver state); delete it "
                            "to start over, or run without --resume")
        state = restore_tree(fresh, [ck[k] for k in state_keys], checkpoint)
        it0 = int(ck["iteration"])
        hist_loss = list(ck["hist_loss"])
        hist_z = list(ck["hist_z"])
        done_at = ck["done_at"].copy()
        elapsed0 = float(ck["elapsed"])
        resumed = True
    else:
        state = init_v(Z, args)
        if damping0 is not None and optimizer == "lm":
            state = state._replace(lam=jnp.full_like(state.lam, damping0))
        hist_loss = [] if r0 is None else [np.array([0.5 * float(r @ r) for r in r0])]
        hist_z = [np.asarray(Z)]
    bar = progress_bar(max_iter, "identify", enabled=progress)
    bar.update(it0)
    it = it0
    try:
        while it < max_iter and not np.all(done_at >= 0):
            Zn, state, done, loss, proposal, rejections, dec, at_z = step_v(Z, state, args, tries)
            if not hist_loss:                       # the starting cost, from the first step
                hist_loss.append(0.5 * np.sum(np.asarray(at_z[0]) ** 2, axis=1))
            Z = Zn
            it += 1
            accepted = np.asarray(done)
            hist_loss.append(np.asarray(loss) / np.asarray(scale) ** 2)
            done = converged(hist_loss, hist_z, np.asarray(Z), accepted, np.asarray(proposal),
                             np.asarray(rejections), problem.m, optimizer, ftol=ftol, xtol=xtol,
                             decrement=np.asarray(dec) if optimizer == "lm" else None)
            done_at = np.where((done_at < 0) & done, it, done_at)
            hist_z.append(np.asarray(Z))
            if checkpoint is not None:
                leaves = tree_arrays(state)
                save_checkpoint(
                    checkpoint, Z=np.asarray(Z), n_state=len(leaves), iteration=it,
                    hist_loss=np.asarray(hist_loss), hist_z=np.asarray(hist_z), done_at=done_at,
                    elapsed=elapsed0 + time.perf_counter() - t0, fingerprint=fingerprint,
                    **{f"s{k}": leaf for k, leaf in enumerate(leaves)})
            bar.update(1)
            bar.set_postfix_str(f"loss {float(np.nanmin(hist_loss[-1])):.6e}  converged "
                                f"{int(np.sum(done_at >= 0))}/{n}")
            if callback is not None:
                callback(it, np.asarray(Z), hist_loss[-1])
    finally:
        bar.close()
    final = None
    evaluations = damping = None
    if optimizer == "lm":                           # residuals and Jacobian at the result
        out = step_v(Z, state, args, jnp.asarray(0, jnp.int32))   # no step tried: r and J only
        final = {"r": np.asarray(out[-1][0]), "J": np.asarray(out[-1][1])}
        evaluations = np.asarray(out[1].evaluations)
        damping = np.asarray(state.lam)
    if not hist_loss:
        hist_loss.append(0.5 * np.sum(final["r"] ** 2, axis=1))
    return {"Z": np.asarray(Z), "loss": hist_loss[-1], "hist_loss": np.asarray(hist_loss),
            "final": final, "scale": np.asarray(scale),
            "hist_z": np.asarray(hist_z), "done_at": done_at, "iterations": it,
            "elapsed": elapsed0 + time.perf_counter() - t0, "resumed": resumed, "resumed_at": it0,
            "residual_evaluations": evaluations, "damping": damping}
