r"""Statistics of a least-squares fit: Gauss–Newton covariance, identifiability, fit errors.

Covariance at the optimum with the residual variance,

    cov(z) = σ̂²·(JᵀJ)⁺,   σ̂² = ‖r‖²/(m − P),

from the SVD J = U·S·Vᵀ of the Jacobian of the noise-scaled residuals. For log coordinates
a parameter's relative standard deviation is the standard deviation of its z.
Identifiability: a direction v_i whose standard deviation σ̂/s_i exceeds ``rel_std_max`` is one
the data cannot pin down; its dominant components name the parameters they cannot separate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from robotau_jax.params import Params

REL_STD_MAX = 0.005          # identifiable: relative standard deviation below 0.5 %


def covariance(J: np.ndarray, r: np.ndarray) -> dict:
    """Gauss–Newton covariance with the residual variance, and the SVD of J."""
    m, P = J.shape
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    dof = max(m - P, 1)
    s2 = float(r @ r) / dof
    tol = s[0] * 1e-13 if s.size else 0.0
    inv = np.where(s > tol, 1.0 / np.where(s > tol, s, 1.0) ** 2, np.inf)
    cov = (Vt.T * np.where(np.isfinite(inv), inv, 0.0)) @ Vt * s2
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    std = np.where(np.any(~np.isfinite(inv)[None, :] & (np.abs(Vt.T) > 1e-8), axis=1), np.inf, std)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    np.fill_diagonal(corr, 1.0)
    return {"cov": cov, "std": std, "corr": corr, "sigma2": s2, "s": s, "Vt": Vt}


def identifiability(names: Sequence[str], groups, stats: dict, rel_std_max: float = REL_STD_MAX,
                    p0: Params | None = None) -> tuple[list[str], list[dict]]:
    """The groups the data determine (relative σ below ``rel_std_max``) and, for the others,
    which combinations the data cannot tell apart and why."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return _identifiability(names, groups, stats, rel_std_max, p0)


def _identifiability(names, groups, stats, rel_std_max, p0):
    s, Vt, std = stats["s"], stats["Vt"], stats["std"]
    sig = math.sqrt(stats["sigma2"])
    identifiable = [n for n, e in zip(names, std) if e < rel_std_max]
    unid: list[dict] = []
    covered: set[str] = set()
    for i in range(len(s) - 1, -1, -1):
        dir_std = sig / s[i] if s[i] > 0 else math.inf
        if dir_std <= rel_std_max:
            continue
        v = Vt[i]
        big = [k for k in np.argsort(-np.abs(v)) if abs(v[k]) >= 0.3] or [int(np.argmax(np.abs(v)))]
        comp = " ".join(f"{v[k]:+.2f}·log({names[k]})" for k in big)
        unid.append({
            "names": [names[k] for k in big],
            "reason": (f"the data determine this direction only to {100 * min(dir_std, 1e9):.3g} % "
                       f"(singular value {s[i] / s[0]:.2e} of the largest): {comp} cannot be told "
                       "apart from the others"),
            "singular_value_ratio": float(s[i] / s[0]),
        })
        covered.update(names[k] for k in big)
    for n, e in zip(names, std):
        if e >= rel_std_max and n not in covered:
            unid.append({"names": [n], "reason": f"poorly determined: relative std {100 * e:.3g} % "
                                                 f"> {100 * rel_std_max:g} %"})
    for g in groups:
        if len(g) > 1:
            share = ""
            if p0 is not None:
                vals = [float(getattr(p0, n)) for n in g]
                share = " (split fixed at the initial ratio " + ":".join(f"{v / sum(vals):.3g}" for v in vals) + ")"
            unid.append({"names": list(g),
                         "reason": f"{' and '.join(g)} enter the equations of motion only as the sum "
                                   f"{' + '.join(g)}; estimated as one base parameter{share}"})
    return identifiable, unid


def relative_errors(sim: np.ndarray, meas: np.ndarray, signals: Sequence[str]) -> dict:
    """100·‖ŷ − y‖/‖y − ȳ‖ per signal (normalized by the signal's variation, not its offset)."""
    out = {}
    for k, c in enumerate(signals):
        y = meas[:, k]
        den = np.linalg.norm(y - y.mean())
        out[c] = float(100 * np.linalg.norm(sim[:, k] - y) / den) if den > 0 else float("nan")
    return out


__all__ = ["REL_STD_MAX", "covariance", "identifiability", "relative_errors"]


def highpass(x, window: int):
    r"""``x − (its centred moving average over ``window`` samples)`` along axis 0: a linear
    high-pass (corner ≈ sample rate / window) applied alike to the simulated and the measured
    signals, so that output error is fitted above the frequencies where a quantized sampled
    loop wanders (the drive holds the arm within a count or two, slowly, in a way no replay
    from exact encoders follows). At the ends the average is over the samples there are.
    Traceable; ``window`` ≤ 1 returns ``x``."""
    import jax.numpy as jnp

    if window <= 1:
        return x
    n = x.shape[0]
    h = window // 2
    cs = jnp.concatenate([jnp.zeros((1,) + x.shape[1:], x.dtype), jnp.cumsum(x, axis=0)])
    i = jnp.arange(n)
    lo, hi = jnp.maximum(i - h, 0), jnp.minimum(i + h + 1, n)
    shape = (n,) + (1,) * (x.ndim - 1)
    return x - (cs[hi] - cs[lo]) / (hi - lo).reshape(shape)

