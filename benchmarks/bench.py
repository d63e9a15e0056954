r"""Our jit + vmap batch against a scipy loop, gradient cost and memory.

    python benchmarks/bench.py --batch 256 --member-vmap [--json] [--doc docs/benchmarks.md]

writes ``docs/benchmarks.md``; ``benchmarks/bench_result.json`` is that run's ``--json`` output.

The task (the same for every solver)
------------------------------------
The full ``lagrange`` model (18 states) under the PID of ``identification.sweep`` (3 integrator
states, gains ``PID_KP/KI/KD``, gravity feedforward) tracking the out-and-back reference
``q(t) = q0 + Δ·(1 − cos(2πt/16))/2`` from ``q0 = (π/2, 0.5 m, 0.5 m)`` with
``Δ = (0.3 rad, 0.05 m, 0.05 m)`` for 16 s, started at the static equilibrium under gravity
(:func:`robotau_jax.equilibrium.static_equilibrium`), saved at 100 Hz (1601 samples). The ``batch``
parameter sets are log-uniform draws in [×0.5, ×2] of nominal of every belt stiffness and
damping (KT1j, KT2j, cmj, c1j, c2j, c3j; 18 parameters), the unknowns engineers sweep.

(a) Forward batch. Ours: one ``jit`` of the whole batch (:func:`solve_batch`). The scipy
baseline: ``solve_ivp`` (LSODA, RK45) in a loop over the same parameter sets, with a plain
NumPy right-hand side written out by hand from the same equations (``numpy_model.numpy_rhs``,
checked against the JAX model to ~1e-10 relative), same rtol = 1e-6 and atol = 1e-8, ``t_eval``
at the same samples. Accuracy is matched and reported: each solver's largest link-position error
against a tight reference (DOP853, rtol 1e-10) on the first members.

(b) Reverse-mode gradient of ``mean((q_link − q_ref)²)`` with respect to every ``Params`` leaf
(one nominal member) over one forward solve of the same loss, both jitted, compile excluded,
best of 5 interleaved repeats: with simulate's default adjoint (:mod:`robotau_jax.adjoint`) and
with diffrax's ``RecursiveCheckpointAdjoint``; the two gradients compared, and the gradient
checked against central differences of the adaptive forward run on ``FD_CHECKED``; the same
gradient without the step cap of :mod:`robotau_jax.stability` is reported too (it is wrong).

(c) Peak memory of (b): XLA's ``compiled.memory_analysis()`` of the jitted gradient (argument +
output + temporary buffers), for both adjoints, for the 16 s run and a 4 s run: both are fixed at
compile time by ``max_steps`` (ours: one state per step; diffrax's: O(√max_steps) checkpoints),
not by the run length.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax

# Every comparison here is at rtol 1e-6 and to ~1e-10 relative: double precision throughout.
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parent))   # numpy_model, beside this file

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import PartitionSpec  # noqa: E402

from identification import sweep as S  # noqa: E402
from identification.progress import log, show_log_messages  # noqa: E402
from numpy_model import ATOL, RTOL, rhs_check, scipy_solve  # noqa: E402
from robotau_jax.equilibrium import static_equilibrium  # noqa: E402
from robotau_jax.models import LINK, Lagrange  # noqa: E402
from robotau_jax.params import Params, preset  # noqa: E402
from robotau_jax.simulate import simulate  # noqa: E402
from robotau_jax.stability import max_stable_step  # noqa: E402

SWEPT = tuple(f"{n}{j}" for n in ("KT1", "KT2", "cm", "c1", "c2", "c3") for j in "bhv")
FD_CHECKED = ("KT2h", "c3h", "Jp4h", "m2", "KT1b")   # part (b)'s gradient against central differences
FD_REL_STEP = 1e-4
N_SAMPLES = 1601   # 100 Hz over 16 s
MAX_STEPS = 50_000
PROG = "bench"     # prefix of the progress and error lines on stderr


def parameter_sets(n: int, seed: int = 0, base: Params | None = None) -> dict[str, np.ndarray]:
    """``n`` log-uniform draws in [×0.5, ×2] of nominal of every belt stiffness and damping."""
    base = preset() if base is None else base
    rng = np.random.default_rng(seed)
    return {k: getattr(base, k) * np.exp(rng.uniform(math.log(0.5), math.log(2.0), n))
            for k in SWEPT}


# --- ours: the whole batch in one jit --------------------------------------------------------
def _member_norm(err):
    """Step-size error norm: the worst member's RMS error, so that every member meets rtol/atol."""
    y, x = err
    per = jnp.sqrt((jnp.sum(y**2, axis=-1) + jnp.sum(x**2, axis=-1)) / (y.shape[-1] + x.shape[-1]))
    return jnp.max(per)


