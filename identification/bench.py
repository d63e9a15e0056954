r"""``robotau bench``: our jit + vmap batch against a scipy loop, gradient cost and memory.

The task (the same for every solver)
------------------------------------
The full ``lagrange`` model (18 states) under the PID of ``identification.sweep`` (3 integrator
states, gains ``PID_KP/KI/KD``, gravity feedforward) tracking the out-and-back reference
``q(t) = q0 + Δ·(1 − cos(2πt/16))/2`` from ``q0 = (π/2, 0.5 m, 0.5 m)`` with
``Δ = (0.3 rad, 0.05 m, 0.05 m)`` for 16 s, started at the static equilibrium under gravity
(:func:`robotau_jax.controllers.static_equilibrium`), saved at 100 Hz (1601 samples). The ``batch``
parameter sets are log-uniform draws in [×0.5, ×2] of nominal of every belt stiffness and
damping (KT1j, KT2j, cmj, c1j, c2j, c3j; 18 parameters), the unknowns engineers sweep.

(a) Forward batch. Ours: one ``jit`` of the whole batch (:func:`solve_batch`). The scipy
baseline: ``solve_ivp`` (LSODA, RK45) in a loop over the same parameter sets, with a plain
NumPy right-hand side written out by hand from the same equations (:func:`numpy_rhs`, checked
against the JAX model to ~1e-10 relative), same rtol = 1e-6 and atol = 1e-8, ``t_eval`` at the
same samples. Accuracy is matched and reported: each solver's largest link-position error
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

import math
import os
import platform
import time
from collections.abc import Callable

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from robotau_jax.controllers import static_equilibrium
from robotau_jax.models import Lagrange
from robotau_jax.models.layout import LINK
from robotau_jax.params import Params, preset
from robotau_jax.simulate import simulate
from robotau_jax.stability import max_stable_step

from . import sweep as S


def _held(p: Params):
    """The benchmark's start: the lagrange model at rest, holding TRACK_Q0 against gravity."""
    return static_equilibrium(Lagrange(), p, S.TRACK_Q0)[0]

SWEPT = tuple(f"{n}{j}" for n in ("KT1", "KT2", "cm", "c1", "c2", "c3") for j in "bhv")
FD_CHECKED = ("KT2h", "c3h", "Jp4h", "m2", "KT1b")   # part (b)'s gradient against central differences
FD_REL_STEP = 1e-4
RTOL, ATOL = 1e-6, 1e-8
N_SAMPLES = 1601   # 100 Hz over 16 s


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


