r"""Integrate a ROBOTAU model with diffrax, open loop or with a controller in the loop.

One function, :func:`simulate`, pure and jit/vmap/grad-able in the parameters, the initial
state and the input. The input is either

* an :class:`Input` (voltages as a function of time: :class:`SampledInput`,
  :class:`ConstantInput`), or
* a :class:`Controller` in the loop: a pure function of time, the plant state and its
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

from . import adjoint as _adjoint
from .params import Params
from .stability import max_stable_step


class SimulationError(RuntimeError):
    """The ODE solve failed (step limit reached, or the state became non-finite)."""


# --- inputs -----------------------------------------------------------------------------------
class Input(eqx.Module):
    """Armature voltages ``u(t) = (Ub, Uh, Uv)`` [V]."""

    def __call__(self, t) -> Float[Array, "3"]:
        raise NotImplementedError

    def jump_times(self):
        """Times where u(t) jumps (the step-size controller steps onto them), or None."""
        return None


class ConstantInput(Input):
    u: Float[Array, "3"]

    def __call__(self, t):
        return jnp.asarray(self.u, dtype=float)


class SampledInput(Input):
    r"""Voltages sampled at times ``ts``.

    ``hold="zoh"`` (zero-order hold, what a DAC does): u(t) = u_k for t_k ≤ t < t_{k+1};
    the solver is told every sample time, so it never steps across a jump.
    ``hold="linear"``: linear interpolation between samples (smooth input, larger steps).
    """

    ts: Float[Array, " n"]
    us: Float[Array, "n 3"]
    hold: str = eqx.field(static=True, default="zoh")

    def __call__(self, t):
        if self.hold == "linear":
            return jax.vmap(lambda col: jnp.interp(t, self.ts, col), in_axes=1)(self.us)
        k = jnp.clip(jnp.searchsorted(self.ts, t, side="right") - 1, 0, self.ts.shape[0] - 1)
        return self.us[k]

    def jump_times(self):
        return self.ts[1:] if self.hold == "zoh" else None


def step_input(joint: str, volts: float, t_step: float = 0.0) -> Input:
    """A voltage step on one joint (``"base"|"horizontal"|"vertical"`` or ``b|h|v``) at ``t_step``."""
    k = joint_index(joint)
    u = jnp.zeros(3).at[k].set(volts)
    if t_step <= 0.0:
        return ConstantInput(u)
    return SampledInput(jnp.array([0.0, t_step]), jnp.stack([jnp.zeros(3), u]), hold="zoh")


_JOINT_ALIASES = {"b": 0, "base": 0, "theta": 0, "h": 1, "horizontal": 1, "r": 1,
                  "v": 2, "vertical": 2, "z": 2}


def joint_index(joint: str) -> int:
    try:
        return _JOINT_ALIASES[joint]
    except KeyError:
        raise ValueError(f"unknown joint {joint!r}; use base|horizontal|vertical (or b|h|v)") from None


# --- controllers ------------------------------------------------------------------------------
class Controller(eqx.Module):
    """A continuous-time controller in the loop.

    ``__call__(t, y, x) -> (u, dx)``: voltages from the plant state ``y`` (a controller uses
    only what it may measure) and its own state ``x`` (e.g. PID integrators), and ``dx/dt``.
    """

    def init_state(self) -> Float[Array, " nx"]:
        return jnp.zeros(0)

    def __call__(self, t, y, x) -> tuple[Float[Array, "3"], Float[Array, " nx"]]:
        raise NotImplementedError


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
    input: Input | None = None,
    controller: Controller | None = None,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    dt0: float | None = 1e-4,
    max_steps: int = DEFAULT_MAX_STEPS,
    adjoint: diffrax.AbstractAdjoint | _adjoint.DiscreteAdjoint | None = None,
    adaptive: bool = True,
    dtmax: float | None = None,
    throw: bool = True,
) -> Trajectory:
    r"""Integrate ``dy/dt = model(params, y, u(t))`` from ``ts[0]`` and sample at ``ts``.

    Exactly one of ``input`` (open loop) and ``controller`` (closed loop) is given.

    ``adjoint``: how ``jax.grad`` differentiates the solve. ``None`` picks
    :class:`~robotau_jax.adjoint.DiscreteAdjoint` for Tsit5 (the same derivative as diffrax's
    ``RecursiveCheckpointAdjoint``, several times cheaper; memory ``max_steps × ny``) and
    ``RecursiveCheckpointAdjoint`` for other solvers; pass ``diffrax.ForwardMode()`` to
    differentiate with ``jax.jacfwd`` or optimistix's least-squares solvers.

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
        adjoint = (_adjoint.DiscreteAdjoint() if type(solver) is diffrax.Tsit5
                   else diffrax.RecursiveCheckpointAdjoint())
    if isinstance(adjoint, _adjoint.DiscreteAdjoint):
        if type(solver) is not diffrax.Tsit5:
            raise ValueError(f"simulate: DiscreteAdjoint needs the Tsit5 solver, got {type(solver).__name__}")
        ys_xs, result, num_steps = _adjoint.solve(
            field, args, state0, ts, stepsize, dt0=dt0, max_steps=max_steps)
    else:
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field), solver, t0=ts[0], t1=ts[-1], dt0=dt0, y0=state0, args=args,
            saveat=diffrax.SaveAt(ts=ts), stepsize_controller=stepsize, adjoint=adjoint,
            max_steps=max_steps, throw=False,
        )
        ys_xs, result, num_steps = sol.ys, sol.result, sol.stats["num_steps"]
    ys, xs = ys_xs
    ok = (result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(ys))
    if controller is not None:
        us = jax.vmap(lambda t, y, x: controller(t, y, x)[0])(ts, ys, xs)
    else:
        us = jax.vmap(input)(ts)
    if throw:
        hit_limit = result == diffrax.RESULTS.max_steps_reached
        ys = eqx.error_if(
            ys, hit_limit,
            f"simulate: the solver hit its step limit (max_steps={max_steps}) before the end "
            "of the run; the model may be too stiff for these tolerances or the state diverged. "
            "Raise max_steps, loosen rtol/atol, or shorten the run.")
        ys = eqx.error_if(
            ys, ~ok,
            "simulate: the solve failed (non-finite state or solver error); check the parameters "
            "and the input for non-physical values.")
    return Trajectory(ts=ts, ys=ys, us=us, xs=xs, ok=ok, num_steps=num_steps)


def run_checked(fn, *args, **kwargs):
    """Call ``fn`` (a jitted simulation) and turn JAX's runtime error into :class:`SimulationError`.

    For command-line and other non-traced callers: the message is the one ``simulate`` wrote.
    """
    try:
        out = fn(*args, **kwargs)
        jax.block_until_ready(out)
        return out
    except Exception as e:  # eqx.error_if surfaces as EquinoxRuntimeError or JaxRuntimeError
        for line in str(e).splitlines():
            k = line.find("simulate:")
            if k >= 0:
                raise SimulationError(line[k:].strip()) from None
        raise


def link_positions(ys: Float[Array, "... ny"]) -> Float[Array, "... 3"]:
    """(θ, r, z) from states in the shared layout."""
    from .models.layout import LINK

    return ys[..., jnp.array(LINK)]


__all__ = ["ConstantInput", "Controller", "Input", "SampledInput", "SimulationError",
           "Trajectory", "joint_index", "link_positions", "run_checked", "simulate", "step_input"]

