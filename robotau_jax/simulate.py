r"""Integrate a ROBOTAU model with diffrax, open loop or with a controller in the loop.

One function, :func:`simulate`, pure and jit/vmap/grad-able in the parameters, the initial
state and the input. The input is either

* an input (:mod:`robotau_jax.inputs`: voltages as a function of time), or
* a controller in the loop (:mod:`robotau_jax.controllers`): a pure function of time, the plant state and its
  own state, returning the voltages and its own state derivative (PID integrators and the
  like live in the ODE state, so the closed loop is integrated as one system).

Solver, tolerances and adjoint were chosen by measurement (``benchmarks/solvers.py``, the
table in the README): Tsit5 with a PID step-size controller at rtol = 1e-6, atol = 1e-8
by default, its step capped inside the stability region of the belt modes
(:mod:`robotau_jax.stability`: without the cap the derivative of a long solve is garbage),
differentiated in reverse mode by the hand-written :mod:`robotau_jax.adjoint`.

Failures are never silent: with ``throw=True`` (default) a solve that hits ``max_steps`` or
diverges raises an error naming the cause; with ``throw=False`` the result carries
``ok = False`` for the offending member (used by batched sweeps, where one bad member must
not abort the rest).
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .layout import LINK
from .adjoint import AbstractAdjoint, DiffraxAdjoint, default_adjoint
from .controllers import AbstractController
from .inputs import AbstractInput
from .params import Params
from .stability import max_stable_step


class SimulationError(RuntimeError):
    """The ODE solve failed (step limit reached, or the state became non-finite)."""


STEP_LIMIT_MESSAGE = (
    "the solver hit its step limit before the end of the run; the model may be too stiff for "
    "these tolerances or the state diverged. Raise max_steps, loosen rtol/atol, or shorten the run.")
FAILED_MESSAGE = ("the solve failed (non-finite state or solver error); check the parameters "
                  "and the input for non-physical values.")


class Trajectory(eqx.Module):
    """A simulation result, sampled at ``ts``."""

    ts: Float[Array, " n"]
    ys: Float[Array, "n ny"]
    us: Float[Array, "n 3"]           # applied voltages (before any model-side saturation)
    xs: Float[Array, "n nx"]          # controller states (empty without a controller)
    ok: Bool[Array, ""]               # solve reached t1 with a finite state
    num_steps: Int[Array, ""]


# --- defaults chosen by benchmarks/solvers.py --------------------------------------------------
DEFAULT_RTOL = 1e-6
DEFAULT_ATOL = 1e-8
DEFAULT_MAX_STEPS = 100_000


def _default_solver():
    return diffrax.Tsit5()


def simulate(
    model,
    params: Params,
    y0: Float[Array, " ny"],
    ts: Float[Array, " n"],
    *,
    input: AbstractInput | None = None,
    controller: AbstractController | None = None,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    dt0: float | None = 1e-4,
    max_steps: int = DEFAULT_MAX_STEPS,
    adjoint: AbstractAdjoint | diffrax.AbstractAdjoint | None = None,
    adaptive: bool = True,
    dtmax: float | None = None,
    throw: bool = True,
) -> Trajectory:
    r"""Integrate ``dy/dt = model(params, y, u(t))`` from ``ts[0]`` and sample at ``ts``.

    Exactly one of ``input`` (open loop) and ``controller`` (closed loop) is given.

    ``adjoint``: how ``jax.grad`` differentiates the solve, an
    :class:`~robotau_jax.adjoint.AbstractAdjoint` (a diffrax adjoint is wrapped in
    :class:`~robotau_jax.adjoint.DiffraxAdjoint`). ``None`` picks
    :func:`~robotau_jax.adjoint.default_adjoint`: the hand-written reverse mode for Tsit5 (the
    same derivative as diffrax's ``RecursiveCheckpointAdjoint``, several times cheaper; memory
    ``max_steps × ny``). Pass ``diffrax.ForwardMode()`` to differentiate with ``jax.jacfwd``
    or a least-squares solver that differentiates forward.

    ``dtmax``: the largest step. ``None`` caps it inside the explicit solver's stability
    region for the vector field's modes at the start (:func:`~robotau_jax.stability.max_stable_step`),
    which the derivative of the solve needs; ``jnp.inf`` removes the cap.

    ``adaptive=False`` takes fixed steps of ``dt0``: the discrete solution is then a smooth
    function of the parameters, which is what finite-difference gradient checks need (an
    adaptive controller changes its step sequence under a perturbation).
    """
    if (input is None) == (controller is None):
        raise ValueError("simulate: give exactly one of input= (open loop) or controller= (closed loop)")
    ts = jnp.asarray(ts, dtype=float)
    y0 = jnp.asarray(y0, dtype=float)
    solver = _default_solver() if solver is None else solver

    if controller is not None:
        x0 = jnp.asarray(controller.init_state(), dtype=float)

        def field(t, state, args):
            p, ctrl = args
            y, x = state
            u, dx = ctrl(t, y, x)
            return model(p, y, u), dx

        state0 = (y0, x0)
        args = (params, controller)
        jumps = None
    else:
        def field(t, state, args):
            p, inp = args
            y, _ = state
            return model(p, y, inp(t)), jnp.zeros(0)

        state0 = (y0, jnp.zeros(0))
        args = (params, input)
        jumps = input.jump_times()

    if not adaptive:
        stepsize = diffrax.ConstantStepSize()
    else:
        if dtmax is None:
            dtmax = max_stable_step(field, ts[0], state0, args, solver)
        pid = diffrax.PIDController(rtol=rtol, atol=atol, dtmax=dtmax)
        if jumps is not None:
            stepsize = diffrax.ClipStepSizeController(pid, jump_ts=jnp.asarray(jumps))
        else:
            stepsize = pid

    if adjoint is None:
        adjoint = default_adjoint(solver)
    elif isinstance(adjoint, diffrax.AbstractAdjoint):
        adjoint = DiffraxAdjoint(adjoint)
    ys_xs, result, num_steps = adjoint.solve(field, args, state0, ts, solver, stepsize,
                                             dt0=dt0, max_steps=max_steps)
    ys, xs = ys_xs
    ok = (result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(ys))
    if controller is not None:
        us = jax.vmap(lambda t, y, x: controller(t, y, x)[0])(ts, ys, xs)
    else:
        us = jax.vmap(input)(ts)
    if throw:
        hit_limit = result == diffrax.RESULTS.max_steps_reached
        ys = eqx.error_if(ys, hit_limit, f"simulate (max_steps={max_steps}): {STEP_LIMIT_MESSAGE}")
        ys = eqx.error_if(ys, ~ok, f"simulate: {FAILED_MESSAGE}")
    return Trajectory(ts=ts, ys=ys, us=us, xs=xs, ok=ok, num_steps=num_steps)


def run_checked(fn, *args, **kwargs):
    """Call ``fn`` (a jitted simulation) and raise :class:`SimulationError` where ``simulate``
    found the solve failed: for command-line and other callers outside a trace."""
    try:
        out = fn(*args, **kwargs)
        jax.block_until_ready(out)
        return out
    except (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError) as e:
        for message in (STEP_LIMIT_MESSAGE, FAILED_MESSAGE):
            if message in str(e):
                raise SimulationError(message) from None
        raise


def link_positions(ys: Float[Array, "... ny"]) -> Float[Array, "... 3"]:
    """(θ, r, z) from states in the shared layout."""
    return ys[..., jnp.array(LINK)]


__all__ = ["SimulationError", "Trajectory", "link_positions", "run_checked", "simulate"]

