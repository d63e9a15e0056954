r"""How the estimated parameters are represented: base groups and log-space coordinates.

Base parameters. Quantities that enter the equations of motion only as sums (Jm + Jp1,
Jp2 + Jp3, cm + c1 on each drive) are one parameter, ``g = Σ members``; the 33 unknowns
the thesis leaves open (:data:`robotau_jax.params.UNKNOWN_NAMES`) have 24 base groups,
8 per drive (:data:`BASE_GROUPS_UNKNOWN`).

Coordinates. A group is estimated through ``z = log(g/g₀)``: ``g = g₀·exp(z)``, with the split
between its members fixed at the initial ratio, so every value stays positive and a unit of
z is the same relative change for a stiffness of 1e4 and an inertia of 1e-5. Free
parameters that are fractions use a logit, signed ones the identity (:func:`to_free`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from robotau_jax.params import JOINTS, PARAM_NAMES, UNKNOWN_NAMES, Params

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
        raise ValueError(f"estimate: unknown parameter name(s) {bad}; valid names: "
                         f"{', '.join(PARAM_NAMES)} (the thesis's unknowns: {', '.join(UNKNOWN_NAMES)};"
                         " or 'unknown')")
    dup = sorted(set(n for n in names if names.count(n) > 1))
    if dup:
        raise ValueError(f"estimate: parameter(s) {dup} named more than once")
    if not groups:
        raise ValueError("estimate: no parameter named")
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


def scale_groups(p0: Params, groups: Sequence[Sequence[str]], z) -> Params:
    """``p0`` with every member of group k multiplied by ``exp(z[k])`` (traceable)."""
    return p0.replace(**{n: getattr(p0, n) * jnp.exp(z[k]) for k, g in enumerate(groups) for n in g})


def group_initial_values(p0: Params, groups: Sequence[Sequence[str]]) -> np.ndarray:
    """g₀ per group (the sum of its members in ``p0``); they must be positive (log space)."""
    g0 = []
    for g in groups:
        vals = [float(getattr(p0, n)) for n in g]
        bad = [n for n, v in zip(g, vals) if v <= 0]
        if bad:
            raise ValueError(f"estimate: initial value of {bad} is {min(vals)}; parameters are "
                             "estimated in log space and need a positive starting value")
        g0.append(sum(vals))
    return np.asarray(g0)


def start_points(P: int, n_starts: int, spread: float, seed: int) -> np.ndarray:
    """Start 0 is the initial guess; the others are log-uniform within a factor ``spread``."""
    if not (math.isfinite(spread) and spread >= 1):
        raise ValueError(f"start points: the spread is a factor >= 1 (starts within ×[1/spread, "
                         f"spread]); got {spread}")
    if n_starts < 1:
        raise ValueError(f"start points: at least one start; got {n_starts}")
    rng = np.random.default_rng(seed)
    Z = rng.uniform(-math.log(spread), math.log(spread), size=(n_starts, P))
    Z[0] = 0.0
    return Z


def to_free(names, values: dict, *, signed=frozenset(), fraction=frozenset()):
    """Unconstrained coordinates of ``values`` in ``names`` order: log for positive values,
    logit for ``fraction`` names, identity for ``signed`` names."""
    out = []
    for n in names:
        v = jnp.asarray(values[n], dtype=jnp.float64)
        if n in signed:
            out.append(v)
        elif n in fraction:
            out.append(jnp.log(v) - jnp.log1p(-v))
        else:
            out.append(jnp.log(v))
    return jnp.stack(out)


def from_free(names, z, *, signed=frozenset(), fraction=frozenset()) -> dict:
    """Inverse of :func:`to_free`."""
    out = {}
    for i, n in enumerate(names):
        if n in signed:
            out[n] = z[i]
        elif n in fraction:
            out[n] = jax.nn.sigmoid(z[i])
        else:
            out[n] = jnp.exp(z[i])
    return out


def dphys_dfree(names, z, *, signed=frozenset(), fraction=frozenset()):
    """Derivative of each physical value with respect to its free coordinate."""
    d = []
    for i, n in enumerate(names):
        if n in signed:
            d.append(jnp.ones_like(z[i]))
        elif n in fraction:
            s = jax.nn.sigmoid(z[i])
            d.append(s * (1 - s))
        else:
            d.append(jnp.exp(z[i]))
    return jnp.stack(d)


def signed_log(values: dict) -> tuple[dict, dict]:
    """Log-magnitudes and signs of a dict of arrays (e.g. controller gains, whose signs are
    fixed by the design and whose magnitudes span decades): ``v = sign·exp(θ)``; zeros map to
    θ = 0 and stay zero through :func:`from_signed_log`'s ``free`` mask."""
    return ({k: jnp.log(jnp.abs(jnp.where(v == 0, 1.0, v))) for k, v in values.items()},
            {k: jnp.sign(v) for k, v in values.items()})


def from_signed_log(theta: dict, signs: dict, fixed: dict, free: dict) -> dict:
    """Inverse of :func:`signed_log` where ``free``; ``fixed`` values elsewhere."""
    return {k: jnp.where(free[k], signs[k] * jnp.exp(theta[k]), fixed[k]) for k in fixed}


__all__ = ["BASE_GROUPS_UNKNOWN", "SUMS", "dphys_dfree", "from_free", "group_initial_values",
           "from_signed_log", "group_name", "parse_estimate", "scale_groups", "signed_log",
           "start_points", "to_free"]
