"""LSPB (eqs. 26–40) and the Cartesian/joint trajectories of Apêndices E–F."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotau_jax import preset
from robotau_jax.kinematics import fk, jacobian
from robotau_jax.trajectory import (
    THESIS_ARC, THESIS_LINE, arc_trajectory, joint_trajectory, line_trajectory, lspb,
    thesis_arc, thesis_line,
)
from identification.io import CSV_COLUMNS, write_trajectory_csv as write_csv

_fk = jax.jit(jax.vmap(fk))
_jac = jax.jit(jax.vmap(jacobian))


@pytest.fixture(scope="module")
def line():
    tr = thesis_line()
    return tr, tr.sample(np.linspace(0.0, 16.0, 321))


@pytest.fixture(scope="module")
def arc():
    tr = thesis_arc()
    return tr, tr.sample(np.linspace(0.0, 16.0, 321))


def test_lspb_thesis_default_and_boundaries():
    x0, x1, tf = 0.5, -0.135, 16.0
    s = lspb(x0, x1, tf)
    t1, t2, t3 = tf / 4, 3 * tf / 4, tf
    v = 2 * (x1 - x0) / (t3 + t2 - t1)                       # eq. 30
    assert float(s.tb) == t1
    assert float(s.v) == pytest.approx(v, rel=1e-15)
    assert float(s.A) == pytest.approx(v / t1, rel=1e-15)     # eq. 31
    for t, pos in ((0.0, x0), (tf, x1), (-1.0, x0), (tf + 3.0, x1)):
        x, xd, xdd = s(t)
        assert float(x) == pytest.approx(pos, abs=1e-15)
        assert float(xd) == 0.0
    assert float(s.acceleration(-1.0)) == 0.0 and float(s.acceleration(tf + 1)) == 0.0
    assert float(s.acceleration(0.0)) == pytest.approx(v / t1)
    assert float(s.acceleration(tf)) == pytest.approx(-v / t1)
    assert float(s.velocity(8.0)) == pytest.approx(v)
    # eq. 38 as the thesis writes it
    t = 13.0
    assert float(s.position(t)) == pytest.approx(x1 - v / t1 / 2 * (t**2 + t3**2) + v / t1 * t3 * t)


@pytest.mark.parametrize("tb", [4.0, 2.5, 8.0])
def test_lspb_is_c1_at_blend_times(tb):
    s = lspb(-0.2, 0.7, 16.0, tb=tb)
    eps = 1e-7
    for tk in (tb, 16.0 - tb):
        xl, vl, _ = s(tk - eps)
        xr, vr, _ = s(tk + eps)
        assert abs(float(xl - xr)) < 1e-7 and abs(float(vl - vr)) < 1e-7
    # the acceleration does jump, from A to 0 (or to −A when tb = tf/2)
    assert float(s.acceleration(tb - eps)) == pytest.approx(float(s.A))
    assert float(s.acceleration(tb + eps)) == pytest.approx(0.0 if tb < 8 else -float(s.A))


def test_lspb_analytic_derivatives_equal_autodiff():
    s = lspb(jnp.array([0.0, 1.0, -2.0]), jnp.array([1.0, 1.0, 3.0]), 5.0, tb=1.5)
    ts = jnp.linspace(-0.5, 5.5, 61)
    batch = lambda f: jax.jit(jax.vmap(f))(ts)  # noqa: E731
    vel = batch(jax.jacfwd(s.position))
    acc = batch(jax.jacfwd(jax.jacfwd(s.position)))
    np.testing.assert_allclose(vel, batch(s.velocity), atol=1e-14)
    np.testing.assert_allclose(acc, batch(s.acceleration), atol=1e-14)
    assert np.all(np.asarray(batch(s.position))[:, 1] == 1.0)  # Δ = 0: at rest


def test_lspb_given_speed_and_constraint_26():
    s = lspb(0.0, 1.0, 15.0, v=0.1)
    assert float(s.tb) == pytest.approx(5.0)
    assert float(s.v) == pytest.approx(0.1)
    assert float(lspb(1.0, 0.0, 15.0, v=0.1).v) == pytest.approx(-0.1)
    assert float(lspb(0.0, 1.0, 20.0, v=0.1).tb) == pytest.approx(10.0)  # tf = 2Δ/v: triangle
    with pytest.raises(ValueError, match=r"constraint \(26\).*\(10, 20\] s, got tf = 25 s"):
        lspb(0.0, 1.0, 25.0, v=0.1)
    with pytest.raises(ValueError, match=r"\(10, 20\] s, got tf = 10 s"):
        lspb(0.0, 1.0, 10.0, v=0.1)
    with pytest.raises(ValueError, match="cruise speed"):
        lspb(0.0, 1.0, 10.0, v=0.0)
    with pytest.raises(ValueError, match="not both"):
        lspb(0.0, 1.0, 10.0, v=0.1, tb=2.0)


@pytest.mark.parametrize("tf", [0.0, -1.0, math.nan, math.inf])
def test_bad_durations(tf):
    with pytest.raises(ValueError, match="duration"):
        lspb(0.0, 1.0, tf)
    with pytest.raises(ValueError, match="duration"):
        line_trajectory(*THESIS_LINE, tf)


def test_bad_blend():
    with pytest.raises(ValueError, match="tb <= tf/2"):
        lspb(0.0, 1.0, 10.0, tb=6.0)
    with pytest.raises(ValueError, match="0 < tb"):
        lspb(0.0, 1.0, 10.0, tb=0.0)


def _appendix_e_matlab(t):
    """Apêndice E's MATLAB, in mm: x by eqs. 32/35/38 with tb = tf/4, then y = a·x + b."""
    xi, xf, tf = 500.0, -135.0, 16.0
    t1, t2, t3 = tf / 4, 3 * tf / 4, tf
    v = 2 * (xf - xi) / (t3 + t2 - t1)
    x = np.where(t <= t1, xi + v / (2 * t1) * t**2,
                 np.where(t <= t2, v * t + (xf + xi - v * t3) / 2,
                          xf - v / (2 * t1) * (t**2 + t3**2) + v / t1 * t3 * t))
    a = -365 / 635
    return x, a * x + 135 * a + 500