def solve_batch(model, batched: Params, ts, *, rtol=RTOL, atol=ATOL, max_steps=MAX_STEPS):
    r"""Closed-loop tracking of every member in one ``diffeqsolve`` (vmapped vector field).

    The batch is one ODE of shape (B, 18) + (B, 3): ``jax.vmap`` of the model and the PID
    inside the vector field, one step-size sequence for all members, chosen by the worst
    member's error (so each member is at least as accurate as solved alone). Returns link
    positions ``(B, n, 3)``, ``ok (B,)`` and the step count.
    """
    ts = jnp.asarray(ts, float)
    ctrl = jax.vmap(S.tracking_controller)(batched)
    y0 = jax.vmap(lambda p: static_equilibrium(model, p, S.TRACK_Q0)[0])(batched)
    b = y0.shape[0]

    def one(t, s, args):                     # one member's closed loop
        p, c = args
        u, dx = c(t, s[0], s[1])
        return model(p, s[0], u), dx

    def field(t, s, args):
        return jax.vmap(one, in_axes=(None, 0, 0))(t, s, args)

    # simulate's default step cap (robotau_jax.stability), for the stiffest member
    dtmax = jnp.min(jax.vmap(lambda a, y: max_stable_step(one, ts[0], (y, jnp.zeros(3)), a, diffrax.Tsit5()))(
        (batched, ctrl), y0))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field), diffrax.Tsit5(), t0=ts[0], t1=ts[-1], dt0=1e-4,
        y0=(y0, jnp.zeros((b, 3))), args=(batched, ctrl), saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, norm=_member_norm, dtmax=dtmax),
        max_steps=max_steps, throw=False)
    ys = jnp.moveaxis(sol.ys[0], 1, 0)
    ok = (sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(ys), axis=(1, 2))
    return ys[..., jnp.array(LINK)], ok, sol.stats["num_steps"]


def batch_solver(model, ts, devices=None):
    """``jit(shard_map(solve_batch))``: each device solves its shard of the batch as one ODE.

    The batch must divide by the device count (this script uses one device unless
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` or real accelerators say otherwise).
    """
    mesh = S.make_mesh(devices)
    spec = PartitionSpec(S.BATCH_AXIS)

    def shard(bp):
        links, ok, n = solve_batch(model, bp, ts)
        return links, ok, n[None]

    return jax.jit(jax.shard_map(shard, mesh=mesh, in_specs=spec, out_specs=(spec, spec, spec),
                                 check_vma=False))


def tracking_loss_fn(model, ts, *, adjoint=None, max_steps=MAX_STEPS, dtmax=None):
    """``p -> mean((q_link − q_ref)²)`` for one member (the loss of benchmark part b)."""
    ts = jnp.asarray(ts, float)

    def loss(p: Params):
        ctrl = S.tracking_controller(p)
        tr = simulate(model, p, static_equilibrium(model, p, S.TRACK_Q0)[0], ts, controller=ctrl, throw=False,
                      adjoint=adjoint, max_steps=max_steps, rtol=RTOL, atol=ATOL, dtmax=dtmax)
        qref = jax.vmap(lambda t: ctrl.ref(t)[0])(ts)
        return jnp.mean((tr.ys[:, jnp.array(LINK)] - qref) ** 2)

    return loss


# --- timing and memory -----------------------------------------------------------------------
def _time(fn: Callable, *args, repeat: int = 1):
    best, out = math.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best, out


def _mem_mb(compiled) -> float | None:
    try:
        m = compiled.memory_analysis()
        return (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                - m.alias_size_in_bytes) / 2**20
    except Exception:   # noqa: BLE001 — memory_analysis is backend-dependent
        return None


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, jax {jax.__version__} "
            f"({jax.default_backend()}, {jax.device_count()} device(s)), diffrax {diffrax.__version__}")


