"""The Levenberg–Marquardt step on small least-squares problems with known minima."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identification import lm

jax.config.update("jax_enable_x64", True)


def _iterations_to(fn, z0, z_min, tol=1e-8, max_iter=300):
    """LM iterations from ``z0`` until every coordinate is within ``tol`` of ``z_min``."""
    step = jax.jit(lambda z, s: lm.step(fn, z, s, None))
    z = jnp.asarray(z0, jnp.float64)
    s = lm.init(z)
    for i in range(1, max_iter + 1):
        z, s, *_ = step(z, s)
        if np.max(np.abs(np.asarray(z) - z_min)) < tol:
            return i
    return None


def test_a_step_along_negative_curvature_is_extended_while_the_cost_falls():
    # ½(1 − z²)² + ½ε²z² with ε² = 1.9: z = 0 is a maximum (curvature ε² − 2 = −0.1) that
    # Gauss–Newton sees as a minimum (curvature ε²), so every step leaves it by 5 % of z; the
    # minimum is at z² = 1 − ε²/2 = 0.05. From z = 1e-3 undoubled steps take 176 iterations
    # to come within 1e-4 of it, the doubled ones 11.
    eps = np.sqrt(1.9)

    def fn(z, _):
        return jnp.stack([1.0 - z[0] ** 2, eps * z[0]])
    its = _iterations_to(fn, [1e-3], [np.sqrt(0.05)], tol=1e-4)
    assert its is not None and its <= 15, its


@pytest.mark.parametrize("z0", [(-1.2, 1.0), (0.0, 0.0), (3.0, -2.0)])
def test_rosenbrock_converges_to_its_minimum(z0):
    def fn(z, _):
        return jnp.stack([10.0 * (z[1] - z[0] ** 2), 1.0 - z[0]])
    its = _iterations_to(fn, z0, [1.0, 1.0])
    assert its is not None and its <= 40, its