def test_appendix_e_line(line):
    tr, s = line
    t = np.asarray(s.t)
    x_mm, y_mm = _appendix_e_matlab(t)
    np.testing.assert_allclose(np.asarray(s.p[:, 0]) * 1000, x_mm, atol=1e-9)
    np.testing.assert_allclose(np.asarray(s.p[:, 1]) * 1000, y_mm, atol=1e-9)
    assert np.all(np.asarray(s.p[:, 2]) == 0.175)
    mid = jax.jit(lambda traj, t: traj.cartesian(t))(tr, 8.0).p
    assert float(mid[0]) * 1000 == pytest.approx(182.5, abs=1e-9)
    assert float(mid[1]) * 1000 == pytest.approx(317.5, abs=1e-9)
    # from (θ, r) = (0, 0.5 m) to (π/2, 0.5 m), closest to the base axis halfway
    q = np.asarray(s.q)
    np.testing.assert_allclose(q[[0, -1]], [[0, 0.5, 0.175], [math.pi / 2, 0.5, 0.175]], atol=1e-12)
    assert int(np.argmin(q[:, 1])) == len(t) // 2
    assert s.reachable() and s.within_limits(preset())


def test_arc_stays_on_circle(arc):
    tr, s = arc
    R = math.hypot(0.400, 0.135)
    p = np.asarray(s.p)
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 1]), R, rtol=1e-13)
    # Apêndice F: x by LSPB from 400 to −135 mm
    x_lspb = jax.jit(jax.vmap(lspb(0.4, -0.135, 16.0).position))(s.t)
    np.testing.assert_allclose(p[:, 0], np.asarray(x_lspb), atol=1e-15)
    # a circle about the base axis is r = √(R² − D²) = 0.4 m, and θ sweeps 0 → 90°
    np.testing.assert_allclose(np.asarray(s.q[:, 1]), 0.4, rtol=1e-12)
    assert np.max(np.abs(np.asarray(s.qd[:, 1]))) < 1e-12
    np.testing.assert_allclose(np.asarray(s.q)[[0, -1], 0], [0.0, math.pi / 2], atol=1e-12)
    assert s.within_limits(preset())


@pytest.mark.parametrize("direction, sweep", [("short", -math.pi / 2), ("ccw", 1.5 * math.pi)])
def test_angle_arc_general_centre(direction, sweep):
    c = np.array([0.3, 0.35])
    R = 0.1
    p0 = (c[0] + R, c[1], 0.2)
    p1 = (c[0], c[1] - R, 0.5)                  # a quarter turn clockwise, rising 0.3 m
    tr = arc_trajectory(p0, p1, 6.0, centre=c, direction=direction)
    assert float(tr.path.dphi) == pytest.approx(sweep)
    ts = jnp.linspace(0, 6, 41)
    ps = np.asarray(jax.jit(jax.vmap(tr.path))(ts))
    np.testing.assert_allclose(np.hypot(ps[:, 0] - c[0], ps[:, 1] - c[1]), R, rtol=1e-13)
    np.testing.assert_allclose(ps[[0, -1]], [p0, p1], atol=1e-14)


def test_arc_errors():
    with pytest.raises(ValueError, match="radii"):
        arc_trajectory((0.4, 0.135, 0.2), (-0.135, 0.5, 0.2), 10.0)
    with pytest.raises(ValueError, match="same side"):
        arc_trajectory((0.4, 0.135, 0.2), (0.4, -0.135, 0.2), 10.0, parametrization="x")
    with pytest.raises(ValueError, match="leaves the reachable set"):
        # ccw about (0.25, 0) with radius 0.2 the arc passes 0.05 m from the base axis
        arc_trajectory((0.25, 0.2, 0.2), (0.25, -0.2, 0.2), 10.0, centre=(0.25, 0.0),
                       direction="ccw")
    arc_trajectory((0.25, 0.2, 0.2), (0.25, -0.2, 0.2), 10.0, centre=(0.25, 0.0), direction="cw")
    with pytest.raises(ValueError, match="parametrization"):
        arc_trajectory(*THESIS_ARC, 16.0, parametrization="y")


