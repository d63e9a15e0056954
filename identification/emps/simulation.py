r"""The recording's closed loop: the EMPS position loop of :mod:`robotau_jax.emps_axis` driven
by a recording's reference ``qg`` and pulses from its measured initial state, and the
benchmark's errors of that simulation."""

from __future__ import annotations

import numpy as np

from .data import EmpsData, acceleration_like_for_like, measured_derivatives, relative_errors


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


def evaluate(est: EmpsData, val: EmpsData, axis, params: dict) -> dict:
    """R without the parameters: E on both files, plus the like-for-like acceleration."""
    out = {}
    for key, d in (("estimation", est), ("validation", val)):
        s = simulate_params(d, axis, params)
        e = relative_errors(d, s)
        e["acceleration_filtered"] = acceleration_like_for_like(d, s)
        out[key] = e
    return out


__all__ = ["evaluate", "loop_of", "simulate_params", "start_of"]
