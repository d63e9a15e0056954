r"""Independent computations on the machine's cores.

XLA on a CPU runs one computation on one core: the simulations of a batch of starts, vmapped
into one computation, run one after the other on that core, however many the machine has.
JAX releases the interpreter lock while a computation runs, so the parts of a batch
dispatched from as many threads run side by side. On an accelerator a vmapped batch is
already parallel, and there the batch is computed as one. A single start's forward-mode
Jacobian is split the same way, by its columns (:func:`column_bases`): each part one
computation with its share of the tangents.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp

_POOLS: dict[int, ThreadPoolExecutor] = {}     # by their number of threads
_PREFIX = "robotau"


def workers() -> int:
    """The number of parts a batch is split into: the cores this process may use on a CPU
    backend, 1 on an accelerator."""
    if jax.default_backend() != "cpu":
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:                     # not on Linux
        return max(1, os.cpu_count() or 1)


def run_all(fn: Callable, items: Sequence) -> list:
    """``[fn(x) for x in items]``, each on its own thread (at most :func:`workers` at a time),
    every result computed (``block_until_ready``) before it is returned."""
    k = min(workers(), len(items))
    # from a part already running on a pool thread: its own pool's threads may all be busy
    # waiting on such parts, so these items run here, one after the other
    if k <= 1 or threading.current_thread().name.startswith(_PREFIX):
        return [jax.block_until_ready(fn(x)) for x in items]
    if k not in _POOLS:
        _POOLS[k] = ThreadPoolExecutor(max_workers=k, thread_name_prefix=_PREFIX)
    futures = [_POOLS[k].submit(lambda x=x: jax.block_until_ready(fn(x))) for x in items]
    return [f.result() for f in futures]


def parts(n: int, size: int | None = None) -> tuple[int, int]:
    """``(k, b)``: a batch of ``n`` split into ``k`` parts of ``b`` (the last padded): one
    part per core, or parts of ``size`` (several batches on one problem then run through one
    compiled function)."""
    if size is not None:
        return -(-n // size), size
    k = max(1, min(workers(), n))
    return k, -(-n // k)


def column_bases(P: int) -> list:
    """The tangents of a P-column forward-mode Jacobian in one part per core: ``k`` arrays of
    ``b`` rows of the identity (``k·b ≥ P``, the last part padded with zero rows, so that every
    part has one shape and one compiled function serves them all)."""
    k, b = parts(P)
    eye = jnp.eye(k * b, P)
    return [eye[i * b:(i + 1) * b] for i in range(k)]


def split(tree, k: int, b: int) -> list:
    """The leading axis of every array of ``tree`` cut into ``k`` parts of ``b`` rows, the
    last part padded with copies of the last row (so that every part has one shape, and one
    compiled function serves them all)."""
    def pad(x):
        x = jnp.asarray(x)
        extra = k * b - x.shape[0]
        return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)]) if extra > 0 else x
    padded = jax.tree_util.tree_map(pad, tree)
    return [jax.tree_util.tree_map(lambda x, i=i: x[i * b:(i + 1) * b], padded) for i in range(k)]


def join(results: list, n: int):
    """The parts' results put back together: every array concatenated along its leading
    axis and cut to ``n`` rows (the padding dropped)."""
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs)[:n], *results)


def batched(fn: Callable, batch, shared: tuple, n: int, size: int | None = None):
    """``fn(*batch, *shared)`` for a ``batch`` (a tuple of pytrees whose arrays share a leading
    axis of ``n``), the batch's parts (:func:`parts`) computed side by side; ``fn`` has to work
    on a part of the batch as on the whole (a vmapped function)."""
    k, b = parts(n, size)
    if k == 1 and b == n:
        return fn(*batch, *shared)
    return join(run_all(lambda part: fn(*part, *shared), split(batch, k, b)), n)


__all__ = ["batched", "column_bases", "join", "parts", "run_all", "split", "workers"]
