r"""One Levenberg–Marquardt iteration, as a pure function: the Jacobian, the damped step, its
acceptance and the new damping, all in one traced computation (one host round trip per
iteration, and ``vmap`` runs several starts in lockstep).

At ``z`` with residuals ``r`` and Jacobian ``J`` (forward mode: one batched JVP per
parameter, the same pass as the residuals):

    g = Jᵀr,   H = JᵀJ,   (H + λ·max(diag H)·I)·δ = −g
    ρ = (½‖r‖² − ½‖r(z + δ)‖²) / (−gᵀδ − ½δᵀHδ)          (actual over predicted reduction)

The damping is Levenberg's (a multiple of the identity, relative to H's largest diagonal
entry) rather than Marquardt's diag(H): in log coordinates every parameter already has the
same units, and diag(H) scaling lets the weakly determined groups take huge steps far from
the optimum, where the fit then stalls. The step is taken when ρ > 1e-4 and the new cost is finite; the damping then follows
Nielsen (1999): ``λ ← λ·max(1/3, 1 − (2ρ − 1)³)``, ``ν ← 2``; a rejected step gives
``λ ← λ·ν``, ``ν ← 2ν``. A failed simulation shows up as non-finite or very large residuals,
so its step is rejected and the damping grows.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

LAMBDA0 = 1e-3
RHO_MIN = 1e-4
LAMBDA_RANGE = (1e-12, 1e12)


class LMState(NamedTuple):
    lam: jax.Array            # damping λ
    nu: jax.Array             # growth factor of λ after a rejection
    rejections: jax.Array     # rejected steps in a row
    step: jax.Array           # largest |δ| of the last step tried
    decrement: jax.Array      # ½gᵀH⁺g at the last Jacobian: what a full Gauss–Newton step would gain


def init(z) -> LMState:
    """The state before the first iteration from ``z`` (its dtypes are the step's, so the
    step compiles once)."""
    f = z.dtype
    return LMState(jnp.array(LAMBDA0, f), jnp.array(2.0, f), jnp.array(0, jnp.int32),
                   jnp.array(jnp.inf, f), jnp.array(jnp.inf, f))


def decrement(g, H):
    r"""The Gauss–Newton decrement ``½ gᵀH⁺g``: the cost reduction the undamped Gauss–Newton
    step predicts, i.e. ``½ δᵀHδ`` with ``δ`` the step to the minimum of the local quadratic
    model. Divided by ``σ̂²`` it is half the squared Mahalanobis distance (in the metric of
    the covariance ``σ̂²H⁻¹``) between ``z`` and that minimum, so that a decrement below
    ``c·σ̂²`` puts every parameter within ``√(2c)`` standard deviations of it. Directions
    with no curvature (pseudo-inverse) do not count."""
    w, V = jnp.linalg.eigh(H)
    tol = jnp.finfo(H.dtype).eps * H.shape[0] * jnp.maximum(jnp.max(w), 0.0)
    proj = V.T @ g
    return 0.5 * jnp.sum(jnp.where(w > tol, proj ** 2 / jnp.where(w > tol, w, 1.0), 0.0))


def residual_and_jacobian(fn, z, args):
    """``fn(z, args)`` and its Jacobian by forward mode, the primal computed once."""
    basis = jnp.eye(z.shape[0], dtype=z.dtype)
    r, cols = jax.vmap(lambda v: jax.jvp(lambda zz: fn(zz, args), (z,), (v,)),
                       out_axes=(None, 1))(basis)
    return r, cols


def step(fn, z, state: LMState, args):
    """One iteration from ``z``: ``(z_next, state_next, accepted, r_next, r, J)``: the residuals
    at ``z_next``, and the residuals and Jacobian at ``z`` (what the statistics of a fit need at
    its optimum, from the same compiled function)."""
    r, J = residual_and_jacobian(fn, z, args)
    g = J.T @ r
    H = J.T @ J
    damping = state.lam * jnp.max(jnp.diag(H))
    delta = jnp.linalg.solve(H + damping * jnp.eye(z.shape[0], dtype=z.dtype), -g)
    r_try = fn(z + delta, args)
    cost, cost_try = 0.5 * r @ r, 0.5 * r_try @ r_try
    predicted = -(g @ delta + 0.5 * delta @ H @ delta)
    rho = (cost - cost_try) / jnp.where(predicted > 0, predicted, jnp.inf)
    ok = jnp.isfinite(cost_try) & jnp.all(jnp.isfinite(delta)) & (rho > RHO_MIN)
    lam = jnp.where(ok, state.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3),
                    state.lam * state.nu)
    new = LMState(lam=jnp.clip(lam, *LAMBDA_RANGE), nu=jnp.where(ok, 2.0, 2.0 * state.nu),
                  rejections=jnp.where(ok, 0, state.rejections + 1).astype(jnp.int32),
                  step=jnp.max(jnp.abs(jnp.where(jnp.isfinite(delta), delta, jnp.inf))),
                  decrement=decrement(g, H))
    return jnp.where(ok, z + delta, z), new, ok, jnp.where(ok, r_try, r), r, J


__all__ = ["LMState", "decrement", "init", "residual_and_jacobian", "step"]
