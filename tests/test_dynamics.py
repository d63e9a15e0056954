"""Dynamics: thesis tables, energy conservation, autodiff consistency, gradients, vmap."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robotau_jax as R
from robotau_jax.linearize import joint_block, linearize, poles
from robotau_jax.models import Lagrange, Thesis, initial_state, thesis_reduced_vertical
from robotau_jax.models.lagrange import autodiff_rhs
from robotau_jax.params import PARAM_NAMES
from robotau_jax.inputs import SampledInput, step_input
from robotau_jax.simulate import SimulationError, run_checked, simulate


def _close_sets(got, want, rel):
    """Every wanted pole has a computed one within ``rel`` (relative to its modulus)."""
    got = list(got)
    for w in want:
        k = int(np.argmin([abs(g - w) for g in got]))
        assert abs(got[k] - w) <= rel * max(abs(w), 1e-9) or abs(w) < 1e-9 and abs(got[k]) < 1e-6, (w, got[k])
        got.pop(k)


def test_tabela7_open_loop_poles_of_the_vertical_link():
    p = R.preset("thesis_appendix_g")
    m = Thesis()
    A, B = linearize(m, p, initial_state(m, p))
    a, _ = joint_block(A, B, "vertical")
    tabela7 = [0.0, -20.60 + 21.20j, -20.60 - 21.20j, -168.0, -39.50 + 919.0j, -39.50 - 919.0j]
    _close_sets(poles(a), tabela7, rel=0.01)


def test_tabela8_reduced_model_poles():
    A, _ = thesis_reduced_vertical(R.preset("thesis_appendix_g"))
    _close_sets(poles(A), [41.80, -270.0, -19600.0], rel=0.01)


def test_lagrange_equations_equal_autodiff_of_T_V_F():
    p = R.preset()
    m = Lagrange()
    key = jax.random.PRNGKey(3)
    for k in range(3):
        y = initial_state(m, p, (1.0 + 0.3 * k, 0.4, 0.6)) + 0.05 * jax.random.normal(
            jax.random.fold_in(key, k), (18,))
        u = jnp.array([3.0, -2.0, 5.0])
        np.testing.assert_allclose(m(p, y, u), autodiff_rhs(p, y, u), rtol=1e-10, atol=1e-8)


def test_lagrange_mass_matrix_is_hessian_of_kinetic_energy():
    p = R.preset()
    m = Lagrange()
    y = initial_state(m, p, (0.7, 0.6, 0.3))
    q = y[:9]
    hess = jax.hessian(lambda qd: m.kinetic(p, jnp.concatenate([q, qd])))(jnp.zeros(9))
    np.testing.assert_allclose(m.mass_matrix(p, q), hess, rtol=1e-12, atol=1e-14)


def test_energy_is_conserved_without_damping_and_motor_constant():
    zeros = {n: 0.0 for n in PARAM_NAMES if n.startswith(("cm", "c1", "c2", "c3"))}
    # Kt must stay > 0 for validation; a vanishing Kt removes the motor (torque and back-EMF)
    p = R.preset(**zeros, Ktb=1e-12, Kth=1e-12, Ktv=1e-12)
    m = Lagrange()
    # all joints moving, belts stretched, so energy sloshes between T, V_belt and gravity
    y0 = initial_state(m, p, (0.5, 0.4, 0.5), link_velocity=(0.8, 0.3, -0.2))
    y0 = y0.at[1].add(0.01).at[4].add(0.02).at[7].add(-0.02)
    ts = jnp.linspace(0.0, 1.0, 101)
    tr = simulate(m, p, y0, ts, input=step_input("v", 0.0), rtol=1e-11, atol=1e-12, max_steps=200_000)
    e = jax.vmap(lambda y: m.energy(p, y))(tr.ys)
    assert bool(tr.ok)
    # the arm really moves in all three joints
    assert float(jnp.ptp(tr.ys[:, 2])) > 0.5 and float(jnp.ptp(tr.ys[:, 5])) > 0.1
    assert float(jnp.ptp(tr.ys[:, 8])) > 0.05
    drift = float(jnp.max(jnp.abs(e - e[0])) / jnp.abs(e[0]))
    assert drift < 1e-7, drift
    # ... and with damping restored it is dissipated
    tr2 = simulate(m, R.preset(Ktb=1e-12, Kth=1e-12, Ktv=1e-12), y0, ts, input=step_input("v", 0.0))
    e2 = jax.vmap(lambda y: m.energy(R.preset(), y))(tr2.ys)
    assert float(e2[-1]) < float(e2[0]) - 1e-3


def test_inductance_option_matches_quasi_static_model_when_La_is_small():
    p = R.preset(Lab=1e-6, Lah=1e-6, Lav=1e-6)
    ts = jnp.linspace(0.0, 0.2, 21)
    u = step_input("h", 5.0)
    m0, m1 = Lagrange(), Lagrange(inductance=True)
    a = simulate(m0, p, initial_state(m0, p), ts, input=u)
    b = simulate(m1, p, initial_state(m1, p), ts, input=u, solver=diffrax.Kvaerno5())
    np.testing.assert_allclose(a.ys[:, :18], b.ys[:, :18], rtol=1e-4, atol=1e-6)
    assert b.ys.shape[1] == 21


def test_voltage_limit_and_coulomb_options_change_the_response():
    p = R.preset(Fch=30.0)
    ts = jnp.linspace(0.0, 0.5, 11)
    u = step_input("h", 200.0)
    free = simulate(Lagrange(), p, initial_state(Lagrange(), p), ts, input=u)
    lim = simulate(Lagrange(voltage_limit=True), p, initial_state(Lagrange(), p), ts, input=u)
    fric = simulate(Lagrange(coulomb=True), p, initial_state(Lagrange(), p), ts, input=u)
    r0 = free.ys[-1, 5] - 0.5
    # saturated at Umaxh = 40.5 V: motion scales down by ~40.5/200
    assert 0.15 < float((lim.ys[-1, 5] - 0.5) / r0) < 0.25
    assert float(fric.ys[-1, 5]) < float(free.ys[-1, 5])


def test_step_limit_is_a_clear_error_not_nans():
    p = R.preset()
    m = Lagrange()
    f = jax.jit(lambda p: simulate(m, p, initial_state(m, p), jnp.linspace(0, 1, 11),
                                   input=step_input("b", 5.0), max_steps=50))
    with pytest.raises(SimulationError, match="step limit"):
        run_checked(f, p)
    tr = simulate(m, p, initial_state(m, p), jnp.linspace(0, 1, 11), input=step_input("b", 5.0),
                  max_steps=50, throw=False)
    assert not bool(tr.ok)


def test_vmap_over_parameter_sets_equals_loop():
    m = Lagrange()
    base = R.preset()
    scales = jnp.array([0.5, 1.0, 1.7, 3.0])
    batch = jax.vmap(lambda s: base.replace(KT2v=base.KT2v * s, c3h=base.c3h * s, Jp2b=base.Jp2b * s))(scales)
    ts = jnp.linspace(0.0, 0.3, 31)
    inp = SampledInput(ts, jnp.stack([jnp.sin(8 * ts), jnp.cos(5 * ts), 4 + 0 * ts], axis=1))
    y0 = initial_state(m, base)
    run = jax.jit(lambda p: simulate(m, p, y0, ts, input=inp).ys)
    batched = jax.vmap(run)(batch)
    for k, s in enumerate(scales):
        p = base.replace(KT2v=base.KT2v * s, c3h=base.c3h * s, Jp2b=base.Jp2b * s)
        np.testing.assert_allclose(batched[k], run(p), rtol=1e-10, atol=1e-12)


# --- gradient checks: the "pytest gradient checks" of the design card --------------------
# Fixed steps make the discrete solution a smooth function of every parameter, so central
# differences of the same discrete map are an independent check of the autodiff gradient.
# All options on, and Coulomb friction non-zero, so that La, Fc and Umax enter the loss.
_GRAD_MODEL = Lagrange(inductance=True, coulomb=True, voltage_limit=True, v_eps=0.05)
_GRAD_P = R.preset(Fcb=0.3, Fch=5.0, Fcv=4.0)
_TS = jnp.linspace(0.0, 0.12, 25)
# voltages that exceed Umax (30/40.5/51.9 V) part of the time, in both directions
_INP = SampledInput(_TS, jnp.stack([40 * jnp.sin(60 * _TS), 55 * jnp.cos(45 * _TS),
                                    70 * jnp.sin(50 * _TS + 0.3)], axis=1), hold="linear")
_Y0 = initial_state(_GRAD_MODEL, _GRAD_P, (1.0, 0.45, 0.5), link_velocity=(0.2, 0.05, 0.0))


def _loss(p, adjoint=None):
    tr = simulate(_GRAD_MODEL, p, _Y0, _TS, input=_INP, dt0=2e-4, adaptive=False, adjoint=adjoint,
                  max_steps=1000)
    link = tr.ys[:, jnp.array([2, 5, 8])]
    motor = tr.ys[:, jnp.array([0, 3, 6])]
    w = jnp.array([1.0, 10.0, 10.0])
    return jnp.sum((w * (link - _Y0[jnp.array([2, 5, 8])])) ** 2) + 1e-4 * jnp.sum(motor**2)


# parameters that do not enter the dynamics at all: their gradient must be exactly zero
_NOT_IN_DYNAMICS = {"m1", "theta_min", "theta_max", "r_min", "r_max", "z_min", "z_max",
                    "rp1b", "rp1h", "rp1v", "rp2b", "rp2h", "rp2v", "rp3b", "rp4b"}


@pytest.fixture(scope="module")
def gradients():
    p = jax.tree.map(lambda v: jnp.asarray(v, dtype=float), _GRAD_P)
    rev = jax.jit(jax.grad(_loss))(p)
    fwd = jax.jit(jax.jacfwd(lambda q: _loss(q, diffrax.ForwardMode())))(p)

    names = PARAM_NAMES
    vals = jnp.array([float(getattr(p, n)) for n in names])
    h = jnp.where(vals != 0, 1e-5 * jnp.abs(vals), 1e-6)
    # all 2·75 perturbed parameter sets in one vmapped, jitted evaluation
    shifts = jnp.concatenate([jnp.diag(h), -jnp.diag(h)])
    batch = jax.vmap(lambda d: type(p)(**{n: vals[k] + d[k] for k, n in enumerate(names)}))(shifts)
    losses = jax.jit(jax.vmap(_loss))(batch)
    n = len(names)
    fd = {name: float((losses[k] - losses[n + k]) / (2 * h[k])) for k, name in enumerate(names)}
    return p, float(jax.jit(_loss)(p)), rev, fwd, fd


def test_gradients_reverse_forward_and_finite_differences_agree_for_every_parameter(gradients):
    p, L, rev, fwd, fd = gradients
    worst = []
    for n in PARAM_NAMES:
        g_r, g_f, g_d = float(getattr(rev, n)), float(getattr(fwd, n)), fd[n]
        if n in _NOT_IN_DYNAMICS:
            assert g_r == 0.0 and g_f == 0.0, n
            assert abs(g_d * float(getattr(p, n))) < 1e-9 * L, n
            continue
        # reverse and forward mode differentiate the same discrete solution
        assert abs(g_r - g_f) <= 1e-9 * max(abs(g_r), 1e-30) + 1e-13 * L, (n, g_r, g_f)
        # elasticity p·∂L/∂p / L: dimensionless, comparable across parameters
        e_ad = g_r * float(getattr(p, n)) / L
        e_fd = g_d * float(getattr(p, n)) / L
        if abs(e_ad) > 1e-4:
            rel = abs(e_ad - e_fd) / abs(e_ad)
            assert rel <= 1e-5, (n, e_ad, e_fd, rel)
        else:
            # documented bound for tiny sensitivities: FD round-off ~ eps·L/h dominates
            assert abs(e_ad - e_fd) <= 1e-8, (n, e_ad, e_fd)
        worst.append((n, e_ad))
    # the check is not vacuous: most parameters matter
    assert sum(abs(e) > 1e-4 for _, e in worst) >= 30
