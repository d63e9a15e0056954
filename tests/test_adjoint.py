"""The hand-written reverse mode (robotau_jax.adjoint) and the stability cap (robotau_jax.stability)."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robotau_jax as R
from identification import sweep as S
from robotau_jax.adjoint import DiscreteAdjoint
from robotau_jax.equilibrium import static_equilibrium
from robotau_jax.models import Lagrange, initial_state
from robotau_jax.layout import LINK
from robotau_jax.params import PARAM_NAMES
from robotau_jax.inputs import SampledInput
from robotau_jax.simulate import simulate
from robotau_jax.stability import max_stable_step, stability_coefficients, stable_radius

MODEL = Lagrange()
P = jax.tree.map(jnp.asarray, R.preset())


def _tracking_loss(adjoint=None, dtmax=None):
    """The bench's tracking error, a function of the parameters and the sample times (an
    argument, so that one compiled gradient serves every run of the same number of samples)."""

    def loss(p, ts):
        ctrl = S.tracking_controller(p, period=16.0)
        y0 = static_equilibrium(MODEL, p, S.TRACK_Q0)[0]
        tr = simulate(MODEL, p, y0, ts, controller=ctrl, adjoint=adjoint, dtmax=dtmax, max_steps=20_000)
        qref = jax.vmap(lambda t: ctrl.ref(t)[0])(ts)
        return jnp.mean((tr.ys[:, jnp.array(LINK)] - qref) ** 2)

    return loss


N_TRACK = 601                                               # samples of every tracking run
OURS = jax.jit(jax.value_and_grad(_tracking_loss()))


def _rel_diff(a, b):
    """Largest relative difference over the Params leaves where b is not zero; b == 0 ⇒ a == 0."""
    worst = 0.0
    for n in PARAM_NAMES:
        x, y = float(getattr(a, n)), float(getattr(b, n))
        if y == 0.0:
            assert x == 0.0, n
        else:
            worst = max(worst, abs(x - y) / abs(y))
    return worst


def test_closed_loop_gradient_equals_diffrax_reverse_mode_for_every_parameter():
    # adaptive steps, PID in the loop, samples denser than steps in places (dense output)
    ts = jnp.linspace(0.0, 0.5, N_TRACK)
    ours = OURS(P, ts)[1]
    ref = jax.jit(jax.grad(_tracking_loss(adjoint=diffrax.RecursiveCheckpointAdjoint())))(P, ts)
    assert _rel_diff(ours, ref) < 1e-7
    assert sum(abs(float(getattr(ref, n))) > 0 for n in PARAM_NAMES) >= 50


def test_open_loop_zero_order_hold_gradient_equals_diffrax():
    # voltage jumps at every sample: the steps end on them and the stages must see the right side
    ts = jnp.linspace(0.0, 0.2, 41)
    us = jnp.stack([10 * jnp.sin(40 * ts), 20 * jnp.cos(30 * ts), 30 + 5 * jnp.sin(20 * ts)], axis=1)
    inp = SampledInput(ts, us, hold="zoh")
    y0 = initial_state(MODEL, P)

    def loss(p, adjoint):
        tr = simulate(MODEL, p, y0, ts, input=inp, adjoint=adjoint)
        return jnp.sum(tr.ys[:, jnp.array(LINK)] ** 2) + jnp.sum(tr.ys[-1] ** 2)

    ours = jax.jit(jax.grad(lambda p: loss(p, None)))(P)
    ref = jax.jit(jax.grad(lambda p: loss(p, diffrax.RecursiveCheckpointAdjoint())))(P)
    assert _rel_diff(ours, ref) < 1e-7


def test_gradient_with_respect_to_the_initial_state_and_under_vmap():
    ts = jnp.linspace(0.0, 0.3, 31)
    inp = R.ConstantInput(jnp.array([3.0, -5.0, 40.0]))

    def loss(y0, p, adjoint):
        tr = simulate(MODEL, p, y0, ts, input=inp, adjoint=adjoint)
        return jnp.sum(tr.ys[:, jnp.array(LINK)] ** 2)

    y0 = initial_state(MODEL, P, link_velocity=(0.1, 0.02, -0.01))
    # one compiled gradient in both the state and the parameters serves the vmap check too
    grad_ours = jax.jit(jax.grad(lambda y0, p: loss(y0, p, None), argnums=(0, 1)))
    g_ours = grad_ours(y0, P)[0]
    g_ref = jax.jit(jax.grad(loss))(y0, P, diffrax.RecursiveCheckpointAdjoint())
    np.testing.assert_allclose(g_ours, g_ref, rtol=1e-8, atol=1e-12 * float(jnp.max(jnp.abs(g_ref))))

    scales = jnp.array([0.7, 1.0, 1.6])
    batch = jax.vmap(lambda s: P.replace(KT2h=P.KT2h * s, c3v=P.c3v * s))(scales)
    grad_p = jax.grad(lambda p: loss(y0, p, None))
    batched = jax.jit(jax.vmap(grad_p))(batch)
    for k, s in enumerate(scales):
        one = grad_ours(y0, P.replace(KT2h=P.KT2h * s, c3v=P.c3v * s))[1]
        for n in ("KT2h", "c3v", "Jp4h", "m2"):
            np.testing.assert_allclose(getattr(batched, n)[k], getattr(one, n), rtol=1e-9)


def test_long_run_gradient_matches_finite_differences_only_with_the_stability_cap():
    # 6 s of the bench's tracking task: without the cap the controller steps outside the
    # stability region of the belt modes and the derivative of the solve explodes
    ts = jnp.linspace(0.0, 6.0, N_TRACK)
    g = OURS(P, ts)[1]
    g_uncapped = jax.jit(jax.grad(_tracking_loss(dtmax=jnp.inf)))(P, ts)
    for name in ("c3h", "Jp4h", "m2"):
        v = float(getattr(P, name))
        d = 1e-4 * v
        fd = float(OURS(P.replace(**{name: v + d}), ts)[0] - OURS(P.replace(**{name: v - d}), ts)[0]) / (2 * d)
        assert abs(float(getattr(g, name)) - fd) <= 1e-3 * abs(fd), (name, float(getattr(g, name)), fd)
        assert abs(float(getattr(g_uncapped, name))) > 1e3 * abs(fd), name


def test_tsit5_stability_interval_and_the_step_cap_of_a_linear_system():
    gam = stability_coefficients(diffrax.Tsit5())
    np.testing.assert_allclose(gam[:6], [1, 1, 1 / 2, 1 / 6, 1 / 24, 1 / 120], rtol=1e-12)   # order 5
    r = float(stable_radius(gam, jnp.array([-1.0 + 0j]))[0])
    assert 3.45 < r < 3.55                                      # Tsit5's real stability interval ≈ 3.5
    lam = jnp.array([-2000.0, -30.0, 5.0])                      # the growing mode does not cap the step
    h = float(max_stable_step(lambda t, y, a: a * y, 0.0, jnp.ones(3), lam, diffrax.Tsit5()))
    assert 0.95 * r / 2000.0 / 2 ** (1 / 8) < h <= 0.95 * r / 2000.0
    assert np.log2(h) * 8 == pytest.approx(round(np.log2(h) * 8), abs=1e-9)   # on the 2^(1/8) grid
    assert float(max_stable_step(lambda t, y, a: a * y, 0.0, jnp.ones(3), lam, diffrax.Kvaerno5())) == np.inf


def test_discrete_adjoint_refuses_other_solvers():
    with pytest.raises(ValueError, match="Tsit5"):
        simulate(MODEL, P, initial_state(MODEL, P), jnp.linspace(0, 0.01, 3),
                 input=R.ConstantInput(jnp.zeros(3)), solver=diffrax.Dopri5(), adjoint=DiscreteAdjoint())