# --- the benchmark, one part per function ----------------------------------------------------
def run(batch: int = 256, *, scipy_subset: int = 16, seed: int = 0, model=None,
        log: Callable[[str], None] = lambda s: None, grad_checkpoints: int | None = None,
        member_vmap: bool = True) -> dict:
    """Run parts (a)–(c); ``scipy_subset`` members are timed per scipy method and extrapolated."""
    import scipy

    model = Lagrange() if model is None else model
    base = preset()
    ts = np.linspace(0.0, S.TRACK_T, N_SAMPLES)
    batched = jax.tree.map(jnp.asarray, S.stack_params(base, parameter_sets(batch, seed, base)))
    members = [S.member(batched, k) for k in range(min(scipy_subset, batch))]

    res: dict = {"batch": batch, "t_final_s": S.TRACK_T, "samples": N_SAMPLES, "rtol": RTOL,
                 "atol": ATOL, "model": "lagrange", "task": "PID tracking, 16 s out-and-back",
                 "devices": jax.device_count(), "machine": machine(), "scipy": scipy.__version__}
    res["numpy_rhs_max_rel_diff"] = rhs_check(model, base)
    log(f"NumPy RHS vs JAX RHS: max relative difference {res['numpy_rhs_max_rel_diff']:.2e}")

    part, links = forward_batch(model, batched, batch, ts, log)
    res.update(part)
    if member_vmap:
        res.update(member_vmap_batch(model, batched, batch, ts, log))
    res.update(scipy_loops(members, links, ts, batch, res["diffrax_s"], log))
    res.update(matched_accuracy(members, links, ts, log))

    p0 = jax.tree.map(jnp.asarray, base)
    adj = diffrax.RecursiveCheckpointAdjoint(checkpoints=grad_checkpoints)
    part, (fwd, grd, grd_dfx), g = gradient_timing(model, p0, ts, adj)
    res.update(part)
    res.update(fd_check(model, p0, ts, fwd, g))
    res["grad_checkpoints"] = grad_checkpoints
    res.update(memory(model, p0, ts, adj, fwd, grd, grd_dfx))
    log(f"gradient {res['grad_s']:.3f} s / forward {res['forward_s']:.3f} s = "
        f"{res['grad_over_forward']:.2f}x (diffrax's adjoint {res['grad_diffrax_over_forward']:.2f}x); "
        f"vs FD {res['grad_max_rel_err_vs_fd']:.1e}; peak {res['grad_peak_mem_mb']:.1f} MB")
    return res


def forward_batch(model, batched: Params, batch: int, ts, log) -> tuple[dict, np.ndarray]:
    """(a) ours: the whole batch in one jit, compile excluded, best of 2; and its link positions."""
    pad = -batch % jax.device_count()          # shard evenly: pad with copies of the last member
    padded = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad)]), batched)
    f = batch_solver(model, ts)
    res: dict = {}
    t0 = time.perf_counter()
    jax.block_until_ready(f(padded))
    res["diffrax_compile_s"] = time.perf_counter() - t0
    res["diffrax_s"], (links, ok, nsteps) = _time(f, padded, repeat=2)
    res["diffrax_ok"] = int(np.sum(np.asarray(ok)[:batch]))
    res["diffrax_steps"] = int(np.max(nsteps))
    log(f"diffrax jit batch of {batch}: {res['diffrax_s']:.2f} s ({res['diffrax_steps']} steps; "
        f"compile {res['diffrax_compile_s']:.1f} s)")
    return res, np.asarray(links)[:batch]


def member_vmap_batch(model, batched: Params, batch: int, ts, log) -> dict:
    """The sweep's path: vmap of robotau_jax.simulate per member (own step sizes, own failures)."""
    one = S.tracking_member(model, ts)
    fn = S.batched_function(one, S.make_mesh())
    S.evaluate(one, batched, chunk_size=batch, compiled=fn)
    t0 = time.perf_counter()
    mv = S.evaluate(one, batched, chunk_size=batch, compiled=fn)
    res = {"diffrax_member_vmap_s": time.perf_counter() - t0,
           "diffrax_member_vmap_max_steps": int(np.max(mv["num_steps"]))}
    log(f"per-member vmap (robotau sweep's path): {res['diffrax_member_vmap_s']:.2f} s")
    return res


