"""Control: thesis pole placement, metrics, controllers in the loop, gradient tuning."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotau_jax import metrics
from robotau_jax.controllers import CTC, PID, StateFeedback
from robotau_jax.design import thesis_state_gains
from robotau_jax.equilibrium import hold_voltage, static_equilibrium
from robotau_jax.models import Lagrange, Thesis
from robotau_jax.params import preset
from robotau_jax.references import StepReference
from robotau_jax.simulate import simulate

K1_THESIS = np.array([[-10264.11, -8.10, 30817.61], [5223.00, 0.0, -14923.96]])  # eq. 98


def test_place_matches_thesis_k1():
    K, cl = thesis_state_gains(preset("thesis_appendix_g"))
    big = np.abs(K1_THESIS) > 100
    np.testing.assert_allclose(K[big], K1_THESIS[big], rtol=5e-3)
    assert abs(K[0, 1] - K1_THESIS[0, 1]) < 0.2 and abs(K[1, 1]) < 0.05
    np.testing.assert_allclose(np.sort(cl.real), [-31.0, -6.0, -3.1], rtol=1e-8)
    assert np.allclose(cl.imag, 0)


def test_place_cli_json(capsys):
    from identification.cli import main

    assert main(["place", "--joint", "vertical", "--poles", "-3.1", "-6", "-31", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert np.asarray(out["K"]).shape == (2, 3)
    assert sorted(round(re, 6) for re, im in out["closed_loop_poles"]) == [-31.0, -6.0, -3.1]


def test_metrics_on_second_order_response():
    wn, zeta = 10.0, 0.5
    ts = jnp.linspace(0.0, 3.0, 30001)
    wd = wn * np.sqrt(1 - zeta**2)
    phi = np.arccos(zeta)
    y = 1 - np.exp(-zeta * wn * ts) * np.sin(wd * ts + phi) / np.sqrt(1 - zeta**2)
    u = 2.0 * jnp.ones_like(ts)
    m = metrics.step_metrics(ts, y, 1.0, u)
    assert float(m["overshoot_pct"]) == pytest.approx(100 * np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), rel=1e-4)
    # ISE of a standard 2nd-order step: (1 + 4ζ²)/(4ζωn)
    assert float(m["ise"]) == pytest.approx((1 + 4 * zeta**2) / (4 * zeta * wn), rel=1e-3)
    assert 0.6 < float(m["settling_time_s"]) < 0.9       # ≈ 4/(ζωn) = 0.8, 2 % band
    assert float(m["steady_state_error"]) < 1e-4
    assert float(m["peak_voltage"]) == 2.0
    # never settles → inf; no overshoot for a first-order response
    y1 = 1 - np.exp(-ts / 2.0)
    m1 = metrics.step_metrics(ts, y1, 1.0, u)
    assert np.isinf(float(m1["settling_time_s"])) and float(m1["overshoot_pct"]) == 0.0
    assert metrics.to_floats(m1)["settling_time_s"] is None


@pytest.fixture(scope="module")
def vertical_step():
    p = preset()
    model = Lagrange(voltage_limit=True)
    q0 = jnp.array([jnp.pi / 2, 0.5, 0.5])
    y0, u0 = static_equilibrium(model, p, q0)
    return p, model, q0, y0, u0


def test_equilibrium_hold_voltage(vertical_step):
    p, model, q0, y0, u0 = vertical_step
    np.testing.assert_allclose(np.asarray(u0), np.asarray(hold_voltage(p, q0)), atol=1e-9)
    assert float(u0[2]) == pytest.approx(14.602, abs=1e-3)
    assert np.max(np.abs(np.asarray(model(p, y0, u0)))) < 1e-8
    # eqs. 77-79 as written need ~635 V to hold the carriage (erratum 5)
    _, ut = static_equilibrium(Thesis(), p, q0)
    assert float(ut[2]) > 600


def test_pid_anti_windup_respects_limit(vertical_step):
    p, model, q0, y0, u0 = vertical_step
    ref = StepReference(q0, q0.at[2].add(0.05), 0.0)   # 50 mm: saturates for a second
    ts = jnp.linspace(0, 0.5, 101)
    run = eqx.filter_jit(lambda c: simulate(model, p, y0, ts, controller=c))
    pid = PID(p, ref, [0, 0, 5e4], [0, 0, 5e4], [0, 0, 0], u_ff=u0)
    tr = run(pid)
    umax = float(p.Umaxv)
    assert np.max(np.abs(np.asarray(tr.us))) <= umax + 1e-9
    assert np.max(np.abs(np.asarray(tr.us[:, 2]))) == pytest.approx(umax)
    # back-calculation unwinds the integral while saturated; without it (kaw = 0) x grows as ki·∫e dt
    tr0 = run(PID(p, ref, [0, 0, 5e4], [0, 0, 5e4], [0, 0, 0], u_ff=u0, kaw=0.0))
    assert float(tr0.xs[-1, 2]) > float(tr.xs[-1, 2]) + 500


def test_state_feedback_and_ctc_run(vertical_step):
    p, model, q0, y0, u0 = vertical_step
    ref = StepReference(q0, q0.at[2].add(0.001), 0.0)
    K, _ = thesis_state_gains(p)
    sf = StateFeedback(p, ref, jnp.zeros((3, 3)).at[2].set(jnp.asarray(K[0])), [0, 0, 100.0],
                       y_op=y0, q_op=q0, u_ff=u0)
    u, dx = sf(0.0, y0, sf.init_state())
    assert float(u[2]) == pytest.approx(float(u0[2]) + 0.1) and dx.shape == (0,)
    ctc = CTC(p, ref, [900.0] * 3, [60.0] * 3)
    u, _ = ctc(0.0, y0, ctc.init_state())
    # at rest with zero error CTC gives the gravity hold plus kp·e through the reflected mass
    assert float(u[0]) == pytest.approx(0.0, abs=1e-9)
    ts = jnp.linspace(0, 0.6, 61)
    tr = simulate(model, p, y0, ts, controller=ctc)
    z = tr.ys[:, 8] - tr.ys[0, 8]
    assert abs(float(z[-1]) - 0.001) < 5e-5
    assert np.max(np.abs(np.asarray(tr.us))) <= float(p.Umaxv) + 1e-9


@pytest.fixture(scope="module")
def short_problem():
    from identification import tune as T

    return T.make_problem("lagrange", "vertical", t_end=0.5, n=251)


def test_loss_gradient_matches_finite_difference(short_problem):
    from identification import tune as T

    prob = short_problem
    g0 = T.initial_gains("pid", prob.p)

    def f(logkp):
        g = dict(g0)
        g["kp"] = g0["kp"].at[2].multiply(jnp.exp(logkp))
        return T.step_loss(T.run_step("pid", g, prob), prob, prob.p)

    grad = eqx.filter_jit(jax.grad(f))(0.0)
    fj = eqx.filter_jit(f)
    h = 1e-4
    fd = (fj(h) - fj(-h)) / (2 * h)
    assert float(grad) == pytest.approx(float(fd), rel=1e-3)


def test_few_adam_steps_reduce_loss(short_problem):
    from identification import tune as T

    _, hist = T.tune("pid", short_problem, steps=4, lr=0.05)
    assert min(hist[1:]) < hist[0]


def test_an_interrupted_tuning_resumes_to_the_same_gains(short_problem, tmp_path, monkeypatch,
                                                        copy_checkpoint_at):
    """The checkpoint a tuning leaves when Ctrl-C stops it at the progress bar after 2 of 4
    iterations (it is saved before the bar moves), resumed: the same gains and losses as the
    tuning run through; a checkpoint of another tuning or one that cannot be read is refused,
    naming it."""
    from identification import io
    from identification import tune as T

    ck, at2 = tmp_path / "t.json.ckpt.npz", tmp_path / "at2.ckpt.npz"
    monkeypatch.setattr(T, "SAVE_EVERY_S", 0.0)         # a checkpoint after every iteration
    restore_bar = copy_checkpoint_at(T, ck, at2, 2)
    whole, hist = T.tune("pid", short_problem, steps=4, lr=0.05, progress=False, checkpoint=ck)
    restore_bar()
    assert int(np.load(at2)["iteration"]) == 2
    again, hist2 = T.tune("pid", short_problem, steps=4, lr=0.05, progress=False, checkpoint=at2,
                          resume=True)
    assert hist2 == hist and len(hist) == 4
    for k in whole:
        np.testing.assert_array_equal(np.asarray(again[k]), np.asarray(whole[k]))

    with pytest.raises(ValueError, match="at2.ckpt.npz: checkpoint belongs to a different tuning"):
        T.tune("pid", short_problem, steps=4, lr=0.1, progress=False, checkpoint=at2, resume=True)
    at2.write_bytes(b"not a checkpoint")
    with pytest.raises(io.DataError, match="at2.ckpt.npz: the checkpoint is unreadable"):
        T.tune("pid", short_problem, steps=4, lr=0.05, progress=False, checkpoint=at2, resume=True)


# --- full-state feedback (θ1, θ2, link and rates per drive), LQI-initialised -----------------
def test_full_state_lqi_stable_and_tracks_step(short_problem):
    from identification import evaluation as E
    from identification import tune as T
    from robotau_jax.controllers import FullStateFeedback
    from robotau_jax.design import drive_linearization, lqr_drive_gains

    prob = short_problem
    g, cl = lqr_drive_gains(prob.model, prob.p, prob.y0, prob.u_hold, T.FSF_WEIGHTS)
    assert g["k"].shape == (3, 6) and g["ki"].shape == (3,)
    for poles in cl:                       # LQI closed loop on each drive's linearization
        assert np.max(poles.real) < -0.1
    # the linearization in link units: at rest the three positions move together (DC gain)
    a, b = drive_linearization(prob.model, prob.p, prob.y0, prob.u_hold)[2]
    assert a.shape == (6, 6) and b.shape == (6, 1)
    # at the operating point with zero error: hold voltage, no integral action
    ctrl = FullStateFeedback(prob.p, T.StepReference(prob.q0, prob.q0, 0.0), g["k"], g["ki"],
                             y_op=prob.y0, q_op=prob.q0, u_ff=prob.u_hold)
    u, dw = ctrl(0.0, prob.y0, ctrl.init_state())
    np.testing.assert_allclose(np.asarray(u), np.asarray(prob.u_hold), atol=1e-9)
    np.testing.assert_allclose(np.asarray(dw), 0.0, atol=1e-9)
    # closed loop on the nonlinear plant: the 1 mm step within 0.5 s, little overshoot
    m = E.evaluate("fsf", g, prob)["vertical"]
    assert m["overshoot_pct"] < 5.0
    assert m["steady_state_error"] < 2e-5
    assert m["peak_voltage"] <= float(prob.p.Umaxv) + 1e-9
    # close to, and never below, what any controller within the voltage limit can do
    lb = E.ise_lower_bound(prob, dt=2e-3, horizon=0.3)
    assert 0 < lb["lower_bound_ise"] < m["ise"] < 1.3 * lb["lower_bound_ise"]


def test_full_state_gradient_matches_finite_difference(short_problem):
    from identification import tune as T

    prob = short_problem
    g0 = T.fsf_initial_gains(prob)

    def f(logk):                                 # log-scale of the carriage-position gain
        g = dict(g0)
        g["k"] = g0["k"].at[2, 2].multiply(jnp.exp(logk))
        return T.step_loss(T.run_step("fsf", g, prob), prob, prob.p)

    grad = eqx.filter_jit(jax.grad(f))(0.0)
    fj = eqx.filter_jit(f)
    h = 1e-4
    fd = (fj(h) - fj(-h)) / (2 * h)
    assert abs(float(grad)) > 1e-6
    assert float(grad) == pytest.approx(float(fd), rel=2e-3)
