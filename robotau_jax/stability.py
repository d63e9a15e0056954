r"""The largest step an explicit Runge–Kutta solver may take on the belt modes.

An explicit RK method applied to ``ẏ = λy`` multiplies the solution by its stability
polynomial per step,

    y_{n+1} = R(hλ)·y_n,     R(z) = 1 + Σ_{k≥1} γ_k z^k,   γ_k = bᵀ A^{k-1} 1

(A, b its Butcher tableau). The ROBOTAU drives have belt modes of 1e3 rad/s, so the
adaptive solver is limited by stability, not accuracy, and its step-size controller sits at
the edge of the stability region, stepping past it now and then. The solution does not
notice: the belt modes carry almost nothing, and the error estimate pulls the step back
once they grow. The *derivative* of the solution does: differentiating the solve
(reverse or forward mode) holds the step sequence fixed, and every step with
``|R(hλ)| > 1`` multiplies the sensitivity of that mode. Over the bench's 16 s run this
made the reverse-mode gradient 1e74–1e83 against central differences of 1e-13–1e-6
(``python benchmarks/bench.py``, docs/benchmarks.md; ``tests/test_adjoint.py`` checks a 6 s run).

The remedy is a cap on the step: ``h ≤ safety · h_stable`` with h_stable the largest h with
``|R(hλ)| ≤ 1`` for every decaying eigenvalue λ of the vector field's Jacobian at the start
(rounded down to a power of 2^(1/8), see :func:`max_stable_step`): the step at which an
adaptive solver would otherwise hover, accepting and rejecting steps at the region's edge.

Eigenvalues with Re λ ≥ 0 (growing modes, or undamped ones) are left out: the exact
solution does not decay there either. Along rays close to the imaginary axis the region's
boundary comes close to the origin (Tsit5: |R(i·y)| − 1 = 1.3e-4 at y = 1), so the radius
is floored at ``R_MIN = 1``, where an undamped mode grows by at most 1.3e-4 per step.
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Complex, Float

SAFETY = 0.95
R_MIN = 1.0
GRID = 8          # the cap is rounded down to a power of 2^(1/GRID)
_R_GRID = np.linspace(0.0, 8.0, 801)[1:]   # radii searched along each eigenvalue's ray


def stability_coefficients(solver: diffrax.AbstractSolver) -> np.ndarray | None:
    """γ_0..γ_s of the stability polynomial of an explicit RK solver, or None if it is not one."""
    tab = getattr(solver, "tableau", None)
    if not isinstance(solver, diffrax.AbstractERK) or tab is None:
        return None
    s = len(tab.b_sol)
    a = np.zeros((s, s))
    for i, row in enumerate(tab.a_lower):
        a[i + 1, : len(row)] = row
    b = np.asarray(tab.b_sol, dtype=float)
    gam = [1.0]
    v = np.ones(s)
    for _ in range(s):
        gam.append(float(b @ v))
        v = a @ v
    return np.asarray(gam)


def stable_radius(gam: np.ndarray, lam: Complex[Array, " n"]) -> Float[Array, " n"]:
    """Per eigenvalue: the first |hλ| along its ray where |R| exceeds 1 (inf if Re λ ≥ 0)."""
    grid = jnp.asarray(_R_GRID)
    d = lam / jnp.where(jnp.abs(lam) > 0, jnp.abs(lam), 1.0)
    z = grid[:, None] * d[None, :]                                  # (grid, n)
    r = jnp.polyval(jnp.asarray(gam[::-1]), z)
    out = jnp.abs(r) > 1.0
    first = jnp.argmax(out, axis=0)
    radius = jnp.where(jnp.any(out, axis=0), grid[jnp.maximum(first - 1, 0)], grid[-1])
    return jnp.where(jnp.real(lam) < 0, jnp.maximum(radius, R_MIN), jnp.inf)


def max_stable_step(field, t0, state0, args, solver: diffrax.AbstractSolver,
                    safety: float = SAFETY) -> Float[Array, ""]:
    r"""``safety · min_λ r(λ)/|λ|`` over the eigenvalues of ∂field/∂y at ``(t0, state0)``,
    rounded down to a power of 2^(1/GRID).

    ``field(t, state, args)`` is the vector field diffrax integrates (any pytree state);
    inf for solvers without a stability polynomial (implicit ones) or a field with no
    decaying mode. Not differentiated: a step-size cap is a solver setting. The rounding
    makes it piecewise constant in the parameters, so that rounding noise in the eigenvalues
    (a batch split differently over devices) cannot move the step sequence, and so that the
    derivative of the solve, which holds the cap fixed, is the derivative of the solution.
    """
    gam = stability_coefficients(solver)
    if gam is None:
        return jnp.asarray(jnp.inf)
    flat, unravel = ravel_pytree(state0)
    args = jax.lax.stop_gradient(args)
    jac = jax.jacfwd(lambda y: ravel_pytree(field(t0, unravel(y), args))[0])(jax.lax.stop_gradient(flat))
    lam = jnp.linalg.eigvals(jac)
    h = stable_radius(gam, lam) / jnp.maximum(jnp.abs(lam), 1e-300)
    h = jax.lax.stop_gradient(safety * jnp.min(h))
    return jnp.where(jnp.isfinite(h), 2.0 ** (jnp.floor(GRID * jnp.log2(h)) / GRID), h)


__all__ = ["SAFETY", "max_stable_step", "stability_coefficients", "stable_radius"]