def test_line_errors():
    with pytest.raises(ValueError, match="start point .* unreachable"):
        line_trajectory((0.1, 0.0, 0.2), (0.5, 0.5, 0.2), 10.0)
    with pytest.raises(ValueError, match="inside the unreachable cylinder"):
        line_trajectory((0.5, 0.0, 0.2), (-0.5, 0.05, 0.2), 10.0)
    with pytest.raises(ValueError, match="jump by 2"):
        line_trajectory((-0.5, 0.2, 0.2), (-0.5, -0.2, 0.2), 10.0, theta_ref=0.0)
    line_trajectory((-0.5, 0.2, 0.2), (-0.5, -0.2, 0.2), 10.0)  # θ ∈ (−π/2, 3π/2]: continuous
    with pytest.raises(ValueError, match="three finite numbers"):
        line_trajectory((0.5, 0.2), (0.5, 0.3, 0.2), 10.0)


@pytest.mark.parametrize("which", ["line", "arc"])
def test_joint_velocities_match_finite_differences(which, line, arc):
    tr, s = line if which == "line" else arc
    h = 1e-5
    # same sample count as the fixture, so the jitted sampler is reused
    plus, minus = tr.sample(s.t + h), tr.sample(s.t - h)
    t = np.asarray(s.t)
    inner = (t > 0) & (t < 16)
    # q̈ jumps where the LSPB blends begin and end: a central difference straddling a jump
    # errs by O(h·jump) in q̇ and O(1) in q̈
    smooth = inner & np.all(np.abs(t[:, None] - np.array([4.0, 12.0])) > 2 * h, axis=1)
    fd_v = (np.asarray(plus.q) - np.asarray(minus.q)) / (2 * h)
    np.testing.assert_allclose(fd_v[smooth], np.asarray(s.qd)[smooth], atol=1e-8)
    np.testing.assert_allclose(fd_v[inner], np.asarray(s.qd)[inner], atol=1e-6)
    fd_a = (np.asarray(plus.qd) - np.asarray(minus.qd)) / (2 * h)
    np.testing.assert_allclose(fd_a[smooth], np.asarray(s.qdd)[smooth], atol=1e-8)
    assert np.max(np.abs(np.asarray(s.qd))) > 0.1  # the check is not vacuous
    # and the chain rule through the Jacobian: ṗ = J(q)·q̇
    J = np.asarray(_jac(s.q))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", J, np.asarray(s.qd)), np.asarray(s.pd),
                               atol=1e-14)
    np.testing.assert_allclose(np.asarray(_fk(s.q)), np.asarray(s.p), atol=1e-14)


def test_callable_reference_jits_and_vmaps(line):
    tr, s = line
    # the trajectory is a pytree: it goes into jit as an argument (as into an ODE's args)
    call = jax.jit(lambda traj, t: traj(t))
    ref = call(tr, jnp.asarray(8.0))
    k = int(np.argmin(np.abs(np.asarray(s.t) - 8.0)))
    np.testing.assert_allclose(np.asarray(ref.q), np.asarray(s.q[k]), atol=1e-14)
    np.testing.assert_allclose(np.asarray(ref.qd), np.asarray(s.qd[k]), atol=1e-14)
    np.testing.assert_allclose(np.asarray(ref.qdd), np.asarray(s.qdd[k]), atol=1e-14)
    # at rest before the start and after the end
    for t_out in (-1.0, 20.0):
        r = call(tr, jnp.asarray(t_out))
        assert np.all(np.asarray(r.qd) == 0) and np.all(np.asarray(r.qdd) == 0)


def test_joint_trajectory():
    q0, q1 = np.array([0.2, 0.3, 0.2]), np.array([2.5, 0.6, 0.8])
    tr = joint_trajectory(q0, q1, 8.0)
    s = tr.sample(np.linspace(0, 8, 81))
    np.testing.assert_allclose(np.asarray(s.q)[[0, -1]], [q0, q1], atol=1e-15)
    np.testing.assert_allclose(np.asarray(s.qd[40]), (q1 - q0) / 6.0, rtol=1e-13)  # v = Δ/(tf − tb)
    np.testing.assert_allclose(np.asarray(s.p), np.asarray(_fk(s.q)), atol=1e-15)
    J = np.asarray(_jac(s.q))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", J, np.asarray(s.qd)), np.asarray(s.pd),
                               atol=1e-14)


def test_write_csv(tmp_path, line):
    _, s = line
    out = tmp_path / "line.csv"
    write_csv(s, out)
    header = out.read_text().splitlines()[0].split(",")
    assert tuple(header) == CSV_COLUMNS
    assert header[:7] == ["t", "x", "y", "z", "theta", "r", "z_joint"]
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert data.shape == (321, 19)
    np.testing.assert_allclose(data[:, 4], np.asarray(s.q[:, 0]), rtol=1e-11)
    np.testing.assert_allclose(data[:, header.index("ddr")], np.asarray(s.qdd[:, 1]), atol=1e-13)
