r"""The closed loop of a recording: the controller that ran, replayed with the model (DIDIM).

:func:`closed_loop` simulates the recorded controller (gains from the sidecar, see
:mod:`identification.recording`) in the loop with the model, driven by the recorded
references, from the static equilibrium whose motor encoders read the first reference sample
(:func:`robotau_jax.equilibrium.static_equilibrium`; the PID integrators start at the hold
voltage): the simulation stays next to the arm for
the whole recording however long it is, because the same feedback that held the real arm
holds the model; the voltages are an *output* of the simulation and are compared with the
logged ones.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from robotau_jax.controllers import PID
from robotau_jax.drive import voltage_limits
from robotau_jax.equilibrium import static_equilibrium
from robotau_jax.layout import LINK, MOTOR
from robotau_jax.params import Params
from robotau_jax.references import SampledReference
from robotau_jax.simulate import simulate

from .io import DataError
from .recording import REF_COLS, Recording, vec3

SIM_RTOL = 1e-8
SIM_ATOL = 1e-10
TRUTH_RTOL = 1e-10     # the synthetic recording is integrated more accurately than it is fitted
TRUTH_ATOL = 1e-12


class LoopSetup(eqx.Module):
    """Everything the closed-loop replay needs, as arrays (a pytree, so it can be vmapped)."""

    ts: jax.Array
    ref_q: jax.Array      # (n, 3)
    ref_qd: jax.Array     # (n, 3)
    kp: jax.Array
    ki: jax.Array
    kd: jax.Array
    kaw: jax.Array
    u_ff: jax.Array
    umax: jax.Array


def reference_velocity(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """What the controller uses as q̇_ref: central differences of the sampled reference."""
    return np.gradient(q, t, axis=0)


def loop_setup(rec: Recording, p: Params) -> LoopSetup:
    if not rec.closed_loop:
        raise DataError(f"{rec.path}: identification needs the controller that ran (sidecar "
                        "'controller' with gains) and the reference columns; open-loop replay of "
                        "recorded voltages drifts (free integrators, gravity on z)")
    c = rec.meta["controller"]
    side = str(rec.sidecar)
    t = rec.t
    q = np.column_stack([rec.columns[k] for k in REF_COLS])
    lim = rec.meta.get("voltage_limit")
    umax = (np.asarray(vec3(lim, "voltage_limit", side)) if lim is not None
            else np.asarray(voltage_limits(p), float))
    return LoopSetup(
        ts=jnp.asarray(t), ref_q=jnp.asarray(q), ref_qd=jnp.asarray(reference_velocity(t, q)),
        kp=jnp.asarray(vec3(c["kp"], "kp", side)), ki=jnp.asarray(vec3(c.get("ki", 0.0), "ki", side)),
        kd=jnp.asarray(vec3(c["kd"], "kd", side)),
        kaw=jnp.asarray(vec3(c.get("kaw", 20.0), "kaw", side)),
        u_ff=jnp.asarray(vec3(c.get("u_ff", 0.0), "u_ff", side)), umax=jnp.asarray(umax))


def closed_loop(model, p: Params, setup: LoopSetup, *, adjoint=None, rtol: float = SIM_RTOL,
                atol: float = SIM_ATOL, max_steps: int = 200_000):
    """Simulate the recorded controller in the loop: returns ``(outputs (n, 9), ok)``.

    Outputs, in the order of :data:`OUTPUTS`: motor encoders (motor side), link positions,
    controller voltages.

    Tolerances: Tsit5 at rtol = 1e-8 (not the simulator's 1e-6 default), where the steps are
    limited by accuracy rather than by the stability of the belt modes, so the forward-mode
    sensitivities solved on the primal's steps agree with finite differences.
    """
    ref = SampledReference(setup.ts, setup.ref_q, setup.ref_qd, jnp.zeros_like(setup.ref_q))
    y0, u_hold = static_equilibrium(model, p, setup.ref_q[0])
    ctrl = PID(p, ref, setup.kp, setup.ki, setup.kd, umax=setup.umax, kaw=setup.kaw,
               u_ff=setup.u_ff, x0=u_hold - setup.u_ff)
    tr = simulate(model, p, y0, setup.ts, controller=ctrl, adjoint=adjoint, rtol=rtol, atol=atol,
                  max_steps=max_steps, throw=False)
    out = jnp.concatenate([tr.ys[:, jnp.array(MOTOR)], tr.ys[:, jnp.array(LINK)], tr.us], axis=1)
    return out, tr.ok
