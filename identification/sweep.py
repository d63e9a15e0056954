r"""jit-batched parameter sweeps: one compiled, vmapped simulation over many parameter sets.

A sweep is a table of parameter sets (a grid, or random draws) over some of the
:class:`~robotau_jax.params.Params` leaves, evaluated by *one* jit-compiled function

    metrics = shard_map(vmap(member))(params_chunk)

where ``member(p) -> {name: scalar}`` simulates one parameter set and reduces its trajectory to a
few numbers (step-response metrics, tracking error). The batch is cut into fixed-size chunks
(bounded memory, one compilation), and each chunk's batch axis is sharded over every JAX device
with :class:`jax.sharding.NamedSharding` on a 1-D mesh; ``shard_map`` lets each device run its own
vmapped ``while`` loop, so a device stops when *its* members are done and no collective runs per
solver step. A chunk that does not divide evenly is padded with copies of its last member.

Failures are per member: every simulation runs with ``throw=False``; a member that hits the step
limit or goes non-finite gets ``ok = 0`` and NaN metrics, and, since vmap keeps members
independent, the other members' results are unchanged (``tests/test_sweep.py`` checks this).

Multi-host: call ``jax.distributed.initialize(...)`` in every process before the sweep
(``robotau sweep --coordinator … --num-processes … --process-id …``); ``jax.devices()`` then
lists every host's devices, every process builds the same parameter table (grids are
deterministic and random draws are seeded), each feeds only its addressable shards
(:func:`jax.make_array_from_callback`) and the results are gathered to every process.

Step responses are scored with the control issue's metrics (``robotau_jax.metrics``: ``ise``,
``overshoot_pct``, ``settling_time_s``, ``steady_state_error``, ``peak_voltage``); every run
starts from the plant's static equilibrium under gravity
(``robotau_jax.controllers.static_equilibrium``).
"""

from __future__ import annotations

import math
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from robotau_jax import metrics
from robotau_jax.controllers import PID
from robotau_jax.drive import motor_to_link_ratio
from robotau_jax.equilibrium import hold_voltage, static_equilibrium
from robotau_jax.inputs import ConstantInput, SampledInput, joint_index
from robotau_jax.layout import LINK, MOTOR, N_Q, OPERATING_POINT
from robotau_jax.params import PARAM_NAMES, Params
from robotau_jax.references import CosineReference, StepReference
from robotau_jax.simulate import simulate

from .io import DataError, resume_checkpoint, save_checkpoint
from .progress import progress_bar as _bar

BATCH_AXIS = "batch"
MAX_MEMBERS = 1_000_000     # parameter sets in one sweep (a grid or random draws)


# --- the parameter table --------------------------------------------------------------------
@dataclass(frozen=True)
class ParamSpec:
    """One swept parameter: ``NAME=LO:HI:N`` (N points on a grid) or ``NAME=LO:HI`` (draws)."""

    name: str
    lo: float
    hi: float
    n: int | None = None


_SPEC = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*=\s*([^:]+):([^:]+)(?::([^:]+))?\s*$")


def parse_param(text: str, *, need_n: bool = True) -> ParamSpec:
    """Parse ``NAME=LO:HI:N``; errors name the offending part and list the valid names."""
    m = _SPEC.match(text)
    if not m:
        raise ValueError(f"parameter spec {text!r}: expected NAME=LO:HI:N (e.g. KT2v=1e4:4e4:5)")
    name, lo_s, hi_s, n_s = m.groups()
    if name not in PARAM_NAMES:
        raise ValueError(f"parameter spec {text!r}: unknown parameter {name!r}. "
                         f"Valid names: {', '.join(PARAM_NAMES)}")
    try:
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise ValueError(f"parameter spec {text!r}: LO and HI must be numbers") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"parameter spec {text!r}: LO and HI must be finite")
    if lo > hi:
        raise ValueError(f"parameter spec {text!r}: LO ({lo:g}) is above HI ({hi:g})")
    n = None
    if n_s is not None:
        try:
            n = int(n_s)
        except ValueError:
            raise ValueError(f"parameter spec {text!r}: N must be an integer, got {n_s!r}") from None
        if n < 1:
            raise ValueError(f"parameter spec {text!r}: N must be at least 1")
        if n == 1 and lo != hi:
            raise ValueError(f"parameter spec {text!r}: N = 1 needs LO == HI")
    elif need_n:
        raise ValueError(f"parameter spec {text!r}: missing N (NAME=LO:HI:N); only random samples draw "
                         "take NAME=LO:HI")
    return ParamSpec(name, lo, hi, n)


