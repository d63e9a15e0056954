r"""One Levenberg–Marquardt iteration with geodesic acceleration, as a pure function: the
Jacobian, the damped step and its acceleration, the acceptance test (repeated with more damping
until a step is taken) and the new damping, all in one traced computation (one host round trip
per iteration, and ``vmap`` runs several starts in lockstep).

At ``z`` with residuals ``r`` and Jacobian ``J`` (forward mode: one batched JVP per
parameter, the same pass as the residuals):

    g = Jᵀr,   H = JᵀJ,   A = H + λ·max(diag H)·I
    v = −A⁻¹g                                   (velocity: the damped Gauss–Newton step)
    ρ(δ) = (½‖r‖² − ½‖r(z + δ)‖²) / (−gᵀv − ½vᵀHv)   (actual over the model's reduction)

and when the model does not hold well along ``v`` (ρ(v) < 0.75):

    r_vv = 2·(r(z + v) − r − J·v)               (second derivative of r along v, from that trial)
    a = −A⁻¹Jᵀr_vv,   δ = v + ½a                (geodesic acceleration)

Plain Gauss–Newton steps follow straight lines in parameter space; when the cost's valley is
curved (weakly determined groups that trade off non-linearly against the others, as in every
grey-box fit of a multi-mass drive) the damping has to shrink the steps to the valley's width
and the fit crawls along it. The acceleration is the second-order correction that bends the
step along the valley (Transtrum & Sethna, "Improvements to the Levenberg–Marquardt algorithm
for nonlinear least-squares minimization", 2012); its ``r_vv`` comes from the residuals of the
velocity's own trial, so it costs one more residual evaluation, and only on the iterations
that need it. The accelerated step is tried when ``2‖a‖ ≤ 0.75·‖v‖`` (the correction small
beside the step) and taken when it lowers the cost more than ``v``; a step is taken when
ρ > 1e-4 and the new cost is finite.

A taken step whose cost fell by more than the model predicts (ρ ≥ :data:`RHO_EXTEND`) met
less curvature along it than JᵀJ says: the part of the Hessian JᵀJ leaves out, Σ rᵢ∇²rᵢ, is
negative there, as along a weakly determined direction of a drive whose signals are not yet
explained (a saddle's outflow is the extreme case). Each step then falls short of the minimum
along its own line, and the fit creeps. Such a step is doubled, up to :data:`EXTEND_MAX`
times, while each doubling lowers the cost further (one residual evaluation each).

The damping is Levenberg's (a multiple of the identity, relative to H's largest diagonal
entry) rather than Marquardt's diag(H): in log coordinates every parameter already has the
same units, and diag(H) scaling lets the weakly determined groups take huge steps far from
the optimum, where the fit then stalls. It follows Nielsen (1999): a taken step gives
``λ ← λ·max(1/3, 1 − (2ρ − 1)³)``, ``ν ← 2``; a rejected one ``λ ← λ·ν``, ``ν ← 2ν``, and is
retried at once from the same Jacobian, up to :data:`TRIES` times per iteration. A failed
simulation shows up as non-finite or very large residuals, so its step is rejected and the
damping grows.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

LAMBDA0 = 1e-3
RHO_MIN = 1e-4
# The damping has to fall below the smallest curvature that matters, relative to the largest:
# with groups whose σ span six decades that is 1e-12 and less, so the floor is a few ε (below
# it λ·max(diag H) no longer changes H's largest entries), not the customary 1e-12, at which
# the weakest directions stay damped and the fit's tail converges linearly.
LAMBDA_RANGE = (1e-15, 1e12)
RHO_GOOD = 0.75        # a velocity step the Gauss–Newton model predicts this well is taken as it is
ACCEL_MAX = 0.75       # largest 2‖a‖/‖v‖ of a step that is taken
TRIES = 4              # damped steps tried per Jacobian before the iteration gives up
# A taken step with ρ at least this is doubled while that lowers the cost, at most EXTEND_MAX
# times: ρ scatters about 1 where the model holds; a whole 30 s recording fitted from the
# minimum of its first 3.9 s crept along a weakly determined damping at ρ ≈ 1.2–1.9 for 80
# iterations, where a doubled step gained once or twice more before it overshot
RHO_EXTEND = 1.25
EXTEND_MAX = 5
# curvature, relative to the largest, below which a direction does not count in the decrement:
# the weakest directions that matter are 1e-10 of the largest (groups' σ five decades apart)
DECREMENT_FLOOR = 1e-13


class LMState(NamedTuple):
    lam: jax.Array            # damping λ
    nu: jax.Array             # growth factor of λ after a rejection
    rejections: jax.Array     # iterations in a row in which every step tried was rejected
    step: jax.Array           # largest |δ| of the last step tried
    decrement: jax.Array      # ½gᵀH⁺g at the last Jacobian: what a full Gauss–Newton step would gain
    evaluations: jax.Array    # residual evaluations at trial points so far (Jacobians not counted)


def init(z) -> LMState:
    """The state before the first iteration from ``z`` (its dtypes are the step's, so the
    step compiles once)."""
    f = z.dtype
    return LMState(jnp.array(LAMBDA0, f), jnp.array(2.0, f), jnp.array(0, jnp.int32),
                   jnp.array(jnp.inf, f), jnp.array(jnp.inf, f), jnp.array(0, jnp.int32))


def decrement(g, H):
    r"""The Gauss–Newton decrement ``½ gᵀH⁺g``: the cost reduction the undamped Gauss–Newton
    step predicts, i.e. ``½ δᵀHδ`` with ``δ`` the step to the minimum of the local quadratic
    model. Divided by ``σ̂²`` it is half the squared Mahalanobis distance (in the metric of
    the covariance ``σ̂²H⁻¹``) between ``z`` and that minimum, so that a decrement below
    ``c·σ̂²`` puts every parameter within ``√(2c)`` standard deviations of it.

    Computed as ``½ gᵀ(H + s·I)⁻¹g`` with ``s`` = :data:`DECREMENT_FLOOR` × max diag H (a
    Cholesky solve): directions with no curvature do not count (``g = Jᵀr`` has no component
    there), those with curvature above ``s`` count in full. (An eigendecomposition would give
    the pseudo-inverse exactly, but JAX's CPU ``eigh`` hangs when two threads run it at once,
    ``benchmarks/parallel_starts.py``, and the starts of a batch run on parallel threads:
    :mod:`identification.parallel`.)
    Infinite where the factorisation fails."""
    s = DECREMENT_FLOOR * jnp.max(jnp.diag(H))
    cho = jax.scipy.linalg.cho_factor(H + s * jnp.eye(H.shape[0], dtype=H.dtype))
    d = 0.5 * g @ jax.scipy.linalg.cho_solve(cho, g)
    return jnp.where(jnp.isfinite(d), d, jnp.inf)


def residual_and_jacobian(fn, z, args, basis=None):
    """``fn(z, args)`` and its Jacobian by forward mode, the primal computed once; with
    ``basis`` (k, P), only the directional derivatives along its rows (the Jacobian's columns
    of a part of the parameters, for a Jacobian computed in parts side by side)."""
    basis = jnp.eye(z.shape[0], dtype=z.dtype) if basis is None else basis
    r, cols = jax.vmap(lambda v: jax.jvp(lambda zz: fn(zz, args), (z,), (v,)),
                       out_axes=(None, 1))(basis)
    return r, cols


def step(fn, z, state: LMState, args, tries=TRIES):
    """One iteration from ``z``: ``(z_next, state_next, accepted, r_next, r, J)``: the residuals
    at ``z_next``, and the residuals and Jacobian at ``z`` (what the statistics of a fit need at
    its optimum, from the same compiled function: with ``tries = 0`` (a traced integer, so the
    function is the same) no step is tried and only ``r`` and ``J`` are computed)."""
    return step_from(fn, z, state, args, *residual_and_jacobian(fn, z, args), tries)


def step_from(fn, z, state: LMState, args, r, J, tries=TRIES):
    """:func:`step` given the residuals ``r`` and Jacobian ``J`` at ``z``."""
    g = J.T @ r
    H = J.T @ J
    cost = 0.5 * r @ r
    eye = jnp.eye(z.shape[0], dtype=z.dtype)
    scale = jnp.max(jnp.diag(H))

    # One residual evaluation per pass, so that the simulation is traced (and compiled) once:
    # the first pass of a try evaluates z + v, the second (only when the Gauss–Newton model
    # did not hold well enough, ρ_v < RHO_GOOD) z + δ with the acceleration; after a step is
    # taken with ρ ≥ RHO_EXTEND, each further pass z + 2δ (the extension).
    def attempt(c):
        lam, nu, tries, passes, second, delta, r_v, rho_v, r_next, taken, ext, n_ext, c_best = c
        cho = jax.scipy.linalg.cho_factor(H + lam * scale * eye)
        v = jax.scipy.linalg.cho_solve(cho, -g)
        predicted = -(g @ v + 0.5 * v @ H @ v)
        r_x = fn(z + jnp.where(ext, 2.0 * delta, jnp.where(second, delta, v)), args)
        c_x = 0.5 * r_x @ r_x
        rho_x = (cost - c_x) / jnp.where(predicted > 0, predicted, jnp.inf)
        ok_x = jnp.isfinite(c_x) & (rho_x > RHO_MIN)
        # first pass: the velocity's trial, and from it the acceleration
        r_vv = 2.0 * (r_x - r - J @ v)
        a = jax.scipy.linalg.cho_solve(cho, -(J.T @ r_vv))
        d_acc = v + 0.5 * a
        usable = (jnp.all(jnp.isfinite(d_acc))
                  & (2.0 * jnp.linalg.norm(a) <= ACCEL_MAX * jnp.linalg.norm(v)))
        good = ok_x & (rho_x >= RHO_GOOD)
        go_on = (~second) & ~good & usable
        # second pass: the accelerated step, or the velocity if that was better
        c_v = 0.5 * r_v @ r_v
        ok_v = jnp.isfinite(c_v) & (rho_v > RHO_MIN)
        use_acc = second & ok_x & (~ok_v | (c_x < c_v))
        use_v = jnp.where(second, ~use_acc & ok_v, ~go_on & ok_x)
        taken = use_acc | use_v
        rho = jnp.where(use_acc, rho_x, jnp.where(second, rho_v, rho_x))
        rejected = ~taken & ~go_on
        lam_next = jnp.where(taken, lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3),
                             jnp.where(rejected, lam * nu, lam))
        nu_next = jnp.where(taken, 2.0, jnp.where(rejected, 2.0 * nu, nu))
        delta_next = jnp.where(use_acc, delta, jnp.where(go_on, d_acc, v))
        r_taken = jnp.where(use_acc | ~second, r_x, r_v)
        c_taken = jnp.where(use_acc | ~second, c_x, c_v)
        # the extension's pass: the doubled step kept while it lowers the cost
        longer = jnp.isfinite(c_x) & (c_x < c_best)
        ext_next = jnp.where(ext, longer & (n_ext + 1 < EXTEND_MAX), taken & (rho >= RHO_EXTEND) & (EXTEND_MAX > 0))

        def pick(e, n):
            return jnp.where(ext, e, n)
        return (pick(lam, jnp.clip(lam_next, *LAMBDA_RANGE)), pick(nu, nu_next),
                pick(tries, tries + (~go_on).astype(tries.dtype)), passes + 1, pick(second, go_on),
                pick(jnp.where(longer, 2.0 * delta, delta), delta_next),
                pick(r_v, jnp.where(second, r_v, r_x)), pick(rho_v, jnp.where(second, rho_v, rho_x)),
                pick(jnp.where(longer, r_x, r_next), jnp.where(taken, r_taken, r_next)),
                ext | taken, ext_next, pick(n_ext + 1, jnp.array(0, jnp.int32)),
                pick(jnp.where(longer, c_x, c_best), c_taken))

    f = z.dtype
    carry = (state.lam, state.nu, jnp.array(0, jnp.int32), jnp.array(0, jnp.int32),
             jnp.array(False), jnp.zeros_like(z),
             r, jnp.array(0.0, f), r, jnp.array(False), jnp.array(False), jnp.array(0, jnp.int32),
             jnp.array(jnp.inf, f))
    lam, nu, _, passes, _, delta, _, _, r_next, ok, _, _, _ = jax.lax.while_loop(
        lambda c: ((~c[9]) & (c[2] < tries)) | c[10], attempt, carry)
    new = LMState(lam=lam, nu=nu,
                  rejections=jnp.where(ok, 0, state.rejections + 1).astype(jnp.int32),
                  step=jnp.max(jnp.abs(jnp.where(jnp.isfinite(delta), delta, jnp.inf))),
                  decrement=decrement(g, H), evaluations=state.evaluations + passes)
    return jnp.where(ok, z + delta, z), new, ok, r_next, r, J


__all__ = ["DECREMENT_FLOOR", "EXTEND_MAX", "LMState", "RHO_EXTEND", "decrement", "init", "residual_and_jacobian", "step", "step_from"]