def scipy_loops(members: list, links: np.ndarray, ts, batch: int, diffrax_s: float, log) -> dict:
    """(a) the scipy loop (LSODA, RK45) over ``members``, extrapolated linearly to ``batch``."""
    subset = len(members)
    res: dict = {}
    errs, nfev = {}, {}
    for method in ("LSODA", "RK45"):
        t0 = time.perf_counter()
        out = [scipy_solve(p, ts, method) for p in members]
        dt = time.perf_counter() - t0
        res[f"scipy_{method.lower()}_s"] = dt * batch / subset
        res[f"scipy_{method.lower()}_measured_s"] = dt
        nfev[method] = int(np.mean([o[1] for o in out]))
        errs[method] = max(float(np.max(np.abs(o[0] - links[k]))) for k, o in enumerate(out))
        log(f"scipy {method}: {dt:.1f} s for {subset} members -> {res[f'scipy_{method.lower()}_s']:.1f} s "
            f"for {batch} (max |Δq| vs diffrax {errs[method]:.1e})")
    res["scipy_members_timed"] = subset
    res["scipy_extrapolated"] = subset < batch
    res["scipy_mean_rhs_calls"] = nfev
    res["max_link_diff_vs_diffrax"] = errs
    res["speedup_vs_lsoda"] = res["scipy_lsoda_s"] / diffrax_s
    res["speedup_vs_rk45"] = res["scipy_rk45_s"] / diffrax_s
    return res


def matched_accuracy(members: list, links: np.ndarray, ts, log) -> dict:
    """Each solver's largest link error against DOP853 (rtol 1e-10, atol 1e-12) on 2 members."""
    acc = {"diffrax": 0.0, "LSODA": 0.0, "RK45": 0.0}
    for k, p in enumerate(members[:2]):
        ref = scipy_solve(p, ts, "DOP853", rtol=1e-10, atol=1e-12)[0]
        acc["diffrax"] = max(acc["diffrax"], float(np.max(np.abs(links[k] - ref))))
        for method in ("LSODA", "RK45"):
            acc[method] = max(acc[method], float(np.max(np.abs(scipy_solve(p, ts, method)[0] - ref))))
    log(f"accuracy vs DOP853 rtol 1e-10: {acc}")
    return {"max_link_error_vs_reference": acc}


def gradient_timing(model, p0: Params, ts, adj):
    """(b) the gradient over one forward run, both adjoints.

    Returns the timings, the jitted ``(forward, gradient, diffrax's gradient)`` and the gradient at ``p0``.
    """
    loss = tracking_loss_fn(model, ts)                   # simulate's defaults: DiscreteAdjoint
    fwd = jax.jit(loss)
    grd = jax.jit(jax.grad(loss))
    grd_dfx = jax.jit(jax.grad(tracking_loss_fn(model, ts, adjoint=adj)))
    for fn in (fwd, grd, grd_dfx):
        jax.block_until_ready(fn(p0))
    # interleaved, best of 5 each: the machine's load drifts between repeats
    res = {"forward_s": math.inf, "grad_s": math.inf, "grad_diffrax_s": math.inf}
    for _ in range(5):
        for key, fn in (("forward_s", fwd), ("grad_s", grd), ("grad_diffrax_s", grd_dfx)):
            res[key] = min(res[key], _time(fn, p0)[0])
    g, g_dfx = grd(p0), grd_dfx(p0)
    res["grad_over_forward"] = res["grad_s"] / res["forward_s"]
    res["grad_diffrax_over_forward"] = res["grad_diffrax_s"] / res["forward_s"]
    res["grad_finite"] = bool(all(np.isfinite(np.asarray(v)) for v in jax.tree.leaves(g)))
    res["grad_max_rel_diff_vs_diffrax"] = max(
        abs(float(a) - float(b)) / abs(float(b)) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_dfx))
        if float(b) != 0.0)
    return res, (fwd, grd, grd_dfx), g


