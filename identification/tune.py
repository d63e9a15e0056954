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
carriages do not feel their motors (docs/model.md, erratum 5). Window 0–2 s (Apêndice G's), 2001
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
import hashlib
import json
import math
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from robotau_jax import metrics
from robotau_jax.controllers import CTC, PID, FullStateFeedback, StateFeedback
from robotau_jax.design import classical_pid_gains, ctc_initial_gains, lqr_drive_gains
from robotau_jax.drive import motor_to_link_ratio, voltage_limits
from robotau_jax.equilibrium import static_equilibrium
from robotau_jax.layout import OPERATING_POINT
from robotau_jax.models import LINK, SHAFT, get_model
from robotau_jax.params import UNKNOWN_NAMES, Params, preset
from robotau_jax.references import StepReference
from robotau_jax.simulate import simulate

from .io import DataError, restore_tree, resume_checkpoint, save_checkpoint, tree_arrays
from .parametrization import from_signed_log, signed_log
from .progress import log, progress_bar

JOINT_NAMES = ("base", "horizontal", "vertical")
Q0 = OPERATING_POINT
STEP = (0.02, 0.001, 0.001)
T_END = 2.0
N_SAMPLES = 2001
W_OS = 1000.0
W_U = 1e-3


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


def step_targets(joint: str, step=None) -> tuple[np.ndarray, jnp.ndarray, jnp.ndarray]:
    """The joints that step (a mask), where the arm rests (q0) and where the step ends (q1)."""
    mask = joint_mask(joint)
    step = np.asarray(STEP if step is None else step, float)
    q0 = jnp.asarray(Q0, float)
    return mask, q0, q0 + jnp.asarray(np.where(mask, step, 0.0))


def make_problem(model_name="lagrange", joint="vertical", preset_name="thesis_tables",
                 step=None, t_end=T_END, n=N_SAMPLES, p: Params | None = None) -> StepProblem:
    p = preset(preset_name) if p is None else p
    model = get_model(model_name, voltage_limit=True)
    mask, q0, q1 = step_targets(joint, step)
    y0, u_hold = static_equilibrium(model, p, q0)
    umax = np.asarray(voltage_limits(p))
    if np.any(np.abs(np.asarray(u_hold)) > umax):
        k = int(np.argmax(np.abs(np.asarray(u_hold)) / umax))
        raise ValueError(
            f"the {model_name} model cannot be held at rest at q0 within the voltage limit: "
            f"the {JOINT_NAMES[k]} motor needs {float(u_hold[k]):.1f} V (limit {umax[k]:.1f} V)"
            + (" — in eqs. 77-79 as written the carriage weight m2*g acts on theta2v as a torque "
               "without the pulley radius (docs/model.md, erratum 5), so no controller within the limit "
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
def state_to_tunable(p: Params, g: dict) -> dict:
    r"""Re-express state gains for tuning: u = −k1·θ1 − kv·θ̇1 − k3·θ2 + … equals
    −(k1 + k3/i)·θ1 − kv·θ̇1 − k3·(θ2 − θ1/i): a motor-position gain, a velocity gain and a gain on
    the first belt's stretch. The thesis's K1 is nearly a pure stretch gain (k1 + k3/i = 4.5 of
    k3 = 30 818 V/rad), so tuning the raw entries in log space breaks that cancellation at the
    first step; these three are independent."""
    i = p.stack("i")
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
    i = p.stack("i")
    k = jnp.stack([g["k_pos"] - g["k_stretch"] / i, g["k_vel"], g["k_stretch"]], axis=1)
    return {"k": k, "k2": g["k2"]}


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


def gains_from_json(raw, template: dict, source: str) -> dict:
    """Gains read from JSON (``robotau tune --out``'s result, or its ``gains`` object alone),
    checked against ``template`` (the controller's own gains): the same names, each a finite
    number or nested list of the template's shape."""
    if isinstance(raw, dict) and isinstance(raw.get("gains"), dict):
        raw = raw["gains"]
    if not isinstance(raw, dict):
        raise ValueError(f"{source}: expected a JSON object of gains {{name: value}} with the names "
                         f"{sorted(template)}; got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(template))
    missing = sorted(set(template) - set(raw))
    if unknown or missing:
        raise ValueError(f"{source}: gains must be exactly {sorted(template)}"
                         + (f"; unknown {unknown}" if unknown else "")
                         + (f"; missing {missing}" if missing else ""))
    out = {}
    for k, v in raw.items():
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{source}: gain {k!r} is not a number or a list of numbers") from None
        want = np.shape(template[k])
        if a.shape != want and a.shape != ():
            raise ValueError(f"{source}: gain {k!r} has shape {list(a.shape)}, expected {list(want)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{source}: gain {k!r} is not finite")
        out[k] = jnp.broadcast_to(jnp.asarray(a), want)
    return out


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
        if name in UNKNOWN_NAMES:
            vals[name] = jnp.asarray(v * rng.uniform(1 - spread, 1 + spread, n))
        else:
            vals[name] = jnp.full(n, v)
    return Params(**vals)


def batch_equilibria(prob: StepProblem, plants: Params):
    return jax.vmap(lambda pp: static_equilibrium(prob.model, pp, prob.q0)[0])(plants)


# ---------------------------------------------------------------------------------------------
CHECKPOINT_KEYS = ("fingerprint", "iteration", "n_theta", "n_state", "best_loss", "history")
SAVE_EVERY_S = 1.0          # a tuning's checkpoint is rewritten at most this often (an iteration
                            # can take 50 ms; saving each would cost a tenth of the run)


def fingerprint(kind: str, model_name: str, p: Params, q0, q1, t_end: float, n: int,
                **options) -> str:
    """What a tuning's checkpoint must have been made from: the controller, the plant, the
    step (from q0 to q1, ``n`` samples over ``t_end`` s) and every option of :func:`tune`
    (``init``, the initial gains given, None for the default design's)."""
    h = hashlib.sha256()
    h.update(json.dumps({"kind": kind, "model": model_name,
                         "p": {k: float(v) for k, v in p.to_dict().items()},
                         "q0": np.asarray(q0, float).tolist(), "q1": np.asarray(q1, float).tolist(),
                         "t_end": float(t_end), "n": int(n)}, sort_keys=True).encode())
    h.update(json.dumps(options, sort_keys=True, default=lambda v: np.asarray(v).tolist()).encode())
    return h.hexdigest()[:16]


def read_checkpoint(path: Path, fp: str) -> dict | None:
    """The arrays of a tuning's checkpoint made with fingerprint ``fp`` (None, said so, where
    there is none); one that cannot be read, is incomplete or belongs to another tuning is
    refused, naming it and how to go on."""
    ck = resume_checkpoint(path, fp, CHECKPOINT_KEYS,
                           "tuning (controller, plant, step or options differ)")
    if ck is None:
        return None
    n_theta, n_state = int(ck["n_theta"]), int(ck["n_state"])
    keys = ([f"x{k}" for k in range(n_theta)] + [f"b{k}" for k in range(n_theta)]
            + [f"s{k}" for k in range(n_state)])
    if any(k not in ck for k in keys) or np.ndim(ck["history"]) != 1 \
            or len(ck["history"]) != int(ck["iteration"]):
        raise DataError(f"{path}: the checkpoint is incomplete (tuning state); delete it to start "
                        "over, or run without --resume")
    return ck


def tune(kind: str, prob: StepProblem, *, steps: int = 60, lr: float = 0.1, loss: str = "ise",
         robust: int = 0, spread: float = 0.3, seed: int = 0, init: dict | None = None,
         clip: float | None = None, progress: bool = True, checkpoint: str | Path | None = None,
         resume: bool = False):
    """Adam on the log-gains (``clip``: clip the gradient's global norm first,
    ``optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))``). Returns (best gains,
    history of losses).

    ``checkpoint``: a ``.npz`` file the loop's state (log-gains, Adam's moments, the best so
    far, the history) is saved to after an iteration, atomically, at most every
    :data:`SAVE_EVERY_S` seconds (the first iteration's always); with ``resume`` the loop
    continues from it exactly, to the same gains an uninterrupted run ends with. A checkpoint
    of another tuning (controller, plant, step or any option differs) is refused before any
    work."""
    checkpoint = None if checkpoint is None else Path(checkpoint)
    fp = fingerprint(kind, prob.model_name, prob.p, prob.q0, prob.q1, prob.ts[-1], prob.ts.shape[0],
                     steps=steps, lr=lr, loss=loss, robust=robust, spread=spread, seed=seed,
                     clip=clip, init=init)
    resume_from = read_checkpoint(checkpoint, fp) if resume and checkpoint is not None else None
    g0 = initial_gains(kind, prob.p, prob) if init is None else init
    g0 = {k: jnp.asarray(v, float) for k, v in g0.items()}
    free = free_masks(kind, g0, prob.mask)
    theta, signs = signed_log(g0)

    if robust:
        plants = sample_plants(prob.p, robust, spread, seed)
        y0s = batch_equilibria(prob, plants)

        def objective(th):
            g = from_signed_log(th, signs, g0, free)

            def one(pp, y0):
                tr = run_step(kind, g, prob, pp, y0, throw=False)
                val = step_loss(tr, prob, pp, loss)
                return jnp.where(tr.ok, val, 1e3)
            return jnp.mean(jax.vmap(one)(plants, y0s))
    else:
        def objective(th):
            g = from_signed_log(th, signs, g0, free)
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
    history: list[float] = []
    it0 = 0
    if resume_from is not None:
        ck, fresh = resume_from, theta
        theta = restore_tree(fresh, [ck[f"x{k}"] for k in range(int(ck["n_theta"]))], checkpoint)
        state = restore_tree(state, [ck[f"s{k}"] for k in range(int(ck["n_state"]))], checkpoint)
        best = (float(ck["best_loss"]),
                restore_tree(fresh, [ck[f"b{k}"] for k in range(int(ck["n_theta"]))], checkpoint))
        history = [float(v) for v in ck["history"]]
        it0 = int(ck["iteration"])
        log(f"resuming from {checkpoint} at iteration {it0} of {steps}")
    saved_at = -math.inf
    with progress_bar(steps, f"tune {kind}", enabled=progress) as bar:
        bar.update(it0)
        for it in range(it0, steps):
            val, grad = vg(theta)
            val = float(val)
            history.append(val)
            if math.isfinite(val) and val < best[0]:
                best = (val, theta)
            theta, state = update(theta, state, grad)
            if checkpoint is not None and time.monotonic() - saved_at >= SAVE_EVERY_S:
                saved_at = time.monotonic()
                xs, ss, bs = tree_arrays(theta), tree_arrays(state), tree_arrays(best[1])
                save_checkpoint(checkpoint, fingerprint=fp, iteration=it + 1, n_theta=len(xs),
                                n_state=len(ss), best_loss=best[0],
                                history=np.asarray(history, dtype=np.float64),
                                **{f"x{k}": a for k, a in enumerate(xs)},
                                **{f"s{k}": a for k, a in enumerate(ss)},
                                **{f"b{k}": a for k, a in enumerate(bs)})
            bar.update(1)               # where Ctrl-C stops the loop: at most SAVE_EVERY_S after a checkpoint
            bar.set_postfix_str(f"loss {val:.5g} (best {best[0]:.5g})")
    return from_signed_log(best[1], signs, g0, free), history