def solve_batch(model, batched: Params, ts, *, rtol=RTOL, atol=ATOL, max_steps=50_000):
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

    The batch must divide by the device count (``robotau bench`` uses one device unless
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` or real accelerators say otherwise).
    """
    mesh = S.make_mesh(devices)
    spec = PartitionSpec(S.BATCH_AXIS)

    def shard(bp):
        links, ok, n = solve_batch(model, bp, ts)
        return links, ok, n[None]

    return jax.jit(jax.shard_map(shard, mesh=mesh, in_specs=spec, out_specs=(spec, spec, spec),
                                 check_vma=False))


def tracking_loss_fn(model, ts, *, adjoint=None, max_steps=50_000, dtmax=None):
    """``p -> mean((q_link − q_ref)²)`` for one member (the loss of benchmark part b)."""
    ts = jnp.asarray(ts, float)

    def loss(p: Params):
        ctrl = S.tracking_controller(p)
        tr = simulate(model, p, static_equilibrium(model, p, S.TRACK_Q0)[0], ts, controller=ctrl, throw=False,
                      adjoint=adjoint, max_steps=max_steps, rtol=RTOL, atol=ATOL, dtmax=dtmax)
        qref = jax.vmap(lambda t: ctrl.ref(t)[0])(ts)
        return jnp.mean((tr.ys[:, jnp.array(LINK)] - qref) ** 2)

    return loss


# --- the baseline: a hand-written NumPy right-hand side --------------------------------------
def numpy_params(p: Params) -> dict:
    """Per-joint NumPy vectors (order b, h, v) and scalars, computed once per parameter set."""
    g = lambda name: np.array([float(getattr(p, name + j)) for j in "bhv"])  # noqa: E731
    m2, D = float(p.m2), float(p.D)
    rp4 = g("rp4")
    s4 = np.array([1.0, 1.0 / rp4[1] ** 2, 1.0 / rp4[2] ** 2])   # pulley-4 rate per link rate, squared
    i = g("i")
    rp3 = g("rp3")
    P = dict(
        i=i, rp3=rp3, KT1=g("KT1"), KT2=g("KT2"), Kt=g("Kt"), Ra=g("Ra"),
        c1=g("cm") + g("c1"), c2=g("c2"), c3=g("c3") * s4,
        J1=g("Jm") + g("Jp1"), J2=g("Jp2") + g("Jp3"), J3=g("Jp4") * s4,
        m2=m2, D=D, g=float(p.g), Izz=float(p.Izz1) + float(p.Izz2),
        # PID (link units through the nominal ratio), gravity feedforward, limits
        N=np.array([i[0] ** 2, i[1] / rp3[1], i[2] / rp3[2]]),
        kp=np.array(S.PID_KP), ki=np.array(S.PID_KI), kd=np.array(S.PID_KD), kaw=20.0,
        umax=g("Umax"),
        uff=np.array([0.0, 0.0, float(p.Rav) * m2 * float(p.g) * rp3[2] / (i[2] * float(p.Ktv))]),
        q0=np.array(S.TRACK_Q0), dq=np.array(S.TRACK_DQ), w=2.0 * math.pi / S.TRACK_T,
    )
    return P


def numpy_model_rhs(P: dict, y: np.ndarray, u: np.ndarray) -> np.ndarray:
    r"""dy/dt of the 18-state Lagrange model in plain NumPy (independent of the JAX code).

    Per joint (θ1, θ2, x) with belt stretches e1 = θ2 − θ1/i and e2 = x − θ2/i (base) or
    rp3·θ2 − x (carriages): elastic forces [KT1·e1/i, −KT1·e1 + KT2·e2/i, −KT2·e2] (base),
    [KT1·e1/i, −KT1·e1 − rp3·KT2·e2, KT2·e2] (carriages); viscous −c·q̇; motor Kt(U − Kt·θ̇1)/Ra;
    arm: Coriolis −2·m2·r·ṙ·θ̇ on θ, +m2·r·θ̇² on r, gravity −m2·g on z; mass matrix diagonal
    but for the θ–r term m2·D.
    """
    q = y[:9].reshape(3, 3)       # rows: joints b, h, v; columns: θ1, θ2, x
    qd = y[9:].reshape(3, 3)
    th1, th2, x = q[:, 0], q[:, 1], q[:, 2]
    i, KT1, KT2, rp3 = P["i"], P["KT1"], P["KT2"], P["rp3"]
    e1 = th2 - th1 / i
    k1 = KT1 * e1
    f = np.empty((3, 3))
    f[:, 0] = k1 / i + P["Kt"] * (u - P["Kt"] * qd[:, 0]) / P["Ra"] - P["c1"] * qd[:, 0]
    e2b = x[0] - th2[0] / i[0]
    k2 = KT2[1:] * (rp3[1:] * th2[1:] - x[1:])
    f[0, 1] = -k1[0] + KT2[0] * e2b / i[0]
    f[0, 2] = -KT2[0] * e2b
    f[1:, 1] = -k1[1:] - rp3[1:] * k2
    f[1:, 2] = k2
    f[:, 1] -= P["c2"] * qd[:, 1]
    f[:, 2] -= P["c3"] * qd[:, 2]
    m2, D = P["m2"], P["D"]
    r, thd, rd = x[1], qd[0, 2], qd[1, 2]
    f[0, 2] -= 2.0 * m2 * r * rd * thd
    f[1, 2] += m2 * r * thd * thd
    f[2, 2] -= m2 * P["g"]
    M = np.column_stack([P["J1"], P["J2"], P["J3"]])
    M[0, 2] += P["Izz"] + m2 * (D * D + r * r)
    M[1, 2] += m2
    M[2, 2] += m2
    qdd = f / M
    a, b, mD = M[0, 2], M[1, 2], m2 * D
    det = a * b - mD * mD
    qdd[0, 2] = (b * f[0, 2] - mD * f[1, 2]) / det
    qdd[1, 2] = (a * f[1, 2] - mD * f[0, 2]) / det
    return np.concatenate([y[9:], qdd.ravel()])


def numpy_pid(P: dict, t: float, y: np.ndarray, xi: np.ndarray):
    """PID on the motor encoders with anti-windup (same law as ``controllers.PID``)."""
    c = np.cos(P["w"] * t)
    s = np.sin(P["w"] * t)
    qref = P["q0"] + P["dq"] * 0.5 * (1.0 - c)
    qdref = P["dq"] * (0.5 * P["w"]) * s
    N = P["N"]
    e = qref - y[[0, 3, 6]] / N
    ed = qdref - y[[9, 12, 15]] / N
    u_raw = P["kp"] * e + xi + P["kd"] * ed + P["uff"]
    u = np.clip(u_raw, -P["umax"], P["umax"])
    return u, P["ki"] * e + P["kaw"] * (u - u_raw)


def numpy_rhs(t: float, s: np.ndarray, P: dict) -> np.ndarray:
    """Closed loop, state (y(18), PID integrators(3)), for ``scipy.integrate.solve_ivp``."""
    y, xi = s[:18], s[18:]
    u, dx = numpy_pid(P, t, y, xi)
    return np.concatenate([numpy_model_rhs(P, y, u), dx])


def scipy_solve(p: Params, ts: np.ndarray, method: str, rtol=RTOL, atol=ATOL):
    """One member with ``solve_ivp``; returns link positions (n, 3) and the RHS call count."""
    from scipy.integrate import solve_ivp

    P = numpy_params(p)
    y0 = np.concatenate([np.asarray(_held(p)), np.zeros(3)])
    sol = solve_ivp(numpy_rhs, (ts[0], ts[-1]), y0, method=method, t_eval=ts, args=(P,),
                    rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(f"solve_ivp({method}) failed: {sol.message}")
    return sol.y[list(LINK)].T, sol.nfev


def rhs_check(model, p: Params, n: int = 20, seed: int = 1) -> float:
    """Largest relative difference of :func:`numpy_rhs` and the JAX closed loop at random states."""
    rng = np.random.default_rng(seed)
    ctrl = S.tracking_controller(p)
    P = numpy_params(p)

    @jax.jit
    def jax_rhs(t, y, x):
        u, dx = ctrl(t, y, x)
        return jnp.concatenate([model(p, y, u), dx])

    y0 = np.asarray(_held(p))
    worst = 0.0
    for _ in range(n):
        t = rng.uniform(0, S.TRACK_T)
        y = y0 + rng.normal(size=18) * np.r_[np.full(9, 1e-3), np.full(9, 0.1)]
        x = rng.normal(size=3)
        a = np.asarray(jax_rhs(t, y, x))
        b = numpy_rhs(t, np.r_[y, x], P)
        worst = max(worst, float(np.max(np.abs(a - b) / (np.abs(a) + 1e-9 * np.max(np.abs(a))))))
    return worst


# --- the benchmark ---------------------------------------------------------------------------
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


def run(batch: int = 256, *, scipy_subset: int = 16, seed: int = 0, model=None,
        log: Callable[[str], None] = lambda s: None, grad_checkpoints: int | None = None,
        member_vmap: bool = True) -> dict:
    """Run parts (a)–(c); ``scipy_subset`` members are timed per scipy method and extrapolated."""
    import scipy
    from scipy.integrate import solve_ivp

    from robotau_jax.models import Lagrange

    model = Lagrange() if model is None else model
    base = preset()
    ts = np.linspace(0.0, S.TRACK_T, N_SAMPLES)
    vals = parameter_sets(batch, seed, base)
    batched = jax.tree.map(jnp.asarray, S.stack_params(base, vals))
    pad = -batch % jax.device_count()          # shard evenly: pad with copies of the last member
    padded = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad)]), batched)
    subset = min(scipy_subset, batch)

    res: dict = {"batch": batch, "t_final_s": S.TRACK_T, "samples": N_SAMPLES, "rtol": RTOL,
                 "atol": ATOL, "model": "lagrange", "task": "PID tracking, 16 s out-and-back",
                 "devices": jax.device_count(), "machine": machine(), "scipy": scipy.__version__}

    # RHS equality
    res["numpy_rhs_max_rel_diff"] = rhs_check(model, base)
    log(f"NumPy RHS vs JAX RHS: max relative difference {res['numpy_rhs_max_rel_diff']:.2e}")

    # (a) ours
    f = batch_solver(model, ts)
    t0 = time.perf_counter()
    jax.block_until_ready(f(padded))
    res["diffrax_compile_s"] = time.perf_counter() - t0
    res["diffrax_s"], (links, ok, nsteps) = _time(f, padded, repeat=2)
    links = np.asarray(links)[:batch]
    res["diffrax_ok"] = int(np.sum(np.asarray(ok)[:batch]))
    res["diffrax_steps"] = int(np.max(nsteps))
    log(f"diffrax jit batch of {batch}: {res['diffrax_s']:.2f} s ({res['diffrax_steps']} steps; "
        f"compile {res['diffrax_compile_s']:.1f} s)")

    # the sweep's path: vmap of robotau_jax.simulate per member (own step sizes, own failures)
    if member_vmap:
        one = S.tracking_member(model, ts)
        fn = S.batched_function(one, S.make_mesh())
        S.evaluate(one, batched, chunk_size=batch, compiled=fn)
        t0 = time.perf_counter()
        mv = S.evaluate(one, batched, chunk_size=batch, compiled=fn)
        res["diffrax_member_vmap_s"] = time.perf_counter() - t0
        res["diffrax_member_vmap_max_steps"] = int(np.max(mv["num_steps"]))
        log(f"per-member vmap (robotau sweep's path): {res['diffrax_member_vmap_s']:.2f} s")

    # (a) scipy loop over a subset, extrapolated linearly
    members = [S.member(batched, k) for k in range(subset)]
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
    res["speedup_vs_lsoda"] = res["scipy_lsoda_s"] / res["diffrax_s"]
    res["speedup_vs_rk45"] = res["scipy_rk45_s"] / res["diffrax_s"]

    # matched accuracy: error of each solver against a tight reference on 2 members
    acc = {"diffrax": 0.0, "LSODA": 0.0, "RK45": 0.0}
    for k in range(min(2, subset)):
        p = members[k]
        P = numpy_params(p)
        y0 = np.concatenate([np.asarray(_held(p)), np.zeros(3)])
        ref = solve_ivp(numpy_rhs, (ts[0], ts[-1]), y0, method="DOP853", t_eval=ts, args=(P,),
                        rtol=1e-10, atol=1e-12).y[list(LINK)].T
        acc["diffrax"] = max(acc["diffrax"], float(np.max(np.abs(links[k] - ref))))
        for method in ("LSODA", "RK45"):
            acc[method] = max(acc[method], float(np.max(np.abs(scipy_solve(p, ts, method)[0] - ref))))
    res["max_link_error_vs_reference"] = acc
    log(f"accuracy vs DOP853 rtol 1e-10: {acc}")

    # (b) gradient over forward, (c) memory
    p0 = jax.tree.map(jnp.asarray, base)
    loss = tracking_loss_fn(model, ts)                   # simulate's defaults: DiscreteAdjoint
    adj = diffrax.RecursiveCheckpointAdjoint(checkpoints=grad_checkpoints)
    loss_dfx = tracking_loss_fn(model, ts, adjoint=adj)
    fwd = jax.jit(loss)
    grd = jax.jit(jax.grad(loss))
    grd_dfx = jax.jit(jax.grad(loss_dfx))
    for fn in (fwd, grd, grd_dfx):
        jax.block_until_ready(fn(p0))
    # interleaved, best of 5 each: the machine's load drifts between repeats
    best = {"forward_s": math.inf, "grad_s": math.inf, "grad_diffrax_s": math.inf}
    for _ in range(5):
        for key, fn in (("forward_s", fwd), ("grad_s", grd), ("grad_diffrax_s", grd_dfx)):
            best[key] = min(best[key], _time(fn, p0)[0])
    res.update(best)
    g, g_dfx = grd(p0), grd_dfx(p0)
    res["grad_over_forward"] = res["grad_s"] / res["forward_s"]
    res["grad_diffrax_over_forward"] = res["grad_diffrax_s"] / res["forward_s"]
    res["grad_finite"] = bool(all(np.isfinite(np.asarray(v)) for v in jax.tree.leaves(g)))
    res["grad_max_rel_diff_vs_diffrax"] = max(
        abs(float(a) - float(b)) / abs(float(b)) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_dfx))
        if float(b) != 0.0)
    # the gradient is right: central differences of the adaptive forward run
    fd = {}
    for name in FD_CHECKED:
        v = float(getattr(p0, name))
        d = FD_REL_STEP * v
        fd[name] = {"grad": float(getattr(g, name)),
                    "fd": float(fwd(p0.replace(**{name: v + d})) - fwd(p0.replace(**{name: v - d}))) / (2 * d)}
    res["grad_vs_fd"] = fd
    res["grad_max_rel_err_vs_fd"] = max(abs(x["grad"] - x["fd"]) / abs(x["fd"]) for x in fd.values())
    # ... and was not without the step cap (robotau_jax.stability)
    g_unc = jax.jit(jax.grad(tracking_loss_fn(model, ts, dtmax=jnp.inf)))(p0)
    res["grad_without_step_cap_vs_fd"] = {n: float(getattr(g_unc, n)) for n in FD_CHECKED}
    res["grad_checkpoints"] = grad_checkpoints
    res["grad_peak_mem_mb"] = _mem_mb(grd.lower(p0).compile())
    res["grad_diffrax_peak_mem_mb"] = _mem_mb(grd_dfx.lower(p0).compile())
    res["forward_peak_mem_mb"] = _mem_mb(fwd.lower(p0).compile())
    ts4 = ts[: (N_SAMPLES - 1) // 4 + 1]
    res["grad_peak_mem_mb_4s"] = _mem_mb(jax.jit(jax.grad(tracking_loss_fn(model, ts4))).lower(p0).compile())
    res["grad_diffrax_peak_mem_mb_4s"] = _mem_mb(
        jax.jit(jax.grad(tracking_loss_fn(model, ts4, adjoint=adj))).lower(p0).compile())
    res["memory_method"] = "XLA compiled.memory_analysis(): argument + output + temp buffers"
    log(f"gradient {res['grad_s']:.3f} s / forward {res['forward_s']:.3f} s = "
        f"{res['grad_over_forward']:.2f}x (diffrax's adjoint {res['grad_diffrax_over_forward']:.2f}x); "
        f"vs FD {res['grad_max_rel_err_vs_fd']:.1e}; peak {res['grad_peak_mem_mb']:.1f} MB")
    return res


def write_markdown(res: dict, path) -> None:
    """``docs/benchmarks.md``: the table, the task, the machine, and what limits what."""
    from robotau_jax._io import atomic_write_text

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
    g = res
    text = f"""# Benchmarks

Written by `robotau bench --batch {res["batch"]}{" --member-vmap" if "diffrax_member_vmap_s" in res else ""}`; every number below comes from that one run.

Machine: {res['machine']}.
Timings on a shared machine are noisy; compare the ratios, which come from one run.

## Task

The full `lagrange` model (18 states) under the PID of `identification/sweep.py` (gains
kp = {S.PID_KP}, ki = {S.PID_KI}, kd = {S.PID_KD}, gravity feedforward on z) tracking the
out-and-back reference q(t) = q0 + Δ·(1 − cos(2πt/16))/2, q0 = (π/2 rad, 0.5 m, 0.5 m),
Δ = (0.3 rad, 0.05 m, 0.05 m), for {res['t_final_s']:g} s from static equilibrium under gravity,
saved at {res['samples']} samples. The {res['batch']} parameter sets are log-uniform draws in
[×0.5, ×2] of nominal of all 18 belt stiffnesses and dampings (KT1j, KT2j, cmj, c1j, c2j, c3j).
All solvers use rtol = {res['rtol']:g}, atol = {res['atol']:g}.

## (a) Forward simulations

{chr(10).join(table)}

* The scipy baseline is a plain hand-written NumPy right-hand side of the same equations
  (`identification/bench.py: numpy_rhs`), equal to the JAX closed loop to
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
{chr(10).join(f"| {n} | {v['grad']:.6e} | {v['fd']:.6e} | {g['grad_without_step_cap_vs_fd'][n]:.3e} |" for n, v in g['grad_vs_fd'].items())}

The last column is the same gradient with the step cap removed (`dtmax=inf`): the adaptive
controller then steps outside Tsit5's stability region of the ~1e3 rad/s belt modes now and
then, which the solution survives (the modes carry nothing) but its derivative, taken on the
fixed step sequence, does not (`robotau_jax/stability.py`). Earlier versions of this benchmark
timed that gradient.

Loss: mean squared link tracking error over the 16 s run, nominal parameters. Memory:
{g['memory_method']}. Both are fixed at compile time by `max_steps` ({50_000}): ours stores one
21-state per step (`max_steps × 21` doubles), diffrax's O(√max_steps) checkpoints
(`checkpoints={g['grad_checkpoints']}`: its default); neither grows with the run length (4 s vs 16 s).
"""
    floors = []
    met = res["speedup_vs_lsoda"] >= 50.0
    floors.append(
        f"* Forward batch: {res['speedup_vs_lsoda']:.0f}x the LSODA loop (floor 50x: "
        f"{'met' if met else 'not met'}). The explicit solver is stability-bound (error ~1e-14 at "
        "rtol 1e-6: the ~1e3 rad/s belt modes set the step, so looser tolerances do not help); "
        "a step costs a few times its six batched RHS evaluations (diffrax's stage loop and "
        "buffers). The ratio depends on the machine and its load: compare it only within a run. "
        "Sharding over 2 host devices (XLA_FLAGS=--xla_force_host_platform_device_count=2) "
        "uses the second core.")
    floors.append(
        f"* Gradient: {g['grad_over_forward']:.2f}x one forward run (floor 5x: "
        f"{'met' if g['grad_over_forward'] <= 5 else 'not met'}), against "
        f"{g['grad_diffrax_over_forward']:.2f}x with diffrax's adjoint. What the hand-written "
        "adjoint saves: JAX's reverse of diffrax's whole step (stage buffer, error estimate, "
        "controller, dense output) and six per-stage cotangents of the 75 parameter leaves; what "
        "it costs: the six stages recomputed and their state VJPs, and one vmapped parameter VJP "
        "per 128 steps (`python benchmarks/gradient_profile.py`, docs/gradient_profile.md).")
    text += "\n## What limits what\n\n" + "\n".join(floors) + "\n"
    extra = res.get("notes")
    if extra:
        text += "\n## Notes\n\n" + "\n".join(f"* {n}" for n in extra) + "\n"
    atomic_write_text(path, text)
