"""Starts that put a drive's belt mode at the residual spectrum's peak."""

from pathlib import Path

import numpy as np

from identification.mode_placement import TOL_LOG, ModePlacer, residual_peak_hz

ROOT = Path(__file__).resolve().parents[1]
REC = ROOT / "data" / "robotau_synthetic_01.csv"


def test_the_residual_peak_is_the_missed_oscillation_above_the_band_limit():
    rng = np.random.default_rng(0)
    fs, n = 1000.0, 500
    t = np.arange(n) / fs
    r = rng.normal(size=(n, 3))
    r[:, 0] += 40 * np.sin(2 * np.pi * 173.3 * t + 0.4)        # the mode the model misses
    r[:, 1] += 3 * np.sin(2 * np.pi * 173.3 * t + 1.1)
    r[:, 2] += 200 * np.sin(2 * np.pi * 4.0 * t)               # slower than ten cycles in the window
    f = residual_peak_hz(r, fs, 10 / (n / fs))
    assert abs(f - 173.3) < 0.5, f
    assert abs(residual_peak_hz(r, fs, 0.0) - 4.0) < 1.0        # without the limit: the slow one
    assert residual_peak_hz(r[:4], fs, 20.0) is None
    assert residual_peak_hz(r, fs, 600.0) is None               # nothing below Nyquist above it


def test_a_drive_mode_is_moved_to_the_target_by_its_own_groups_only():
    from identification.identify import Problem
    from identification.parametrization import BASE_GROUPS_UNKNOWN
    from identification.recording import load_recording
    from identification.window_starts import drive_of, head
    from robotau_jax.params import preset

    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    prob = Problem(head(load_recording(REC), 0.5), preset("thesis_tables"), groups)
    placer = ModePlacer(prob)
    z0 = np.zeros(len(groups))
    v = np.array([i for i, g in enumerate(groups) if drive_of(g) == "v"])
    h = np.array([i for i, g in enumerate(groups) if drive_of(g) == "h"])
    own_v, own_h = placer.own_modes(z0, v), placer.own_modes(z0, h)
    assert len(own_v) and len(own_h) and not set(np.round(own_v, 3)) & set(np.round(own_h, 3))
    before = placer.modes_hz(z0[None])[0]
    f = float(own_v[-1])
    target = 0.45 * f                                           # most of a factor of √(1/5) in stiffness
    z = placer.place(z0, v, f, target)
    assert z is not None
    others = np.setdiff1d(np.arange(len(groups)), v)
    np.testing.assert_array_equal(z[others], z0[others])
    after = placer.modes_hz(z[None])[0]
    assert np.min(np.abs(np.log(after / target))) <= TOL_LOG
    for m in own_h:                                             # the radial drive's modes stay
        assert np.min(np.abs(np.log(after / m))) < 1e-3, (m, after)
    assert len(before) == len(after)
    # a target farther than the steps allowed reach (MAX_STEPS·STEP_LOG in log f)
    assert placer.place(z0, v, f, 1e-6 * f) is None


def test_a_split_of_the_inertia_moves_the_mode_and_keeps_the_sum_and_the_stiffnesses():
    from identification.identify import Problem
    from identification.parametrization import BASE_GROUPS_UNKNOWN, group_name
    from identification.recording import load_recording
    from identification.window_starts import drive_of, head
    from robotau_jax.params import preset

    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    names = [group_name(g) for g in groups]
    prob = Problem(head(load_recording(REC), 0.5), preset("thesis_tables"), groups)
    placer = ModePlacer(prob)
    z0 = np.zeros(len(groups))
    v = np.array([i for i, g in enumerate(groups) if drive_of(g) == "v"])
    i1, i2 = names.index("Jmv+Jp1v"), names.index("Jp2v+Jp3v")
    f = float(placer.own_modes(z0, v)[-1])
    g0 = np.asarray(prob.g0)
    for target in (0.9 * f, 1.05 * f):                           # within the range the split reaches here
        z = placer.place_split(z0, i1, i2, g0, f, target)
        assert z is not None, target
        after = placer.modes_hz(z[None])[0]
        assert np.min(np.abs(np.log(after / target))) <= TOL_LOG
        np.testing.assert_allclose(g0[i1] * np.exp(z[i1]) + g0[i2] * np.exp(z[i2]), g0[i1] + g0[i2], rtol=1e-12)
        others = np.setdiff1d(np.arange(len(groups)), [i1, i2])
        np.testing.assert_array_equal(z[others], z0[others])
    assert placer.place_split(z0, i1, i2, g0, f, 0.9 * f)[i1] > 0 > placer.place_split(z0, i1, i2, g0, f, 1.05 * f)[i1]
