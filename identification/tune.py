r"""Controller tuning by gradient descent through the nonlinear diffrax simulation.

The experiment (``StepProblem``)
--------------------------------
The arm rests at q0 = (θ, r, z) = (π/2, 0.5 m, 0.5 m), at the *static equilibrium* of the plant
whose motor encoders read q0 (on ``lagrange`` the carriage hangs m2·g/KT2v ≈ 10 mm below the
encoder reading; the hold voltage is U_v = (Ra/Kt)·m2·g/N_v = 14.6 V), and at t = 0 the
reference of the chosen joint(s) steps by ``STEP`` (default: θ +0.02 rad, r +1 mm, z +1 mm).
The response is the *link displacement* from that equilibrium, y(t) = x(t) − x(0) + q0_j
(the belt sag is constant, so a perfect controller ends at q1 exactly); on the ``thesis`` model
r and z are the thesis's own outputs rp4·θ2 (eqs. 83, 99), since in eqs. 77–79 as written the
carriages do not feel their motors (notes, erratum 5). Window 0–2 s (Apêndice G's), 2001
samples. Why 1 mm: the drives are heavily overdamped by the guessed damping cm = c = 0.5
(≈ 2·10⁴ N·s/m reflected to z), so with ±51.9 V the carriage moves at most ≈ 26 mm/s upwards
against gravity; a 50 mm step is a voltage-saturated 2 s ramp for every controller and
compares amplifiers, not control laws. ``--step`` changes it.

The loss (documented in the README)
-----------------------------------
    L = Σ_j [ ∫ (e_j/Δ_j)² dt  +  w_os·∫ relu(sgn(Δ_j)·(y_j − q1_j)/|Δ_j| − 0.01)² dt ]
        + w_u·∫ Σ_j ((u_j − u_ff,j)/Umax_j)² dt

(``--loss itae`` replaces the first term by ∫ t·|e_j/Δ_j| dt), w_os = 1000, w_u = 1e-3:
normalised ISE, a stiff penalty on overshoot beyond 1 %, and a small control-effort term
around the hold voltage. The voltage limit is inside the loop (the controllers clip at
±Umax, the plant's amplifier clips too), so the gradient sees the saturation.
Gains are optimised as log-magnitudes (sign fixed from the initial design) with optax Adam,
optionally after clipping the gradient's global norm (``clip``: ``optax.chain(
optax.clip_by_global_norm(clip), optax.adam(lr))``, used for the full-state feedback);
gradients by ``jax.grad`` through :func:`robotau_jax.simulate.simulate` (its default adjoint,
:mod:`robotau_jax.adjoint`, the same derivative as diffrax's ``RecursiveCheckpointAdjoint``).

Controllers: ``pid``, ``state`` (the thesis's reduced-state feedback on θ1, θ̇1, θ2; its
K1 row 2 + K2 = 100 is the baseline), ``fsf`` (full-state feedback on θ1, θ2, the link and
their rates plus integral action, initialised by LQI on the linearization at the hold
equilibrium with the weights :data:`FSF_WEIGHTS`), ``ctc``. :func:`ise_lower_bound` gives the
ISE no controller within the voltage limit can beat on the vertical step.

Robust tuning draws N plants with every stiffness, damping and inertia (the parameters the
thesis could not measure) scaled by independent factors uniform in [0.7, 1.3] and optimises
the mean loss of the vmapped batch; the controller keeps the nominal model (CTC's inverse
dynamics, the hold voltage).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from robotau_jax import metrics
from robotau_jax.controllers import (CTC, PID, FullStateFeedback, StateFeedback, drive_reflected,
                                     lqr_drive_gains, motor_constants, motor_to_link_ratio,
                                     static_equilibrium, thesis_state_gains, voltage_limits)
from robotau_jax.models import LINK, SHAFT, get_model
from robotau_jax.params import Params, preset
from robotau_jax.references import SampledReference, StepReference
from robotau_jax.simulate import simulate

JOINT_NAMES = ("base", "horizontal", "vertical")
Q0 = (math.pi / 2, 0.5, 0.5)
STEP = (0.02, 0.001, 0.001)
T_END = 2.0
N_SAMPLES = 2001
W_OS = 1000.0
W_U = 1e-3
UNCERTAIN_PREFIXES = ("KT1", "KT2", "c1", "c2", "c3", "cm", "Jm", "Jp1", "Jp2", "Jp3", "Jp4")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def joint_mask(joint: str) -> np.ndarray:
    if joint == "all":
        return np.ones(3, bool)
    m = np.zeros(3, bool)
    m[JOINT_NAMES.index(joint)] = True
    return m


# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class StepProblem:
    model_name: str
    model: object
    p: Params                      # nominal plant (and the controller's model)
    mask: np.ndarray               # joints that step (and whose gains are tuned)
    q0: jnp.ndarray
    q1: jnp.ndarray
    ts: jnp.ndarray
    y0: jnp.ndarray                # nominal equilibrium state
    u_hold: jnp.ndarray

    @property
    def ref(self):
        return StepReference(self.q0, self.q1, 0.0)


def make_problem(model_name="lagrange", joint="vertical", preset_name="thesis_tables",
                 step=None, t_end=T_END, n=N_SAMPLES, p: Params | None = None) -> StepProblem:
    p = preset(preset_name) if p is None else p
    model = get_model(model_name, voltage_limit=True)
    mask = joint_mask(joint)
    step = np.asarray(STEP if step is None else step, float)
    q0 = jnp.asarray(Q0, float)
    q1 = q0 + jnp.asarray(np.where(mask, step, 0.0))
    y0, u_hold = static_equilibrium(model, p, q0)
    umax = np.asarray(voltage_limits(p))
    if np.any(np.abs(np.asarray(u_hold)) > umax):
        k = int(np.argmax(np.abs(np.asarray(u_hold)) / umax))
        raise ValueError(
            f"the {model_name} model cannot be held at rest at q0 within the voltage limit: "
            f"the {JOINT_NAMES[k]} motor needs {float(u_hold[k]):.1f} V (limit {umax[k]:.1f} V)"
            + (" — in eqs. 77-79 as written the carriage weight m2*g acts on theta2v as a torque "
               "without the pulley radius (notes, erratum 5), so no controller within the limit "
               "holds the vertical link on this model; use --model lagrange"
               if model_name == "thesis" and k == 2 else ""))
    ts = jnp.linspace(0.0, t_end, n)
    return StepProblem(model_name, model, p, mask, q0, q1, ts, y0, u_hold)


def outputs(model_name: str, p: Params, ys):
    """Controlled outputs (θ, r, z) [lagrange] or (θ, rp4h·θ2h, rp4v·θ2v) [thesis]."""
    link = ys[:, jnp.array(LINK)]
    if model_name == "thesis":
        sh = ys[:, jnp.array(SHAFT)]
        link = jnp.stack([link[:, 0], p.rp4h * sh[:, 1], p.rp4v * sh[:, 2]], axis=1)
    return link


# ---------------------------------------------------------------------------------------------
# Controllers from gain dicts
def classical_pid_gains(p: Params, wn=(15.0, 15.0, 15.0)) -> dict:
    r"""A classically tuned PID per joint (the baseline where the thesis design is not usable).

    Rigid drive model M·ẍ + B·ẋ = G·U with G = N·Kt/Ra, M and B the link, drive and back-EMF
    terms reflected to the link: PD for a critically damped ω_n (kp = M·ω_n²/G,
    kd = max(2·ζ·ω_n·M − B, 0)/G, so kd = 0 on these overdamped drives), then because the
    drives are so overdamped, kp is set for a first-order closed loop of bandwidth ω_n,
    kp = B·ω_n/G, and ki = kp·ω_n/4 (integral corner a quarter of the bandwidth, Ziegler–
    Nichols-like margin).
    """
    kt, ra = motor_constants(p)
    n = motor_to_link_ratio(p)
    m_d, b_d = drive_reflected(p)
    G = n * kt / ra
    B = b_d + n**2 * kt**2 / ra
    M = m_d + jnp.array([p.Izz1 + p.Izz2 + p.m2 * (p.D**2 + Q0[1] ** 2), p.m2, p.m2])
    wn = jnp.asarray(wn, float)
    kp = B * wn / G
    kd = jnp.maximum(2 * wn * M - B, 0.0) / G + 1e-3 * kp / wn
    ki = kp * wn / 4.0
    return {"kp": kp, "ki": ki, "kd": kd}


def thesis_gains(p: Params, k2: float = 100.0) -> dict:
    """The thesis's design as state gains k (rows b, h, v; columns θ1, θ̇1, θ2) and k2: K1 row 2
    (Uv) on the vertical drive with K2 = 100; base and horizontal (not designed in the thesis)
    get the equivalent of the classical PD (k on θ1 = kp/N, on θ̇1 = kd/N, a tiny θ2 term)."""
    K, _ = thesis_state_gains(p)
    c = classical_pid_gains(p)
    n = motor_to_link_ratio(p)
    k = jnp.stack([c["kp"] / n, c["kd"] / n, 1e-3 * c["kp"] / n], axis=1)
    k = k.at[2].set(jnp.asarray(K[0]))
    k2 = c["kp"].at[2].set(k2)
    return {"k": k, "k2": k2}


def state_to_tunable(p: Params, g: dict) -> dict:
    r"""Re-express state gains for tuning: u = −k1·θ1 − kv·θ̇1 − k3·θ2 + … equals
    −(k1 + k3/i)·θ1 − kv·θ̇1 − k3·(θ2 − θ1/i): a motor-position gain, a velocity gain and a gain on
    the first belt's stretch. The thesis's K1 is nearly a pure stretch gain (k1 + k3/i = 4.5 of
    k3 = 30 818 V/rad), so tuning the raw entries in log space breaks that cancellation at the
    first step; these three are independent."""
    i = jnp.stack([p.ib, p.ih, p.iv])
    k = jnp.asarray(g["k"])
    return {"k_pos": k[:, 0] + k[:, 2] / i, "k_vel": k[:, 1], "k_stretch": k[:, 2],
            "k2": jnp.asarray(g["k2"])}


def classical_state_gains(p: Params) -> dict:
    """Starting point for tuning state feedback: the classical PD in state form (k_pos = kp/N,
    k_vel = kd/N, k2 = kp) and a stretch gain equal to k_pos. (The thesis's K1 is a poor start:
    its closed loop sits in a narrow valley where a 3 % change of one gain moves the DC gain by
    tens of %, and Adam leaves it at the first step.)"""
    c = classical_pid_gains(p)
    n = motor_to_link_ratio(p)
    return {"k_pos": c["kp"] / n, "k_vel": c["kd"] / n, "k_stretch": c["kp"] / n, "k2": c["kp"]}


def tunable_to_state(p: Params, g: dict) -> dict:
    i = jnp.stack([p.ib, p.ih, p.iv])
    k = jnp.stack([g["k_pos"] - g["k_stretch"] / i, g["k_vel"], g["k_stretch"]], axis=1)
    return {"k": k, "k2": g["k2"]}


def ctc_initial_gains(wn=(15.0, 15.0, 15.0)) -> dict:
    wn = jnp.asarray(wn, float)
    return {"kp": wn**2, "kd": 2 * wn}


# LQI weights of the full-state design (``robotau_jax.controllers.lqr_weights``), chosen by a
# small grid over (ti, dv, du, w_belt) on the nominal step (best ISE with overshoot < 5 %):
# Q = diag(w_belt/dx², w_belt/dx², 1/dx², 0, 0, 1/dv², 1/(dx·ti)²), R = 1/du², dx = 1 mm.
FSF_WEIGHTS = {"dx": 1e-3, "dv": 0.05, "ti": 0.3, "w_belt": 1e-2, "du": 100.0}


def fsf_initial_gains(prob: "StepProblem", weights: dict | None = None) -> dict:
    """LQI design on the linearization of the plant model at the operating point (the hold
    equilibrium): ``{"k": (3, 6), "ki": (3,)}``."""
    g, _ = lqr_drive_gains(prob.model, prob.p, prob.y0, prob.u_hold,
                           FSF_WEIGHTS if weights is None else weights)
    return g


def initial_gains(kind: str, p: Params, prob: "StepProblem | None" = None) -> dict:
    if kind == "fsf":
        if prob is None:
            prob = make_problem(p=p)
        return fsf_initial_gains(prob)
    if kind == "pid":
        return classical_pid_gains(p)
    if kind == "state":
        return classical_state_gains(p)
    if kind == "ctc":
        return ctc_initial_gains()
    raise ValueError(f"unknown controller {kind!r}; use pid|state|fsf|ctc")


def build_controller(kind: str, gains: dict, prob: StepProblem, y_op, ref=None):
    p = prob.p
    ref = prob.ref if ref is None else ref
    if kind == "pid":
        return PID(p, ref, gains["kp"], gains["ki"], gains["kd"], u_ff=prob.u_hold)
    if kind == "state":
        g = gains if "k" in gains else tunable_to_state(p, gains)
        return StateFeedback(p, ref, g["k"], g["k2"], y_op=y_op, q_op=prob.q0, u_ff=prob.u_hold)
    if kind == "fsf":
        return FullStateFeedback(p, ref, gains["k"], gains["ki"], y_op=y_op, q_op=prob.q0,
                                 u_ff=prob.u_hold)
    if kind == "ctc":
        return CTC(p, ref, gains["kp"], gains["kd"])
    raise ValueError(f"unknown controller {kind!r}; use pid|state|fsf|ctc")


# ---------------------------------------------------------------------------------------------
# Log-space parametrisation
def free_masks(kind: str, gains: dict, mask: np.ndarray) -> dict:
    out = {}
    for name, g in gains.items():
        g = np.asarray(g)
        jm = mask if g.ndim == 1 else mask[:, None] * np.ones_like(g, bool)
        out[name] = jm & (g != 0)
    return out


def to_log(gains: dict):
    return ({k: jnp.log(jnp.abs(jnp.where(v == 0, 1.0, v))) for k, v in gains.items()},
            {k: jnp.sign(v) for k, v in gains.items()})


def from_log(theta: dict, signs: dict, fixed: dict, free: dict) -> dict:
    return {k: jnp.where(free[k], signs[k] * jnp.exp(theta[k]), fixed[k]) for k in fixed}


# ---------------------------------------------------------------------------------------------
def run_step(kind, gains, prob: StepProblem, p_plant=None, y0=None, *, max_steps=30_000,
             throw=True):
    p_plant = prob.p if p_plant is None else p_plant
    y0 = prob.y0 if y0 is None else y0
    ctrl = build_controller(kind, gains, prob, y0)
    return simulate(prob.model, p_plant, y0, prob.ts, controller=ctrl, max_steps=max_steps,
                    throw=throw)


def step_loss(tr, prob: StepProblem, p_plant, loss="ise"):
    y = outputs(prob.model_name, p_plant, tr.ys)
    y = y - y[0] + prob.q0
    delta = jnp.where(jnp.asarray(prob.mask), prob.q1 - prob.q0, 1.0)
    e = (prob.q1 - y) / delta
    sel = jnp.asarray(prob.mask, float)
    ts = prob.ts
    if loss == "itae":
        track = metrics.trapezoid((ts - ts[0])[:, None] * jnp.abs(e), ts)
    else:
        track = metrics.trapezoid(e**2, ts)
    over = metrics.trapezoid(jax.nn.relu(jnp.sign(delta) * (y - prob.q1) / jnp.abs(delta) - 0.01) ** 2, ts)
    umax = voltage_limits(prob.p)
    eff = metrics.trapezoid(jnp.sum(((tr.us - prob.u_hold) / umax) ** 2, axis=1), ts)
    return jnp.sum(sel * (track + W_OS * over)) + W_U * eff


def sample_plants(p: Params, n: int, spread: float = 0.3, seed: int = 0) -> Params:
    """A batched Params (leading axis n): each unknown parameter × U(1−spread, 1+spread)."""
    rng = np.random.default_rng(seed)
    names = [f.name for f in dataclasses.fields(Params)]
    vals = {}
    for name in names:
        v = float(getattr(p, name))
        if any(name.startswith(pre) and len(name) == len(pre) + 1 for pre in UNCERTAIN_PREFIXES):
            vals[name] = jnp.asarray(v * rng.uniform(1 - spread, 1 + spread, n))
        else:
            vals[name] = jnp.full(n, v)
    return Params(**vals)


def batch_equilibria(prob: StepProblem, plants: Params):
    return jax.vmap(lambda pp: static_equilibrium(prob.model, pp, prob.q0)[0])(plants)


# ---------------------------------------------------------------------------------------------
def tune(kind: str, prob: StepProblem, *, steps: int = 60, lr: float = 0.1, loss: str = "ise",
         robust: int = 0, spread: float = 0.3, seed: int = 0, init: dict | None = None,
         clip: float | None = None):
    """Adam on the log-gains (``clip``: clip the gradient's global norm first,
    ``optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))``). Returns (best gains,
    history of losses)."""
    g0 = initial_gains(kind, prob.p, prob) if init is None else init
    g0 = {k: jnp.asarray(v, float) for k, v in g0.items()}
    free = free_masks(kind, g0, prob.mask)
    theta, signs = to_log(g0)

    if robust:
        plants = sample_plants(prob.p, robust, spread, seed)
        y0s = batch_equilibria(prob, plants)

        def objective(th):
            g = from_log(th, signs, g0, free)

            def one(pp, y0):
                tr = run_step(kind, g, prob, pp, y0, throw=False)
                val = step_loss(tr, prob, pp, loss)
                return jnp.where(tr.ok, val, 1e3)
            return jnp.mean(jax.vmap(one)(plants, y0s))
    else:
        def objective(th):
            g = from_log(th, signs, g0, free)
            tr = run_step(kind, g, prob, throw=False)
            return jnp.where(tr.ok, step_loss(tr, prob, prob.p, loss), 1e3)

    opt = optax.adam(lr, b1=0.5)
    if clip is not None:
        opt = optax.chain(optax.clip_by_global_norm(clip), opt)
    state = opt.init(theta)
    vg = eqx.filter_jit(jax.value_and_grad(objective))

    @eqx.filter_jit
    def update(th, st, grad):
        grad = jax.tree_util.tree_map(lambda gr, f: jnp.where(f & jnp.isfinite(gr), gr, 0.0), grad, free)
        upd, st = opt.update(grad, st, th)
        return optax.apply_updates(th, upd), st

    best = (math.inf, theta)
    history = []
    t0 = time.time()
    for it in range(steps):
        val, grad = vg(theta)
        val = float(val)
        history.append(val)
        if math.isfinite(val) and val < best[0]:
            best = (val, theta)
        if it % 5 == 0 or it == steps - 1:
            log(f"tune {kind}: step {it + 1}/{steps} loss {val:.5g} (best {best[0]:.5g}) "
                f"[{time.time() - t0:.0f} s]")
        theta, state = update(theta, state, grad)
    return from_log(best[1], signs, g0, free), history


# ---------------------------------------------------------------------------------------------
def evaluate(kind: str, gains: dict, prob: StepProblem, p_plant=None, y0=None) -> dict:
    """Metrics per stepped joint: {joint: M}."""
    p_plant = prob.p if p_plant is None else p_plant
    tr = run_step(kind, gains, prob, p_plant, y0, throw=False)
    if not bool(tr.ok):
        return {JOINT_NAMES[j]: {"unstable_or_failed": True} for j in np.flatnonzero(prob.mask)}
    y = outputs(prob.model_name, p_plant, tr.ys)
    y = y - y[0] + prob.q0
    out = {}
    for j in np.flatnonzero(prob.mask):
        m = metrics.to_floats(metrics.step_metrics(prob.ts, y[:, j], prob.q1[j], tr.us[:, j]))
        out[JOINT_NAMES[j]] = {k: m[k] for k in metrics.METRIC_NAMES}
    return out


def evaluate_batch(kind, gains, prob: StepProblem, n: int, spread=0.3, seed=1) -> dict:
    """Mean and worst case of each metric over n plants drawn from the uncertainty."""
    plants = sample_plants(prob.p, n, spread, seed)
    y0s = batch_equilibria(prob, plants)
    rows = []
    for i in range(n):
        pp = jax.tree_util.tree_map(lambda a: a[i], plants)
        rows.append(evaluate(kind, gains, prob, pp, y0s[i]))
    out = {}
    for jn in rows[0]:
        ms = [r[jn] for r in rows]
        if any("unstable_or_failed" in m for m in ms):
            out[jn] = {"failed": sum("unstable_or_failed" in m for m in ms), "n": n}
            ms = [m for m in ms if "unstable_or_failed" not in m]
            if not ms:
                continue
        mean, worst = {}, {}
        for k in metrics.METRIC_NAMES:
            v = [m[k] for m in ms]
            fin = [x for x in v if x is not None]
            mean[k] = float(np.mean(fin)) if len(fin) == len(v) else None
            worst[k] = max(fin) if len(fin) == len(v) else None
        out.setdefault(jn, {}).update({"mean": mean, "worst": worst, "n": n})
    return out


def gains_json(g: dict) -> dict:
    return {k: np.asarray(v).tolist() for k, v in g.items()}


def is_stable_design(kind, gains, prob) -> bool:
    """The design does not fail on this plant: the solve succeeds and the output stays within
    10 step sizes of the reference and comes to rest (a badly-off but stable design, such as
    the thesis's on ``lagrange``, counts as stable: its steady-state error is reported)."""
    tr = run_step(kind, gains, prob, throw=False)
    if not bool(tr.ok):
        return False
    y = outputs(prob.model_name, prob.p, tr.ys)
    y = y - y[0] + prob.q0
    d = np.abs(np.asarray(prob.q1 - prob.q0))[prob.mask]
    e = np.abs(np.asarray(prob.q1 - y))[:, prob.mask]
    tail = np.asarray(y)[-len(y) // 10:, prob.mask]
    return bool(np.all(e < 10 * d) and np.all(np.ptp(tail, axis=0) < 0.05 * d))


# ---------------------------------------------------------------------------------------------
# Tracking the thesis's line and arc
def thesis_reference(name: str, dt: float = 0.002, t_extra: float = 2.0):
    """SampledReference of the thesis's line (Apêndice E) or arc (Apêndice F), joint space via IK
    (``robotau_jax.trajectory``), plus the Cartesian samples; tf = 16 s, then held 2 s."""
    from robotau_jax import trajectory as trj

    traj = trj.thesis_line() if name == "line" else trj.thesis_arc()
    ts = jnp.arange(0.0, traj.tf + t_extra + 0.5 * dt, dt)
    s = traj.sample(ts)
    return SampledReference(ts, s.q, s.qd, s.qdd), s


def track(kind: str, gains: dict, name: str, p: Params | None = None, n_out: int = 1801):
    """Closed-loop tracking on ``lagrange`` (all three joints). Returns a dict of errors and the
    sampled arrays for plotting."""
    from robotau_jax.kinematics import fk

    p = preset() if p is None else p
    ref, s = thesis_reference(name)
    q0 = s.q[0]
    model = get_model("lagrange", voltage_limit=True)
    y0, u_hold = static_equilibrium(model, p, q0)
    ts = jnp.linspace(0.0, float(ref.ts[-1]), n_out)
    prob = StepProblem("lagrange", model, p, np.ones(3, bool), q0, q0, ts, y0, u_hold)
    ctrl = build_controller(kind, gains, prob, y0, ref=ref)
    tr = simulate(model, p, y0, ts, controller=ctrl, max_steps=200_000, throw=False)
    if not bool(tr.ok):
        return {"failed": True}
    q = tr.ys[:, jnp.array(LINK)]
    qr = jax.vmap(lambda t: ref(t)[0])(ts)
    # the belts sag under gravity by a constant amount: compare displacements for z as in the
    # step tests, absolute values for θ and r (no static load there)
    q = q.at[:, 2].add(-(q[0, 2] - q0[2]))
    e = qr - q
    p_act = jax.vmap(lambda qq: fk(qq, p.D))(q)
    p_ref = jax.vmap(lambda qq: fk(qq, p.D))(qr)
    ec = jnp.linalg.norm(p_act - p_ref, axis=1)
    res = {
        "joint_rms": np.sqrt(np.mean(np.asarray(e) ** 2, axis=0)).tolist(),
        "joint_max": np.max(np.abs(np.asarray(e)), axis=0).tolist(),
        "cartesian_rms_m": float(np.sqrt(np.mean(np.asarray(ec) ** 2))),
        "cartesian_max_m": float(np.max(np.asarray(ec))),
        "peak_voltage": np.max(np.abs(np.asarray(tr.us)), axis=0).tolist(),
    }
    arrays = {"ts": np.asarray(ts), "q": np.asarray(q), "q_ref": np.asarray(qr),
              "p": np.asarray(p_act), "p_ref": np.asarray(p_ref), "u": np.asarray(tr.us)}
    return res, arrays


# ---------------------------------------------------------------------------------------------
# What any controller can reach: minimum-ISE voltage under the limit
def ise_lower_bound(prob: StepProblem, *, joint: int = 2, dt: float = 2e-3, horizon: float = 1.0):
    r"""The smallest ISE that *any* controller (feedback or open loop, knowing the plant
    exactly) can reach on this step within the voltage limit.

    The drive of ``joint`` on ``lagrange`` is linear (linear belts, constant gravity) up to the
    voltage clip, and it decouples from the others for the vertical link, so with a
    zero-order-hold voltage sequence u_k (step ``dt``) the link response is z = Φ·(u − u_hold)
    with Φ the lower-triangular Toeplitz matrix of the exact discretization of
    :func:`robotau_jax.controllers.drive_linearization`. Minimising Σ(q1 − z_k)²·dt subject
    to −Umax ≤ u_k ≤ Umax is a bounded linear least-squares problem
    (``scipy.optimize.lsq_linear``, BVLS), convex, so its optimum is global. The voltage
    sequence found is then replayed open loop through the nonlinear simulation, and the
    ISE/overshoot reported are those of that replay, with the same metrics as the controllers.
    The optimisation runs over the first ``horizon`` seconds (the voltage is the hold voltage
    after it): its discrete optimum, the ISE over [0, horizon] only, is a *lower* bound for the
    ISE of any controller over the window; the replay over the whole window is an *achieved*
    ISE. The two agree to a few 1e-4 relative when the optimum has settled within the horizon.
    Returns a dict with both, the replay's metrics and the voltage sequence.
    """
    import scipy.linalg
    import scipy.optimize

    from robotau_jax.controllers import drive_linearization
    from robotau_jax.simulate import SampledInput

    t_end = min(horizon, float(prob.ts[-1]))
    a, b = drive_linearization(prob.model, prob.p, prob.y0, prob.u_hold)[joint]
    m = scipy.linalg.expm(np.block([[a, b], [np.zeros((1, 7))]]) * dt)
    ad, bd = m[:6, :6], m[:6, 6:]
    n = int(round(t_end / dt))
    h = np.empty(n)
    x = bd[:, 0].copy()
    for k in range(n):
        h[k] = x[2]
        x = ad @ x
    phi = np.zeros((n, n))
    for i in range(n):
        phi[i:, i] = h[:n - i]
    delta = float(prob.q1[joint] - prob.q0[joint])
    uh = float(prob.u_hold[joint])
    um = float(voltage_limits(prob.p)[joint])
    sq = math.sqrt(dt)
    res = scipy.optimize.lsq_linear(phi * sq, np.full(n, delta) * sq, bounds=(-um - uh, um - uh),
                                    method="bvls", tol=1e-14, max_iter=50_000)
    # replay: the optimum over the first 80 % of the horizon (the last samples of a truncated
    # problem are free to do anything: their effect falls after it), then the hold voltage
    n_keep = int(0.8 * n)
    u = np.tile(np.asarray(prob.u_hold), (n_keep + 1, 1))
    u[:n_keep, joint] = res.x[:n_keep] + uh
    ts_u = np.arange(n_keep + 1) * dt
    inp = SampledInput(jnp.asarray(ts_u), jnp.asarray(u), hold="zoh")
    tr = simulate(prob.model, prob.p, prob.y0, prob.ts, input=inp, max_steps=100_000)
    y = outputs(prob.model_name, prob.p, tr.ys)
    y = y - y[0] + prob.q0
    mets = metrics.to_floats(metrics.step_metrics(prob.ts, y[:, joint], prob.q1[joint], tr.us[:, joint]))
    discrete = float((np.sum((delta - phi @ res.x) ** 2) + 0.5 * delta**2) * dt)
    return {"metrics": {k: mets[k] for k in metrics.METRIC_NAMES}, "lower_bound_ise": discrete,
            "dt": dt, "horizon_s": t_end, "solver_status": int(res.status),
            "saturated_fraction_first_50ms": float(np.mean(np.isclose(np.abs(u[: int(0.05 / dt), joint]), um))),
            "replayed_s": n_keep * dt,
            "u": u[:, joint]}
