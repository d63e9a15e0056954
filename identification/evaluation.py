r"""Evaluating a controller on the arm: step metrics on the nominal and on sampled plants,
stability of a design, tracking of the thesis's Cartesian paths, and the smallest ISE any
controller within the voltage limit can reach on a step (:func:`ise_lower_bound`)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from robotau_jax import metrics
from robotau_jax.equilibrium import static_equilibrium
from robotau_jax.drive import voltage_limits
from robotau_jax.models import LINK, get_model
from robotau_jax.params import Params, preset
from robotau_jax.references import SampledReference
from robotau_jax.simulate import simulate

from .tune import (JOINT_NAMES, StepProblem, batch_equilibria, build_controller, outputs, run_step,
                   sample_plants)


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
    :func:`robotau_jax.design.drive_linearization`. Minimising Σ(q1 − z_k)²·dt subject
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

    from robotau_jax.design import drive_linearization
    from robotau_jax.inputs import SampledInput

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
