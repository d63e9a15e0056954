"""Forward/inverse kinematics, Jacobian, limits and the workspace grid (thesis §3.1–3.2)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotau_jax import preset
from robotau_jax.kinematics import (
    fk, fk_transform, ik, jacobian, joint_rates, reachable, within_limits, workspace_grid,
    wrap_angle,
)

D_B = 0.1355  # Apêndice B uses D = 135.5 mm


@pytest.mark.parametrize("px, py, deg", [
    (0.5, 0.5, 33.95), (-0.5, 0.5, 123.95), (0.5, -0.5, -56.05), (-0.5, -0.5, -146.05),
])
def test_appendix_b_points(px, py, deg):
    q = ik(jnp.array([px, py, 0.3]), D_B)
    assert math.degrees(float(q[0])) == pytest.approx(deg, abs=0.01)
    # r = √(ρ² − D²) with ρ = 0.5·√2
    assert float(q[1]) == pytest.approx(math.sqrt(0.5 - D_B**2), rel=1e-12)
    assert float(q[2]) == 0.3


def test_appendix_b_last_two_outside_joint_range():
    p = preset()
    inside = [bool(within_limits(ik(jnp.array([x, y, 0.3]), D_B), p))
              for x, y in ((0.5, 0.5), (-0.5, 0.5), (0.5, -0.5), (-0.5, -0.5))]
    assert inside == [True, True, False, False]


def test_transform_is_eq_8():
    th, r, z, D = 0.7, 0.4, 0.3, 0.135
    T = np.asarray(fk_transform(jnp.array([th, r, z]), D))
    c, s = math.cos(th), math.sin(th)
    expected = np.array([[-s, 0, c, r * c - D * s], [c, 0, s, D * c + r * s], [0, 1, 0, z],
                         [0, 0, 0, 1]])
    np.testing.assert_allclose(T, expected, atol=1e-15)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-14)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def _random_points(n, seed=0, D=0.135):
    rng = np.random.default_rng(seed)
    rho = rng.uniform(D * 1.01, 1.0, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    z = rng.uniform(-0.5, 1.0, n)
    return jnp.asarray(np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1))


@pytest.mark.parametrize("branch", [1, -1])
def test_fk_ik_round_trip(branch):
    D = 0.135
    pts = _random_points(500, seed=branch + 5)
    q = jax.jit(jax.vmap(lambda p: ik(p, D, branch)))(pts)
    assert np.all(np.sign(np.asarray(q[:, 1])) == branch)
    assert np.all(np.abs(np.asarray(q[:, 0])) <= math.pi)
    back = jax.jit(jax.vmap(lambda qq: fk(qq, D)))(q)
    np.testing.assert_allclose(np.asarray(back), np.asarray(pts), atol=1e-12)


def test_ik_fk_round_trip_in_joint_space_with_theta_ref():
    rng = np.random.default_rng(3)
    q = jnp.asarray(np.stack([rng.uniform(0, math.pi, 200), rng.uniform(0.27, 0.71, 200),
                              rng.uniform(0.175, 0.86, 200)], axis=1))
    back = jax.jit(jax.vmap(lambda qq: ik(fk(qq), theta_ref=math.pi / 2)))(q)
    np.testing.assert_allclose(np.asarray(back), np.asarray(q), atol=1e-12)


def test_theta_pi_stays_in_range_with_centred_window():
    p = preset()
    q = jnp.array([math.pi, 0.5, 0.5])
    principal = ik(fk(q))
    centred = ik(fk(q), theta_ref=math.pi / 2)
    assert abs(abs(float(principal[0])) - math.pi) < 1e-12
    assert float(centred[0]) == pytest.approx(math.pi, abs=1e-12)
    assert bool(within_limits(centred, p))


def test_wrap_angle_window():
    th = jnp.linspace(-10, 10, 101)
    for ref in (0.0, math.pi / 2):
        w = np.asarray(wrap_angle(th, ref))
        assert np.all(w > ref - math.pi - 1e-12) and np.all(w <= ref + math.pi + 1e-12)
        np.testing.assert_allclose(np.cos(w), np.cos(np.asarray(th)), atol=1e-12)


def test_jacobian_matches_finite_differences_and_closed_form():
    D, h = 0.135, 1e-6
    fk_j, jac_j = jax.jit(fk), jax.jit(jacobian)
    rng = np.random.default_rng(1)
    for q in rng.uniform([-3, -0.8, -1], [3, 0.8, 1], size=(5, 3)):
        J = np.asarray(jac_j(jnp.asarray(q), D))
        fd = np.stack([(np.asarray(fk_j(q + h * e, D)) - np.asarray(fk_j(q - h * e, D))) / (2 * h)
                       for e in np.eye(3)], axis=1)
        np.testing.assert_allclose(J, fd, atol=1e-8)
        th, r = q[0], q[1]
        closed = [[-r * math.sin(th) - D * math.cos(th), math.cos(th), 0],
                  [r * math.cos(th) - D * math.sin(th), math.sin(th), 0], [0, 0, 1]]
        np.testing.assert_allclose(J, closed, atol=1e-14)
        assert np.linalg.det(J) == pytest.approx(-r, abs=1e-12)


def test_vmap_equals_loop():
    pts = _random_points(8, seed=9)
    for f, xs in ((ik, pts), (fk, pts), (jacobian, pts)):
        batched = np.asarray(jax.jit(jax.vmap(f))(xs))
        looped = np.stack([np.asarray(jax.jit(f)(x)) for x in xs])
        assert batched.shape == (8,) + looped.shape[1:]
        np.testing.assert_allclose(batched, looped, rtol=1e-14, atol=1e-15)


def test_unreachable_points_are_nan():
    D = 0.135
    for p in ([0.1, 0.05, 0.3], [0.0, 0.0, 0.3], [0.0, 0.1349, 0.0]):
        assert not bool(reachable(jnp.array(p), D))
        assert np.all(np.isnan(np.asarray(ik(jnp.array(p), D))))
        assert not bool(within_limits(ik(jnp.array(p), D), preset()))
    # on the boundary ρ = D the arm is folded to r = 0 and θ = φ − π/2
    q = ik(jnp.array([0.0, D, 0.2]), D)
    np.testing.assert_allclose(np.asarray(q), [0.0, 0.0, 0.2], atol=1e-7)
    # with no offset the base axis itself is reachable
    assert np.all(np.isfinite(np.asarray(ik(jnp.array([0.0, 0.0, 0.1]), 0.0))))


def test_bad_branch():
    with pytest.raises(ValueError, match="branch"):
        ik(jnp.array([0.5, 0.5, 0.1]), branch=0)


def test_within_limits_edges():
    p = preset()
    assert bool(within_limits(jnp.array([0.0, 0.27, 0.175]), p))
    assert bool(within_limits(jnp.array([math.pi, 0.71, 0.86]), p))
    assert not bool(within_limits(jnp.array([-1e-6, 0.5, 0.5]), p))
    assert not bool(within_limits(jnp.array([1.0, 0.2699, 0.5]), p))
    assert not bool(within_limits(jnp.array([1.0, 0.5, 0.861]), p))


def test_workspace_grid_is_appendix_c():
    ws = workspace_grid()
    assert ws.p.shape == ws.q.shape
    assert ws.q.shape == (23 * 23 * 35, 3)
    q = np.asarray(ws.q)
    assert q[:, 0].max() == pytest.approx(math.pi) and q[:, 2].max() == pytest.approx(0.855)
    assert np.all(np.asarray(jax.vmap(within_limits, in_axes=(0, None))(ws.q, preset())))
    # the horizontal distance of every point from the base axis is √(r² + D²)
    rho = np.hypot(np.asarray(ws.p[:, 0]), np.asarray(ws.p[:, 1]))
    np.testing.assert_allclose(rho, np.hypot(q[:, 1], 0.135), rtol=1e-12)


def test_workspace_plot(tmp_path):
    from identification.plots import plot_workspace

    out = tmp_path / "ws.png"
    plot_workspace(workspace_grid(theta_step=math.pi / 4, r_step=0.1, z_step=0.2), out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("branch", [1, -1])
def test_joint_rates_equal_autodiff_through_ik(branch):
    D = 0.135
    a0, a1 = jnp.array([0.4, 0.2, 0.3]), jnp.array([-0.05, 0.08, 0.02])
    a2 = jnp.array([0.01, -0.03, 0.04])

    def path(t):
        return a0 + a1 * t + a2 * t**2

    def q_of_t(t):
        return ik(path(t), D, branch)

    @jax.jit
    def both(t):
        q = q_of_t(t)
        qd_ad = jax.jacfwd(q_of_t)(t)
        qdd_ad = jax.jacfwd(jax.jacfwd(q_of_t))(t)
        qd, qdd = joint_rates(q, jax.jacfwd(path)(t), jax.jacfwd(jax.jacfwd(path))(t), D)
        return qd, qdd, qd_ad, qdd_ad

    for t in (0.0, 0.7, 2.0):
        qd, qdd, qd_ad, qdd_ad = both(jnp.asarray(t))
        np.testing.assert_allclose(qd, qd_ad, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(qdd, qdd_ad, rtol=1e-12, atol=1e-14)
        assert float(jnp.abs(qdd).max()) > 1e-3