def _check_specs(specs: Sequence[ParamSpec], log: bool) -> None:
    if not specs:
        raise ValueError("give at least one --param NAME=LO:HI:N")
    names = [s.name for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"sweep: parameter(s) {dup} given more than once")
    if log:
        bad = [s.name for s in specs if s.lo <= 0]
        if bad:
            raise ValueError(f"a logarithmic sweep needs LO > 0; not so for {bad}")


def grid(specs: Sequence[ParamSpec], log: bool = False) -> dict[str, np.ndarray]:
    """The full factorial grid, flattened in C order (last parameter fastest)."""
    _check_specs(specs, log)
    axes = []
    for s in specs:
        if s.n is None:
            raise ValueError(f"parameter {s.name}: a grid needs N (NAME=LO:HI:N)")
        axes.append(np.geomspace(s.lo, s.hi, s.n) if log else np.linspace(s.lo, s.hi, s.n))
    size = math.prod(s.n for s in specs)
    if size > MAX_MEMBERS:
        sizes = " × ".join(f"{sp.name} {sp.n}" for sp in specs)
        raise ValueError(f"the grid ({sizes}) has {size:.3g} parameter sets; at most {MAX_MEMBERS:.0e} "
                         "in one sweep")
    mesh = np.meshgrid(*axes, indexing="ij")
    return {s.name: m.ravel() for s, m in zip(specs, mesh)}


def random_samples(specs: Sequence[ParamSpec], n: int, log: bool = False,
                   seed: int = 0) -> dict[str, np.ndarray]:
    """``n`` independent uniform (or log-uniform with ``log``) draws in each ``[LO, HI]``."""
    _check_specs(specs, log)
    if n < 1:
        raise ValueError("the number of random samples must be at least 1")
    if n > MAX_MEMBERS:
        raise ValueError(f"{n} random samples; at most {MAX_MEMBERS:.0e} in one sweep")
    rng = np.random.default_rng(seed)
    out = {}
    for s in specs:
        u = rng.random(n)
        out[s.name] = (np.exp(np.log(s.lo) + u * (np.log(s.hi) - np.log(s.lo))) if log
                       else s.lo + u * (s.hi - s.lo))
    return out


def batch_size(values: Mapping[str, np.ndarray]) -> int:
    sizes = {len(np.atleast_1d(v)) for v in values.values()}
    if len(sizes) != 1:
        raise ValueError(f"parameter columns have different lengths {sorted(sizes)}")
    return sizes.pop()


def stack_params(base: Params, values: Mapping[str, np.ndarray]) -> Params:
    """A batched ``Params``: every leaf a float64 array of shape ``(B,)`` (swept or broadcast)."""
    b = batch_size(values)
    unknown = sorted(set(values) - set(PARAM_NAMES))
    if unknown:
        raise ValueError(f"unknown parameter name(s) {unknown}")
    leaves = {n: np.broadcast_to(np.asarray(values.get(n, getattr(base, n)), float), (b,)).copy()
              for n in PARAM_NAMES}
    return Params(**leaves)


def take(batched: Params, idx) -> Params:
    return jax.tree.map(lambda a: np.asarray(a)[idx], batched)


def member(batched: Params, k: int) -> Params:
    """Member ``k`` of a batched ``Params`` as plain floats."""
    return jax.tree.map(lambda a: float(np.asarray(a)[k]), batched)


