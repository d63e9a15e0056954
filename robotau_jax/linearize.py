r"""Linearization of a model about an operating point by forward-mode autodiff.

    δẏ = A·δy + B·δu,    A = ∂f/∂y (y*, u*),   B = ∂f/∂u (y*, u*)

computed with ``jax.jacfwd`` on the same pure function the simulator integrates, so the
poles are those of the model being simulated, not of a hand-derived copy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .params import Params

JOINT_BLOCKS = {"base": (0, 1, 2), "horizontal": (3, 4, 5), "vertical": (6, 7, 8)}


def linearize(model, p: Params, y: Float[Array, " ny"], u: Float[Array, "3"] | None = None
              ) -> tuple[Float[Array, "ny ny"], Float[Array, "ny 3"]]:
    """A = ∂f/∂y and B = ∂f/∂u at (y, u)."""
    u = jnp.zeros(3) if u is None else jnp.asarray(u, dtype=float)
    A = jax.jacfwd(lambda yy: model(p, yy, u))(y)
    B = jax.jacfwd(lambda uu: model(p, y, uu))(u)
    return A, B


def joint_block(A, B, joint: str, n_q: int = 9):
    """The rows/columns of one joint's drive (θ1, θ2, link and their rates) in A and B.

    Meaningful where the joint decouples from the others (always for the vertical link;
    for base and horizontal only at rest, where the m2·D and Coriolis terms do not couple).
    """
    if joint not in JOINT_BLOCKS:
        raise ValueError(f"unknown joint {joint!r}; use one of {', '.join(JOINT_BLOCKS)}")
    q = list(JOINT_BLOCKS[joint])
    idx = q + [n_q + k for k in q]
    k = list(JOINT_BLOCKS).index(joint)
    A = np.asarray(A)
    B = np.asarray(B)
    return A[np.ix_(idx, idx)], B[np.ix_(idx, [k])]


def poles(A) -> np.ndarray:
    """Eigenvalues sorted by real part, then imaginary part."""
    ev = np.linalg.eigvals(np.asarray(A))
    return ev[np.lexsort((ev.imag, ev.real))]