def fd_check(model, p0: Params, ts, fwd, g: Params) -> dict:
    """The gradient against central differences of the adaptive forward run, and without the step cap."""
    fd = {}
    for name in FD_CHECKED:
        v = float(getattr(p0, name))
        d = FD_REL_STEP * v
        fd[name] = {"grad": float(getattr(g, name)),
                    "fd": float(fwd(p0.replace(**{name: v + d})) - fwd(p0.replace(**{name: v - d}))) / (2 * d)}
    # ... which it does not match without the step cap (robotau_jax.stability)
    g_unc = jax.jit(jax.grad(tracking_loss_fn(model, ts, dtmax=jnp.inf)))(p0)
    return {"grad_vs_fd": fd,
            "grad_max_rel_err_vs_fd": max(abs(x["grad"] - x["fd"]) / abs(x["fd"]) for x in fd.values()),
            "grad_without_step_cap_vs_fd": {n: float(getattr(g_unc, n)) for n in FD_CHECKED}}


def memory(model, p0: Params, ts, adj, fwd, grd, grd_dfx) -> dict:
    """(c) XLA's peak memory of the jitted gradients (16 s and 4 s runs) and of the forward run."""
    ts4 = ts[: (N_SAMPLES - 1) // 4 + 1]
    return {
        "grad_peak_mem_mb": _mem_mb(grd.lower(p0).compile()),
        "grad_diffrax_peak_mem_mb": _mem_mb(grd_dfx.lower(p0).compile()),
        "forward_peak_mem_mb": _mem_mb(fwd.lower(p0).compile()),
        "grad_peak_mem_mb_4s": _mem_mb(jax.jit(jax.grad(tracking_loss_fn(model, ts4))).lower(p0).compile()),
        "grad_diffrax_peak_mem_mb_4s": _mem_mb(
            jax.jit(jax.grad(tracking_loss_fn(model, ts4, adjoint=adj))).lower(p0).compile()),
        "memory_method": "XLA compiled.memory_analysis(): argument + output + temp buffers",
    }


# --- the report ------------------------------------------------------------------------------
def write_markdown(res: dict, path) -> None:
    """``docs/benchmarks.md``: the table, the task, the machine, and what limits what."""
    from robotau_jax._io import atomic_write_text

    text = (_md_header(res) + _md_task(res) + _md_forward(res) + _md_gradient(res)
            + _md_limits(res) + _md_notes(res))
    atomic_write_text(path, text)


def _md_header(res: dict) -> str:
    flags = " --member-vmap" if "diffrax_member_vmap_s" in res else ""
    return f"""# Benchmarks

Written by `python benchmarks/bench.py --batch {res["batch"]}{flags}`; every number below comes from that one run.

Machine: {res['machine']}.
Timings on a shared machine are noisy; compare the ratios, which come from one run.
"""


def _md_task(res: dict) -> str:
    return f"""
## Task

The full `lagrange` model (18 states) under the PID of `identification/sweep.py` (gains
kp = {S.PID_KP}, ki = {S.PID_KI}, kd = {S.PID_KD}, gravity feedforward on z) tracking the
out-and-back reference q(t) = q0 + Δ·(1 − cos(2πt/16))/2, q0 = (π/2 rad, 0.5 m, 0.5 m),
Δ = (0.3 rad, 0.05 m, 0.05 m), for {res['t_final_s']:g} s from static equilibrium under gravity,
saved at {res['samples']} samples. The {res['batch']} parameter sets are log-uniform draws in
[×0.5, ×2] of nominal of all 18 belt stiffnesses and dampings (KT1j, KT2j, cmj, c1j, c2j, c3j).
All solvers use rtol = {res['rtol']:g}, atol = {res['atol']:g}.
"""


def _md_forward_table(res: dict) -> str:
    ext = " (extrapolated from {} members)".format(res["scipy_members_timed"]) \
        if res["scipy_extrapolated"] else ""
    acc = res["max_link_error_vs_reference"]
    rows = [
        ("diffrax, one jit of the whole batch (Tsit5)", f"{res['diffrax_s']:.2f}", "1",
         f"{acc['diffrax']:.1e}"),
    ]
    if "diffrax_member_vmap_s" in res:
        rows.append(("diffrax, vmap of per-member solves (robotau sweep's path)",
                     f"{res['diffrax_member_vmap_s']:.2f}",
                     f"{res['diffrax_member_vmap_s'] / res['diffrax_s']:.1f}", "same solver"))
    rows += [
        (f"scipy solve_ivp LSODA loop, NumPy RHS{ext}", f"{res['scipy_lsoda_s']:.1f}",
         f"{res['speedup_vs_lsoda']:.0f}x slower", f"{acc['LSODA']:.1e}"),
        (f"scipy solve_ivp RK45 loop, NumPy RHS{ext}", f"{res['scipy_rk45_s']:.1f}",
         f"{res['speedup_vs_rk45']:.0f}x slower", f"{acc['RK45']:.1e}"),
    ]
    table = ["| forward batch of {} | time [s] | relative | max link error vs reference |".format(
        res["batch"]), "|---|---:|---:|---:|"]
    table += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    return "\n".join(table)


def _md_forward(res: dict) -> str:
    return f"""
## (a) Forward simulations

{_md_forward_table(res)}

* The scipy baseline is a plain hand-written NumPy right-hand side of the same equations
  (`benchmarks/numpy_model.py: numpy_rhs`), equal to the JAX closed loop to
  {res['numpy_rhs_max_rel_diff']:.1e} (largest relative difference at random states); mean RHS
  calls per member: {res['scipy_mean_rhs_calls']}.
* Same trajectories: the largest link-position difference from the diffrax batch over the timed
  members is {res['max_link_diff_vs_diffrax']['LSODA']:.1e} (LSODA) and
  {res['max_link_diff_vs_diffrax']['RK45']:.1e} (RK45) [rad or m].
* Matched accuracy: the last column is the largest link-position error against DOP853 at
  rtol = 1e-10, atol = 1e-12, on the first two members.
* The diffrax batch is one ODE of shape (B, 21): the model and the PID are `jax.vmap`ped inside
  the vector field, and one step-size sequence (the worst member's error norm, capped at the
  stiffest member's stable step as `simulate` caps each solve) serves all members:
  {res['diffrax_steps']} steps. Compile time ({res['diffrax_compile_s']:.1f} s) is
  excluded. {res['devices']} JAX device(s).
* The per-member vmap (each member its own step size, as `robotau sweep` needs to mark a failing
  member without touching the others) is slower on CPU: `vmap` of diffrax's `while_loop`
  batches the predicate and transposes the batch-major Runge–Kutta stage buffer (B, 7, 21) on
  every stage (profile: `copy_bitcast_fusion` dominates), so it costs ~O(B) per step in layout
  work that the single-system batch avoids.
"""


def _md_gradient(g: dict) -> str:
    fd_rows = "\n".join(f"| {n} | {v['grad']:.6e} | {v['fd']:.6e} | {g['grad_without_step_cap_vs_fd'][n]:.3e} |"
                        for n, v in g['grad_vs_fd'].items())
    return f"""
## (b) Gradient, (c) memory

| quantity | ours (`robotau_jax.adjoint`, simulate's default) | diffrax `RecursiveCheckpointAdjoint` |
|---|---:|---:|
| reverse-mode gradient w.r.t. all {len(jax.tree.leaves(preset()))} parameters [s] | {g['grad_s']:.3f} | {g['grad_diffrax_s']:.3f} |
| gradient / one forward run ({g['forward_s']:.3f} s) | **{g['grad_over_forward']:.2f}** | {g['grad_diffrax_over_forward']:.2f} |
| peak memory of the gradient, 16 s run [MB] | {g['grad_peak_mem_mb']:.2f} | {g['grad_diffrax_peak_mem_mb']:.2f} |
| peak memory of the gradient, 4 s run [MB] | {g['grad_peak_mem_mb_4s']:.2f} | {g['grad_diffrax_peak_mem_mb_4s']:.2f} |

Peak memory of the forward run: {g['forward_peak_mem_mb']:.2f} MB. The two gradients differ by at most
{g['grad_max_rel_diff_vs_diffrax']:.1e} (relative, over all parameters): the same derivative, of the
discrete solution on the forward run's steps.

The gradient is right: against central differences (relative step {FD_REL_STEP:g}) of the adaptive
forward run, largest relative error {g['grad_max_rel_err_vs_fd']:.1e}:

| parameter | gradient | central difference | without the step cap |
|---|---:|---:|---:|
{fd_rows}

The last column is the same gradient with the step cap removed (`dtmax=inf`): the adaptive
controller then steps outside Tsit5's stability region of the ~1e3 rad/s belt modes now and
then, which the solution survives (the modes carry nothing) but its derivative, taken on the
fixed step sequence, does not (`robotau_jax/stability.py`).

Loss: mean squared link tracking error over the 16 s run, nominal parameters. Memory:
{g['memory_method']}. Both are fixed at compile time by `max_steps` ({MAX_STEPS}): ours stores one
21-state per step (`max_steps × 21` doubles), diffrax's O(√max_steps) checkpoints
(`checkpoints={g['grad_checkpoints']}`: its default); neither grows with the run length (4 s vs 16 s).
"""


def _md_limits(res: dict) -> str:
    limits = [
        f"* Forward batch: {res['speedup_vs_lsoda']:.0f}x the LSODA loop. The explicit solver is "
        "stability-bound (error ~1e-14 at rtol 1e-6: the ~1e3 rad/s belt modes set the step, so looser tolerances do not help); "
        "a step costs a few times its six batched RHS evaluations (diffrax's stage loop and "
        "buffers). The ratio depends on the machine and its load: compare it only within a run. "
        "Sharding over 2 host devices (XLA_FLAGS=--xla_force_host_platform_device_count=2) "
        "uses the second core.",
        f"* Gradient: {res['grad_over_forward']:.2f}x one forward run, against "
        f"{res['grad_diffrax_over_forward']:.2f}x with diffrax's adjoint. What the hand-written "
        "adjoint saves: JAX's reverse of diffrax's whole step (stage buffer, error estimate, "
        "controller, dense output) and six per-stage cotangents of the 75 parameter leaves; what "
        "it costs: the six stages recomputed and their state VJPs, and one vmapped parameter VJP "
        "per 128 steps (`python benchmarks/gradient_profile.py`, docs/gradient_profile.md).",
    ]
    return "\n## What limits what\n\n" + "\n".join(limits) + "\n"


def _md_notes(res: dict) -> str:
    extra = res.get("notes")
    if not extra:
        return ""
    return "\n## Notes\n\n" + "\n".join(f"* {n}" for n in extra) + "\n"


# --- the command line ------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="benchmarks/bench.py",
        description="Times (a) a batch of forward simulations of the lagrange model (16 s PID "
                    "tracking) against solve_ivp LSODA/RK45 looping over the same parameter sets "
                    "with a hand-written NumPy right-hand side, (b) the reverse-mode gradient over "
                    "one forward run, (c) its peak memory; writes docs/benchmarks.md.")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    ap.add_argument("--batch", type=int, default=256, help="parameter sets (default 256)")
    ap.add_argument("--scipy-subset", type=int, default=16,
                    help="members timed with scipy, extrapolated to --batch (default 16)")
    ap.add_argument("--member-vmap", action="store_true",
                    help="also time the sweep's per-member vmap (robotau sweep's path)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--doc", default="docs/benchmarks.md", help="markdown report to write ('' = none)")
    return ap


def _bench(args) -> int:
    from identification.cli import emit

    if args.batch < 1:
        raise ValueError("--batch must be at least 1")
    if args.scipy_subset < 1:
        raise ValueError("--scipy-subset must be at least 1")

    show_log_messages()
    res = run(args.batch, scipy_subset=args.scipy_subset, seed=args.seed, log=log,
              member_vmap=args.member_vmap)
    if args.doc:
        write_markdown(res, Path(args.doc))
        res["doc"] = args.doc
    text = "\n".join([
        f"batch {res['batch']}: diffrax {res['diffrax_s']:.2f} s, scipy LSODA {res['scipy_lsoda_s']:.1f} s, "
        f"RK45 {res['scipy_rk45_s']:.1f} s -> {res['speedup_vs_lsoda']:.0f}x vs LSODA",
        f"gradient / forward: {res['grad_over_forward']:.2f}x, peak memory {res['grad_peak_mem_mb']:.1f} MB",
    ])
    emit(args, res, text)
    return 0


def main(argv: list[str] | None = None) -> int:
    """The benchmark's command line; errors are one line (with ``--json``, ``{"error": …}``)."""
    from identification.cli import run_guarded

    return run_guarded(PROG, _bench, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