# --- chunked, sharded, vmapped evaluation ---------------------------------------------------
def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every JAX device, on every host)."""
    devs = np.asarray(jax.devices() if devices is None else list(devices))
    return Mesh(devs, (BATCH_AXIS,))


def batched_function(member_fn: Callable[[Params], dict], mesh: Mesh):
    """``jit(shard_map(vmap(member_fn)))`` over the mesh's batch axis."""
    spec = P(BATCH_AXIS)
    fn = jax.shard_map(jax.vmap(member_fn), mesh=mesh, in_specs=spec, out_specs=spec,
                       check_vma=False)
    return jax.jit(fn)


def _global_array(host: np.ndarray, sharding: NamedSharding):
    # every process holds the whole host table; each feeds only its addressable shards
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def _to_host(x) -> np.ndarray:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


SAVE_EVERY_S = 10.0         # a sweep's checkpoint (every finished member) is rewritten at most this often
CHECKPOINT_KEYS = ("fingerprint", "done", "names")


def _resumed(checkpoint: Path, fp: str, total: int, chunk: int) -> tuple[int, dict | None]:
    """The members a sweep's checkpoint holds and their outputs, refused (naming it) where it
    belongs to another sweep or does not hold whole chunks of this one."""
    ck = resume_checkpoint(checkpoint, fp, CHECKPOINT_KEYS,
                           "sweep (parameters, members, options or devices differ)")
    if ck is None:
        return 0, None
    done, names = int(ck["done"]), [str(n) for n in np.atleast_1d(ck["names"])]
    if not (0 < done <= total and (done % chunk == 0 or done == total)) or any(
            np.shape(ck.get(f"out_{n}")) != (done,) for n in names):
        raise DataError(f"{checkpoint}: the checkpoint is incomplete (members); delete it to start "
                        "over, or run without --resume")
    return done, {n: ck[f"out_{n}"] for n in names}


