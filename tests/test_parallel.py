"""A batch computed in parts on parallel threads equals the batch computed at once; the LM
iteration's Gauss–Newton decrement (computed without ``eigh``, which cannot run on two threads
at once) equals the pseudo-inverse formula."""

import jax
import jax.numpy as jnp
import numpy as np

from identification import lm, parallel

jax.config.update("jax_enable_x64", True)


def test_a_batch_in_parts_equals_the_batch_at_once(monkeypatch):
    monkeypatch.setattr(parallel, "workers", lambda: 2)
    f = jax.jit(jax.vmap(lambda z, c, s: (jnp.sin(z) * c[:, None] + s, {"n": jnp.sum(z)}),
                         in_axes=(0, 0, None)))
    for n in (1, 2, 5, 8):
        z = jnp.asarray(np.random.default_rng(n).normal(size=(n, 3)))
        c = jnp.arange(n, dtype=float)[:, None] + jnp.zeros((n, 2))
        whole = f(z, c, jnp.asarray(0.5))
        parts = parallel.batched(f, (z, c), (jnp.asarray(0.5),), n)
        assert jax.tree_util.tree_structure(parts) == jax.tree_util.tree_structure(whole)
        for a, b in zip(jax.tree_util.tree_leaves(parts), jax.tree_util.tree_leaves(whole)):
            assert a.shape == b.shape
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-15)
        # parts of a given size: a batch smaller than one part is padded to it too
        sized = parallel.batched(f, (z, c), (jnp.asarray(0.5),), n, size=4)
        np.testing.assert_allclose(np.asarray(sized[0]), np.asarray(whole[0]), rtol=1e-15)
    # an odd batch is padded to equal parts (one compiled shape), the padding dropped
    k, b = parallel.parts(5)
    assert (k, b) == (2, 3)
    pieces = parallel.split(jnp.arange(5.0), k, b)
    assert [p.tolist() for p in pieces] == [[0.0, 1.0, 2.0], [3.0, 4.0, 4.0]]
    assert parallel.join(pieces, 5).tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert parallel.run_all(lambda x: x * 2, [1, 2, 3]) == [2, 4, 6]


def test_the_decrement_is_the_pseudo_inverse_formula_over_ten_decades_of_curvature():
    rng = np.random.default_rng(1)
    J = rng.normal(size=(400, 12)) * np.exp(np.linspace(0.0, -11.5, 12))
    J[:, 7] = J[:, 6]                       # a direction without curvature
    r = rng.normal(size=400)
    g, H = J.T @ r, J.T @ J
    exact = 0.5 * g @ np.linalg.pinv(H, rcond=1e-14) @ g
    d = float(lm.decrement(jnp.asarray(g), jnp.asarray(H)))
    assert abs(d / exact - 1) < 1e-3
    assert float(lm.decrement(jnp.zeros(12), jnp.asarray(H))) == 0.0
