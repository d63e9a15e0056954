r"""Step-response metrics, pure JAX (they also accept NumPy arrays) and differentiable where
that makes sense (ISE, ITAE, effort), so the tuner and the sweeps use the same definitions.

For a response ``y(t)`` sampled at ``ts`` to a reference ``ref(t)`` (a step from ``y0 = y[0]``
to the final reference ``r1 = ref[-1]``, step size ``Δ = r1 − y0``) and voltages ``u(t)``:

``ise``                ∫ (ref − y)² dt over the window, trapezoidal rule [unit²·s]
``itae``               ∫ t·|ref − y| dt [unit·s²]
``overshoot_pct``      100·max(0, max_t sgn(Δ)·(y − r1))/|Δ| [%]
``settling_time_s``    the first time after which |y − r1| ≤ band·|Δ| for the rest of the window
                       (band = 2 %), measured from ``ts[0]``; ``inf`` if it has not settled by the
                       end of the window
``steady_state_error`` |r1 − mean(y over the last 10 % of the window)| [unit]
``peak_voltage``       max |u| over the window and every column of ``u`` [V]
``effort``             ∫ Σ u² dt [V²·s]

The reference may be a full array (``ref(t)`` sampled at ``ts``) or a scalar (the final value,
for a step at ``ts[0]``). Units are those of y: m for r and z, rad for θ.
"""

from __future__ import annotations

import jax.numpy as jnp

METRIC_NAMES = ("ise", "overshoot_pct", "settling_time_s", "steady_state_error", "peak_voltage")


def trapezoid(f, ts):
    """∫ f dt by the trapezoidal rule along the first axis."""
    dt = jnp.diff(ts)
    return jnp.sum(0.5 * (f[1:] + f[:-1]) * dt.reshape((-1,) + (1,) * (f.ndim - 1)), axis=0)


def ise(ts, y, ref):
    ref = jnp.broadcast_to(jnp.asarray(ref, float), jnp.shape(y))
    return trapezoid((ref - y) ** 2, ts)


def itae(ts, y, ref):
    ref = jnp.broadcast_to(jnp.asarray(ref, float), jnp.shape(y))
    return trapezoid((ts - ts[0]) * jnp.abs(ref - y), ts)


def effort(ts, u):
    u = jnp.asarray(u, float)
    u2 = u**2 if u.ndim == 1 else jnp.sum(u**2, axis=-1)
    return trapezoid(u2, ts)


def overshoot_pct(y, ref):
    y = jnp.asarray(y, float)
    r1 = jnp.asarray(ref, float).reshape(-1)[-1]
    delta = r1 - y[0]
    s = jnp.sign(delta)
    return 100.0 * jnp.maximum(0.0, jnp.max(s * (y - r1))) / jnp.abs(delta)


def settling_time(ts, y, ref, band: float = 0.02):
    ts = jnp.asarray(ts, float)
    y = jnp.asarray(y, float)
    r1 = jnp.asarray(ref, float).reshape(-1)[-1]
    delta = r1 - y[0]
    outside = jnp.abs(y - r1) > band * jnp.abs(delta)
    n = y.shape[0]
    idx = jnp.arange(n)
    last_out = jnp.max(jnp.where(outside, idx, -1))
    t_settle = jnp.where(last_out < 0, ts[0], ts[jnp.minimum(last_out + 1, n - 1)] - ts[0])
    return jnp.where(last_out >= n - 1, jnp.inf, t_settle)


def steady_state_error(y, ref, tail: float = 0.1):
    y = jnp.asarray(y, float)
    r1 = jnp.asarray(ref, float).reshape(-1)[-1]
    k = max(1, int(round(tail * y.shape[0])))
    return jnp.abs(r1 - jnp.mean(y[-k:]))


def peak_voltage(u):
    return jnp.max(jnp.abs(jnp.asarray(u, float)))


def step_metrics(ts, y, ref, u, *, band: float = 0.02) -> dict:
    """The five metrics of :data:`METRIC_NAMES` (plus ``itae`` and ``effort``) as a dict of
    JAX scalars. ``y``: (n,) response, ``ref``: (n,) reference or its scalar final value,
    ``u``: (n,) or (n, k) voltages."""
    ts = jnp.asarray(ts, float)
    y = jnp.asarray(y, float)
    return {
        "ise": ise(ts, y, ref),
        "overshoot_pct": overshoot_pct(y, ref),
        "settling_time_s": settling_time(ts, y, ref, band),
        "steady_state_error": steady_state_error(y, ref),
        "peak_voltage": peak_voltage(u),
        "itae": itae(ts, y, ref),
        "effort": effort(ts, u),
    }


def to_floats(m: dict) -> dict:
    """Python floats (``None`` for inf/nan, so the dict is valid JSON)."""
    import math

    out = {}
    for k, v in m.items():
        f = float(v)
        out[k] = f if math.isfinite(f) else None
    return out


__all__ = ["METRIC_NAMES", "effort", "ise", "itae", "overshoot_pct", "peak_voltage",
           "settling_time", "step_metrics", "steady_state_error", "to_floats", "trapezoid"]
