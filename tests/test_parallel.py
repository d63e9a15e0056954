"""A batch computed in parts on parallel threads equals the batch computed at once (and one
start's LM iteration with its Jacobian in parts, the one computed at once); the LM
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


class _Curve:
    """A small least-squares problem with the attributes ``solve.compiled_solver`` uses."""

    def __init__(self, P=5):
        t = jnp.linspace(0.0, 1.0, 40)
        self.t, self.P, self.m, self._compiled = t, P, t.size, {}
        self.y = sum(jnp.exp(-(k + 1) * t) * (1 + 0.1 * k) for k in range(P))

    def residual(self, z, *, forward=True, scale=1.0):
        return scale * (sum(jnp.exp(z[k]) * jnp.exp(-(k + 1) * self.t) for k in range(self.P)) - self.y)


def test_one_starts_iteration_with_the_jacobian_in_parts_equals_it_in_one(monkeypatch):
    from identification import solve

    Z = jnp.asarray(np.random.default_rng(3).normal(scale=0.3, size=(1, 5)))
    args = (jnp.zeros((1, 5)), jnp.ones(1))
    out = {}
    for w in (1, 2):
        monkeypatch.setattr(parallel, "workers", lambda w=w: w)
        assert len(parallel.column_bases(5)) == w
        init, step = solve.compiled_solver(_Curve(), "lm", 0.0, 1.0, starts=1)
        s = init(Z, args)
        res = []
        z = Z
        for _ in range(3):
            z, s, *rest = step(z, s, args, jnp.asarray(lm.TRIES, jnp.int32))
            res.append((z, rest))
        out[w] = res
    for a, b in zip(jax.tree_util.tree_leaves(out[1]), jax.tree_util.tree_leaves(out[2])):
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-14)


def test_parts_run_from_a_pool_thread_run_there(monkeypatch):
    # a part that splits again: with every pool thread busy on such parts, inner parts queued
    # on the same pool would wait for ever, so they run on the thread that asks for them (the
    # pool here has spare threads, so that the test fails instead of hanging without that)
    import concurrent.futures
    import threading

    monkeypatch.setattr(parallel, "workers", lambda: 2)
    pool = concurrent.futures.ThreadPoolExecutor(4, thread_name_prefix=parallel._PREFIX)
    monkeypatch.setitem(parallel._POOLS, 2, pool)

    def outer(x):
        here = threading.current_thread().name
        return parallel.run_all(lambda y: (y + x, threading.current_thread().name == here), [1, 2])
    try:
        assert parallel.run_all(outer, [10, 20]) == [[(11, True), (12, True)], [(21, True), (22, True)]]
    finally:
        pool.shutdown()