def evaluate(member_fn: Callable[[Params], dict], batched: Params, *, chunk_size: int = 64,
             devices=None, progress: Callable[[int, int], None] | None = None,
             compiled=None, checkpoint: str | os.PathLike | None = None, resume: bool = False,
             fingerprint: str = "") -> dict[str, np.ndarray]:
    """Evaluate ``member_fn`` on every member of ``batched`` (leaves of shape ``(B,)``).

    Chunks of ``chunk_size`` members (rounded up to a multiple of the device count, and down to
    the batch when it is smaller) are sharded over ``devices``; the jitted function is compiled
    once. ``progress(done, total)`` is called after each chunk. Returns ``{name: (B,) array}``.

    ``checkpoint``: a ``.npz`` holding every finished member's outputs, rewritten at most every
    :data:`SAVE_EVERY_S` seconds and when the loop is interrupted (Ctrl-C); with ``resume`` the
    sweep continues after the members it holds, with the same results as a run through.
    ``fingerprint`` names what the members are (the caller's table and options); a
    checkpoint of another sweep is refused. One process only: a multi-host sweep keeps none.
    """
    mesh = make_mesh(devices)
    n_dev = mesh.devices.size
    total = int(np.asarray(batched.Jmb).shape[0])
    chunk = max(1, min(int(chunk_size), total))
    chunk = -(-chunk // n_dev) * n_dev
    fn = batched_function(member_fn, mesh) if compiled is None else compiled
    sharding = NamedSharding(mesh, P(BATCH_AXIS))
    host = jax.tree.map(np.asarray, batched)
    checkpoint = None if checkpoint is None or jax.process_count() > 1 else Path(checkpoint)
    fp = f"{fingerprint}:{total}:{chunk}:{n_dev}"
    outs: list[dict] = []
    first = 0
    if resume and checkpoint is not None:
        first, held = _resumed(checkpoint, fp, total, chunk)
        if held is not None:
            outs.append(held)
            if progress is not None:
                progress(first, total)

    def save(done: int) -> None:
        if checkpoint is not None and done > 0:
            names = list(outs[0])
            save_checkpoint(checkpoint, fingerprint=fp, done=done, names=np.asarray(names),
                            **{f"out_{n}": np.concatenate([o[n] for o in outs]) for n in names})

    done, saved_at = first, time.monotonic()
    try:
        for start in range(first, total, chunk):
            stop = min(start + chunk, total)
            idx = np.arange(start, start + chunk)
            idx = np.minimum(idx, stop - 1)          # pad with copies of the last member
            part = jax.tree.map(lambda a: _global_array(a[idx], sharding), host)
            res = fn(part)
            res = jax.tree.map(_to_host, res)
            outs.append({k: v[: stop - start] for k, v in res.items()})
            done = stop
            if stop < total and time.monotonic() - saved_at >= SAVE_EVERY_S:
                save(done)
                saved_at = time.monotonic()
            if progress is not None:
                progress(stop, total)
    except KeyboardInterrupt:
        save(done)                                   # every member finished so far
        raise
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def progress_bar(label: str = "sweep"):
    """A ``progress(done, total)`` callback for :func:`evaluate`, drawn by tqdm on stderr."""
    bar = None

    def update(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = _bar(total, label, unit="member")
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    return update


# --- metrics --------------------------------------------------------------------------------
def _step_metrics(ts, y, target, u) -> dict:
    """The control issue's five step metrics (``robotau_jax.metrics``), as sweep columns."""
    m = metrics.step_metrics(ts, y, target, u)
    return {k: m[k] for k in metrics.METRIC_NAMES}


def _mark(metrics: dict, traj) -> dict:
    ok = traj.ok
    out = {k: jnp.where(ok, v, jnp.nan) for k, v in metrics.items()}
    out["ok"] = ok.astype(jnp.int32)
    out["num_steps"] = traj.num_steps
    return out


# --- scenarios: member functions for the CLI, the tests and the benchmark -------------------
# The tracking task of the sweep's ``--controller pid-track`` and of ``python benchmarks/bench.py``.
TRACK_Q0 = OPERATING_POINT              # θ [rad], r [m], z [m]: mid-workspace
TRACK_DQ = (0.3, 0.05, 0.05)              # out-and-back amplitude
TRACK_T = 16.0                            # [s], the thesis's trajectory time (Apêndice E)
PID_KP = (1000.0, 20000.0, 20000.0)       # [V/rad], [V/m], [V/m]
PID_KI = (500.0, 5000.0, 20000.0)
PID_KD = (50.0, 500.0, 500.0)


def tracking_controller(p: Params, kp=PID_KP, ki=PID_KI, kd=PID_KD, q0=TRACK_Q0, dq=TRACK_DQ,
                        period=TRACK_T) -> PID:
    ref = CosineReference(jnp.asarray(q0, float), jnp.asarray(dq, float), float(period))
    return PID(p, ref, jnp.asarray(kp, float), jnp.asarray(ki, float), jnp.asarray(kd, float),
               u_ff=hold_voltage(p, q0))


def tracking_member(model, ts, *, kp=PID_KP, ki=PID_KI, kd=PID_KD, q0=TRACK_Q0, dq=TRACK_DQ,
                    max_steps: int = 50_000, rtol: float = 1e-6, atol: float = 1e-8):
    """PID tracking of the out-and-back reference: RMS/max link error per joint, peak voltage."""
    ts = jnp.asarray(ts, float)
    period = float(ts[-1] - ts[0])

    def fn(p: Params) -> dict:
        ctrl = tracking_controller(p, kp, ki, kd, q0, dq, period)
        y0 = static_equilibrium(model, p, q0)[0]
        tr = simulate(model, p, y0, ts, controller=ctrl, throw=False, max_steps=max_steps,
                      rtol=rtol, atol=atol)
        qref = jax.vmap(lambda t: ctrl.ref(t)[0])(ts)
        e = tr.ys[:, jnp.array(LINK)] - qref
        m = {}
        for k, n in enumerate(("theta", "r", "z")):
            m[f"rms_error_{n}"] = jnp.sqrt(jnp.mean(e[:, k] ** 2))
            m[f"max_error_{n}"] = jnp.max(jnp.abs(e[:, k]))
        m["peak_voltage"] = jnp.max(jnp.abs(tr.us))
        return _mark(m, tr)

    return fn


def pid_step_member(model, ts, joint: str, delta: float, *, kp=PID_KP, ki=PID_KI, kd=PID_KD,
                    q0=TRACK_Q0, max_steps: int = 50_000, rtol=1e-6, atol=1e-8):
    """Closed-loop position step of ``delta`` (rad or m) on one joint: the step metrics of ``robotau_jax.metrics``."""
    k = joint_index(joint)
    ts = jnp.asarray(ts, float)
    q0a = jnp.asarray(q0, float)
    q1 = q0a.at[k].add(delta)

    def fn(p: Params) -> dict:
        ref = StepReference(q0a, q1, 0.0)
        ctrl = PID(p, ref, jnp.asarray(kp, float), jnp.asarray(ki, float),
                   jnp.asarray(kd, float), u_ff=hold_voltage(p, q0))
        y0 = static_equilibrium(model, p, q0)[0]
        tr = simulate(model, p, y0, ts, controller=ctrl, throw=False, max_steps=max_steps,
                      rtol=rtol, atol=atol)
        # the controlled quantity: the encoder-measured link position (belt sag is static)
        y = tr.ys[:, MOTOR[k]] / motor_to_link_ratio(p)[k]
        return _mark(_step_metrics(ts, y, q1[k], tr.us), tr)

    return fn


def voltage_step_member(model, ts, joint: str, volts: float, *, q0=TRACK_Q0,
                        max_steps: int = 50_000, rtol=1e-6, atol=1e-8):
    """Open-loop voltage step on one joint (gravity held by the feedforward on z).

    The open-loop position integrates, so the metrics are those of the *link speed* of the
    stepped joint, with its value at the end of the run as the target.
    """
    k = joint_index(joint)
    ts = jnp.asarray(ts, float)

    def fn(p: Params) -> dict:
        y0, u_hold = static_equilibrium(model, p, q0)
        u = u_hold.at[k].add(volts)
        tr = simulate(model, p, y0, ts, input=ConstantInput(u), throw=False,
                      max_steps=max_steps, rtol=rtol, atol=atol)
        v = tr.ys[:, N_Q + LINK[k]]
        m = _step_metrics(ts, v, v[-1], tr.us)
        m["final_speed"] = v[-1]
        return _mark(m, tr)

    return fn


def input_member(model, ts, us, measured=None, *, q0=TRACK_Q0, max_steps: int = 100_000,
                 rtol=1e-6, atol=1e-8, hold: str = "linear"):
    """Open-loop voltages ``us`` (n×3) at ``ts``; with ``measured`` link positions (n×3, NaN for
    a joint not measured), the RMS error per joint, else the final link positions."""
    ts = jnp.asarray(ts, float)
    us = jnp.asarray(us, float)
    meas = None if measured is None else jnp.asarray(measured, float)

    def fn(p: Params) -> dict:
        tr = simulate(model, p, static_equilibrium(model, p, q0)[0], ts, input=SampledInput(ts, us, hold=hold),
                      throw=False, max_steps=max_steps, rtol=rtol, atol=atol)
        link = tr.ys[:, jnp.array(LINK)]
        m = {}
        for k, n in enumerate(("theta", "r", "z")):
            if meas is not None:
                e = link[:, k] - meas[:, k]
                m[f"rms_error_{n}"] = jnp.sqrt(jnp.mean(e**2))
            m[f"final_{n}"] = link[-1, k]
        m["peak_voltage"] = jnp.max(jnp.abs(tr.us))
        return _mark(m, tr)

    return fn


__all__ = ["BATCH_AXIS", "CosineReference", "ParamSpec", "batch_size", "batched_function",
           "evaluate", "grid", "input_member", "make_mesh",
           "member", "parse_param", "pid_step_member", "progress_bar", "random_samples",
           "stack_params", "take", "tracking_controller", "tracking_member",
           "voltage_step_member"]
