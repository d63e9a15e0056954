"""Sampled-data controllers in recordings, the experiment design and its Cramér–Rao bound."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identification.experiment import crb
from identification.identify import Problem, fit_warnings
from identification.io import DataError
from identification.recording import load_recording, noise_sigmas

ROOT = Path(__file__).resolve().parents[1]
TRUTH = ROOT / "data" / "robotau_synthetic_01_true_params.json"
SHIPPED = ROOT / "data" / "robotau_synthetic_01.csv"


def test_crb_of_a_diagonal_and_a_singular_fisher_matrix():
    np.testing.assert_allclose(crb(np.diag([4.0, 100.0])), [0.5, 0.1])
    F = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 4.0]])   # groups 0, 1 only as a sum
    s = crb(F)
    assert math.isinf(s[0]) and math.isinf(s[1]) and s[2] == pytest.approx(0.5)


def test_quantization_jitter_of_a_sampled_pid_is_in_the_voltage_noise():
    meta = {"encoder_resolution": {"theta_mb": 1e-3, "theta_mh": 1e-3, "theta_mv": 1e-3},
            "voltage_noise_std": 0.05, "motor_to_link_ratio": [10.0, 100.0, 100.0],
            "controller": {"kp": [400, 4000, 4000], "kd": [25, 150, 150], "sample_period_s": 1e-3}}
    s = noise_sigmas(meta, ("u_b", "u_h", "theta_mb"))
    q = 1e-3 / 10.0
    assert s[0] == pytest.approx(math.sqrt(0.05 ** 2 + (400 ** 2 + 2 * 25 ** 2 / 1e-6) * q ** 2 / 12))
    assert s[1] > 0.05 and s[2] == pytest.approx(1e-3 / math.sqrt(12))
    continuous = dict(meta, controller={"kp": 400, "kd": 25})
    assert noise_sigmas(continuous, ("u_b",))[0] == pytest.approx(0.05)


def test_only_a_controller_sampled_once_per_sample_is_replayed_on_the_recorded_encoders(tmp_path):
    from identification.replay import loop_setup, reads_recorded_encoders
    from robotau_jax.params import load_params

    shipped = load_recording(SHIPPED)              # continuous PID
    assert not reads_recorded_encoders(shipped)
    with pytest.raises(DataError, match="once per sample"):
        loop_setup(shipped, load_params(TRUTH), measured_feedback=True)
    twice = load_recording(_with_sidecar(tmp_path, lambda m: m["controller"].update(sample_period_s=0.0025)))
    assert twice.meta["controller"]["sample_period_s"] == 0.0025 and not reads_recorded_encoders(twice)
    (tmp_path / "once").mkdir()
    once = load_recording(_with_sidecar(tmp_path / "once", lambda m: m["controller"].update(sample_period_s=0.005)))
    assert reads_recorded_encoders(once)
    assert loop_setup(once, load_params(TRUTH), measured_feedback=True).measured.shape == (once.n, 3)


def test_recorded_encoder_readings_are_put_back_on_their_count_grid():
    from identification.replay import on_count_grid

    rng = np.random.default_rng(0)
    q, zero = 2 * np.pi / 8192, 0.37
    angle = 40.0 + np.cumsum(rng.normal(size=5000)) * 3 * q
    exact = (np.round(angle / q + zero) - zero) * q
    filed = np.array([float(f"{v:.10g}") for v in exact])           # as a CSV stores them
    assert np.ptp(filed - exact) > 1e-6 * q
    err = on_count_grid(filed, q) - exact          # what is left: the zero's estimate, a constant
    assert np.ptp(err) < 1e-12 and abs(err[0]) < 1e-6 * q
    assert np.array_equal(on_count_grid(angle, q), angle)           # not on any grid: as recorded
    assert on_count_grid(filed, None) is filed
    assert np.array_equal(on_count_grid(filed, 1.5 * q), filed)     # another resolution's grid


def test_fit_warnings_name_the_loud_signal_and_the_worse_start():
    assert fit_warnings(1.02, {"r": 1.0, "u_v": 1.1}, [10.0, 10.5], 0) == []
    w = fit_warnings(1.3, {"r": 1.0, "u_v": 5.9}, [10.0, 60.0], 0)
    assert any("u_v" in x and "sigma_hat" in x for x in w)
    assert any("start 1" in x and "local minimum" in x for x in w)


def test_the_window_warning_stands_only_where_the_whole_fit_leaves_its_drive_above_the_noise():
    from identification.identify import DRIVE_EXCESS_WARN, window_warning

    above = {"b": 5.6, "v": 14.4}
    live = window_warning(above)
    assert "drive b's signals 6, drive v's signals 14" in live and "another local minimum" in live
    within = {"b": {"excess_sd": -1.5}, "h": {"excess_sd": 9.0}, "v": {"excess_sd": DRIVE_EXCESS_WARN}}
    assert window_warning(above, within) is None           # drive h was not the window's concern
    assert window_warning(above, {**within, "v": {"excess_sd": DRIVE_EXCESS_WARN + 0.1}}) == live
    assert window_warning(above, {"b": {"excess_sd": -1.5}}) == live    # v's level unknown
    assert window_warning({}) is None and window_warning({}, within) is None


def _with_sidecar(tmp_path, change):
    src = json.loads(SHIPPED.with_suffix(".json").read_text())
    change(src)
    csv = tmp_path / "rec.csv"
    csv.write_text(SHIPPED.read_text())
    csv.with_suffix(".json").write_text(json.dumps(src))
    return csv


@pytest.mark.parametrize("change, message", [
    (lambda m: m["controller"].update(sample_period_s=0.003), "must divide"),
    (lambda m: m["controller"].update(sample_period_s=-1), "positive number"),
    (lambda m: m["controller"].update(delay_samples=1), "delay_samples"),
    (lambda m: m["controller"].update(sample_period_s=0.005, delay_samples=2), "delay_samples"),
    (lambda m: m["controller"].update(velocity="difference"), "velocity"),
    (lambda m: m["controller"].update(sample_period_s=0.005, velocity="exact"), "velocity"),
    (lambda m: m.update(motor_to_link_ratio=[36.0, -1.0, 130.0]), "motor_to_link_ratio"),
])
def test_sidecar_controller_timing_is_checked(tmp_path, change, message):
    with pytest.raises(DataError, match=message):
        load_recording(_with_sidecar(tmp_path, change))


def test_injected_voltage_needs_all_three_columns_and_a_sampled_controller(tmp_path):
    csv = _with_sidecar(tmp_path, lambda m: m.pop("columns", None))
    lines = csv.read_text().splitlines()
    head = [i for i, line in enumerate(lines) if not line.startswith("#")][0]

    def write(names):
        out = lines[:head] + [lines[head] + "".join("," + n for n in names)]
        out += [line + ",0" * len(names) for line in lines[head + 1:]]
        csv.write_text("\n".join(out) + "\n")

    write(["u_exc_b", "u_exc_h", "u_exc_v"])
    with pytest.raises(DataError, match="sample_period_s"):
        load_recording(csv)
    write(["u_exc_b", "u_exc_h"])
    with pytest.raises(DataError, match="all three"):
        load_recording(csv)


def test_design_record_replay_and_its_gradient(tmp_path, run_cli):
    """``design`` → ``record --excitation`` with a 1 kHz sampled-data PID → the replay of that
    exact loop explains the recording at its truth, and its Jacobian matches finite
    differences."""
    exc = tmp_path / "exc.csv"
    shipped = Path(__file__).resolve().parents[1] / "data" / "robotau_synthetic_01.csv"    # of the same arm
    rc, d = run_cli("design", "--params", str(TRUTH), "--duration", "1", "--rate", "1000",
                    "--periods", "1", "--iterations", "2", "--harmonics", "2", "--out", str(exc),
                    "--plot", str(tmp_path / "exc.png"), "--no-progress", "--repeats", "0", "--given", str(shipped))
    assert rc == 0, d
    assert not Path(str(exc) + ".ckpt.npz").exists()       # the finished design's checkpoint is gone
    side = json.loads(exc.with_suffix(".json").read_text())
    # --given: the bound of both together beside the experiment's own, below it for every group
    assert side["given"] == [{"recording": str(shipped), "recording_fingerprint": load_recording(shipped).fingerprint()}]
    assert side["identifiable_together"] == d["identifiable_together"] >= side["identifiable_after"]
    for n, g in side["predicted"].items():
        if g["rel_std_pct_after"] is not None:
            assert g["rel_std_pct_together"] <= g["rel_std_pct_after"] * (1 + 1e-9), (n, g)
    assert side["format"] == "robotau-experiment/1" and side["voltage"]["type"] == "multisine"
    assert len(side["predicted"]) == 24 and d["identifiable_after"] == side["identifiable_after"]
    # --repeats 0: the bound only
    assert side["identifiable_repeats"] is None and d["repeats_rel_std_pct"] is None
    assert all(g["rel_std_pct_repeats"] is None for g in side["predicted"].values())
    assert (tmp_path / "exc.png").stat().st_size > 0
    from identification.optimal_design import DesignOptions, quantization_drift
    from robotau_jax.params import load_params

    assert np.allclose(side["reference"]["drift_per_s"],
                       quantization_drift(load_params(TRUTH), DesignOptions(duration=1.0)), rtol=1e-9)
    from identification.experiment import load_experiment

    assert np.array_equal(load_experiment(exc)[0].reference.drift, side["reference"]["drift_per_s"])
    rec = tmp_path / "rec.csv"
    rc, r = run_cli("record", "--params", str(TRUTH), "--excitation", str(exc),
                    "--controller-period", "0.001", "--out", str(rec), "--seed", "4")
    assert rc == 0, r
    recording = load_recording(rec)
    assert recording.meta["controller"]["sample_period_s"] == 0.001
    assert "u_exc_v" in recording.columns and recording.n == 1001
    groups = [("KT2v",), ("KT1h",), ("Jmv", "Jp1v")]
    prob = Problem(recording, load_params(TRUTH), groups)
    assert prob.setup.cycles == 1 and prob.setup.u_exc is not None and prob.measured_feedback
    z = jnp.array([0.05, -0.1, 0.08])
    r0 = np.asarray(prob.primal_residual(jnp.zeros(3))).reshape(recording.n, -1)
    # the controller reads the recorded encoders: its voltage is the drive's, the logged one
    # differs by the ADC noise only, and the encoders by their quantization only
    rms = np.sqrt(np.mean(r0 ** 2, axis=0))
    u = [prob.signals.index(c) for c in ("u_b", "u_h", "u_v")]
    assert np.all(np.abs(rms[u] - 1.0) < 0.15), rms
    assert np.sqrt(np.mean(r0 ** 2)) < 1.15, rms
    # the simulated encoders in the controller instead: the quantization's jitter is noise the
    # replay cannot explain (stated in the voltages' σ), and it moved the arm
    sim = Problem(recording, load_params(TRUTH), groups, measured_feedback=False)
    r_sim = np.asarray(sim.primal_residual(jnp.zeros(3)))
    assert not sim.measured_feedback and np.sqrt(np.mean(r_sim ** 2)) > np.sqrt(np.mean(r0 ** 2))
    J = np.asarray(jax.jit(jax.jacfwd(lambda zz: prob.residual(zz)))(z))
    f = jax.jit(lambda zz: prob.residual(zz, forward=False))
    h = 1e-6
    for k in range(3):
        e = jnp.zeros(3).at[k].set(h)
        fd = (np.asarray(f(z + e)) - np.asarray(f(z - e))) / (2 * h)
        assert np.linalg.norm(J[:, k] - fd) < 1e-4 * np.linalg.norm(fd), k

    # identify: the steps measured by doubling them at the start and at the estimate; the
    # statistics are the replay's with the steps found enough
    from identification.identify import identify

    truth = load_params(TRUTH)
    start = truth.replace(KT2v=truth.KT2v * 1.05, KT1h=truth.KT1h * 0.95, Jmv=truth.Jmv * 1.04)
    res = identify(rec, estimate="KT2v,KT1h,Jmv+Jp1v", init=start, n_starts=1, progress=False)
    assert res["controller_reads"] == "recorded encoders" and res["converged"]
    # the integration checked at the estimate by doubling its steps
    from identification.identify import STEP_CHECK_COST

    checks = res["integration"]["step_doubling"]
    assert checks[0]["at"] == "start" and checks[-1]["at"] == "estimate"
    assert checks[-1]["substeps"] == res["integration"]["substeps_per_sample"]
    assert 0 < checks[-1]["doubling_error"] <= STEP_CHECK_COST
    # σ and the quantization bias from simulated repeats; the minimum's values kept beside
    assert res["uncertainty"]["method"] == "simulated repeats" and res["uncertainty"]["repeats"] == 64
    assert all("fitted" in g and g["gauss_newton_rel_std_pct"] is not None for g in res["groups"].values())
    assert abs(res["fit"]["sigma_hat"] - 1.0) < 0.15
    for name in ("KT2v", "KT1h", "Jmv+Jp1v"):
        g = res["groups"][name]
        true = sum(float(getattr(truth, n)) for n in g["members"])
        assert abs(g["value"] - true) < 4 * g["std"], (name, g, true)
    fine = Problem(recording, start, groups)
    assert fine.n_sub > Problem(recording, start, groups, measured_feedback=False).n_sub
    # RK4's doubling error goes as n⁻⁸: a check at n predicts the error at the refined steps
    from identification.identify import STEP_CHECK_COST, _doubling_error, finer_steps

    at = {n: Problem(recording, start, groups, n_sub=n) for n in (2, 3, 4, 6)}
    z0 = jnp.zeros(3)
    e2, e3 = _doubling_error(at[2], at[4], z0), _doubling_error(at[3], at[6], z0)
    assert 0.5 < e3 / (e2 * (2 / 3) ** 8) < 2.0, (e2, e3)
    # the fewest steps predicted within half the limit, at least one more, at most twice as many
    half = 0.5 * STEP_CHECK_COST
    assert finer_steps(5, 0.604) == 6                     # predicted 0.604·(5/6)⁸ = 0.14
    assert finer_steps(5, half * 1.38 ** 8) == 7
    assert finer_steps(5, half * 1.41 ** 8) == 8
    assert finer_steps(5, 1e6) == 10 and finer_steps(5, 0.51 * STEP_CHECK_COST) == 6


def test_highpass_removes_slow_wander_and_keeps_white_noise():
    from identification.statistics import highpass

    rng = np.random.default_rng(0)
    n, w = 4000, 50
    slow = np.sin(2 * np.pi * np.arange(n) / 2000.0)[:, None] * np.ones((1, 2))
    white = rng.normal(size=(n, 2))
    out = np.asarray(highpass(jnp.asarray(slow + white), w))
    inner = slice(w, n - w)
    assert np.std(out[inner] - white[inner]) < 0.2          # the wander is gone, the noise stays
    assert np.std(out[inner]) == pytest.approx(1.0, rel=0.05)
    np.testing.assert_allclose(np.asarray(highpass(jnp.ones((10, 3)), 4)), 0.0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(highpass(jnp.asarray(white), 1)), white)


def test_design_and_record_refuse_bad_input_before_any_work(tmp_path, run_cli):
    rc, d = run_cli("design", "--params", str(TRUTH), "--out", str(tmp_path / "exc.txt"))
    assert rc == 2 and ".csv" in d["error"]
    rc, d = run_cli("design", "--params", str(TRUTH), "--out", str(tmp_path / "exc.csv"), "--margin", "0.6")
    assert rc == 2 and "--margin" in d["error"]
    rc, d = run_cli("design", "--params", str(TRUTH), "--out", str(tmp_path / "exc.csv"), "--target", "KT9b")
    # the library's "design: " prefix is not repeated after the program's own name
    assert rc == 2 and d["error"].startswith("--target KT9b") and "cmh+c1h" in d["error"]
    rc, d = run_cli("design", "--params", str(TRUTH), "--out", str(tmp_path / "exc.csv"), "--target", "c2h",
                    "--criterion", "count")
    assert rc == 2 and "--target c2h" in d["error"] and "--criterion count" in d["error"]
    lonely = tmp_path / "lonely.csv"
    lonely.write_text("t,theta_ref,r_ref,z_ref\n0,1,0.5,0.5\n")
    rc, d = run_cli("record", "--params", str(TRUTH), "--excitation", str(lonely),
                    "--out", str(tmp_path / "rec.csv"))
    assert rc == 2 and "sidecar" in d["error"] and "lonely" in d["error"]
    rc, d = run_cli("record", "--params", str(TRUTH), "--delay", "1", "--out", str(tmp_path / "rec.csv"))
    assert rc == 2 and "--controller-period" in d["error"]
    bad = tmp_path / "bad.csv"
    bad.write_text("t\n0\n")
    bad.with_suffix(".json").write_text(json.dumps({"format": "robotau-experiment/1", "reference": {"a": [1]}}))
    rc, d = run_cli("record", "--params", str(TRUTH), "--excitation", str(bad), "--out", str(tmp_path / "r2.csv"))
    assert rc == 2 and "reference" in d["error"]
    bad.with_suffix(".json").write_text(json.dumps({
        "format": "robotau-experiment/1", "duration_s": 1.0, "sample_rate_hz": 1000.0,
        "reference": {"a": [[1.0], [1.0], [1.0]], "b": [[0.0], [0.0], [0.0]], "period_s": 1.0,
                      "centre": [0.0, 0.3, 0.3], "drift_per_s": [1e-6, 2e-6]}}))
    rc, d = run_cli("record", "--params", str(TRUTH), "--excitation", str(bad), "--out", str(tmp_path / "r2.csv"))
    assert rc == 2 and "drift_per_s" in d["error"] and "bad.json" in d["error"]
    # the CSV a controller replays and the series record replays must be the same experiment
    from identification.experiment import load_experiment
    from identification.synthesis import FourierTrajectory

    series = {"a": [[0.3, -0.3], [0.1, -0.1], [0.05, -0.05]], "b": [[0.0, 0.0]] * 3, "period_s": 1.0,
              "centre": [1.5, 0.45, 0.5]}
    meta = {"format": "robotau-experiment/1", "duration_s": 1.0, "sample_rate_hz": 1000.0, "reference": series}
    bad.with_suffix(".json").write_text(json.dumps(meta))
    t = np.arange(1001) / 1000.0
    q, _ = FourierTrajectory(np.array(series["a"]), np.array(series["b"]), 1.0, np.array(series["centre"]))(t)
    rows = ["t,theta_ref,r_ref,z_ref"] + [f"{a:.10g},{b:.10g},{c:.10g},{e:.10g}" for a, (b, c, e) in zip(t, q)]
    bad.write_text("\n".join(rows) + "\n")
    assert load_experiment(bad)[0].reference.period == 1.0
    # a rate whose time stamps are not short decimals (k/1024 s) loses digits in the CSV, not samples
    slow = tmp_path / "slow.csv"
    slow.with_suffix(".json").write_text(json.dumps(dict(meta, duration_s=30.0, sample_rate_hz=1024.0)))
    t2 = np.arange(30 * 1024 + 1) / 1024.0
    q2, _ = FourierTrajectory(np.array(series["a"]), np.array(series["b"]), 1.0, np.array(series["centre"]))(t2)
    slow.write_text("t,theta_ref,r_ref,z_ref\n" + "\n".join(
        f"{a:.10g},{b:.10g},{c:.10g},{e:.10g}" for a, (b, c, e) in zip(t2, q2)) + "\n")
    assert load_experiment(slow)[0].reference.period == 1.0
    edited = rows.copy()
    edited[501] = f"{t[500]:.10g},{q[500, 0]:.10g},{q[500, 1] + 1e-3:.10g},{q[500, 2]:.10g}"
    bad.write_text("\n".join(edited) + "\n")
    rc, d = run_cli("record", "--params", str(TRUTH), "--excitation", str(bad), "--out", str(tmp_path / "r2.csv"))
    assert rc == 2 and "'r_ref'" in d["error"] and "row 502" in d["error"] and "bad.csv" in d["error"]
    bad.write_text("\n".join(rows[:-1]) + "\n")
    rc, d = run_cli("record", "--params", str(TRUTH), "--excitation", str(bad), "--out", str(tmp_path / "r2.csv"))
    assert rc == 2 and "time column" in d["error"] and "1001 samples" in d["error"]
    bad.write_text("\n".join(rows) + "\n")
    bad.with_suffix(".json").write_text(json.dumps(meta).replace("-0.3", "NaN"))
    rc, d = run_cli("record", "--params", str(TRUTH), "--excitation", str(bad), "--out", str(tmp_path / "r2.csv"))
    assert rc == 2 and "bad.json" in d["error"]
    rc, d = run_cli("record", "--params", str(TRUTH), "--rate", "1000", "--controller-period", "0.0003",
                    "--out", str(tmp_path / "rec.csv"))
    assert rc == 2 and "must divide" in d["error"]
    assert not (tmp_path / "rec.csv").exists() and not (tmp_path / "r2.csv").exists()


def test_design_given_a_recording_adds_to_its_information(tmp_path, run_cli):
    """``design --given REC.csv``: the criterion is that of the recording's information and the
    experiment's together (what identifying both together fits)."""
    common = ("--duration", "1", "--rate", "1000", "--periods", "1", "--iterations", "2",
              "--harmonics", "2", "--no-progress", "--repeats", "0")
    rec = Path(__file__).resolve().parents[1] / "data" / "robotau_synthetic_01.csv"    # of the same arm
    # (the command's sidecar with --given: test_design_record_replay_and_its_gradient)
    # the recording's information is what the criterion adds to
    from identification.optimal_design import DesignOptions, _Design, information, recorded_information
    from robotau_jax.params import load_params

    p = load_params(TRUTH)
    G = recorded_information([rec], p)
    assert G.shape == (24, 24) and np.allclose(G, G.T) and np.all(np.linalg.eigvalsh(G) > -1e-6 * np.max(G))
    opts = DesignOptions(duration=3.0, periods=3, n_harmonics=2, repeats=0)
    given = _Design(p, opts, np.arange(1001) / 1000.0, G)
    F = np.diag(np.logspace(0, 8, 24))               # an experiment's information over one period
    given.fisher = lambda a, b, v: (jnp.asarray(F), None)
    given.penalty = lambda a, b, y: 0.0
    _, (info, _, F_all) = given.objective(None, None)
    assert np.allclose(np.asarray(F_all), 3 * F + G, rtol=1e-12, atol=0)
    assert np.isclose(float(info), float(information(jnp.asarray(3 * F + G))), rtol=1e-12)
    assert float(info) > float(information(jnp.asarray(3 * F)))
    # inputs are refused as outputs; a file that is not a recording is named
    rc, e = run_cli("design", "--params", str(TRUTH), "--out", str(rec), "--given", str(rec), *common)
    assert rc == 2 and str(rec) in e["error"]
    rc, e = run_cli("design", "--params", str(TRUTH), "--out", str(tmp_path / "x.csv"), "--given",
                    str(tmp_path / "none.csv"), *common)
    assert rc == 2 and "none.csv" in e["error"] and not (tmp_path / "x.csv").exists()
    # the same recording twice would count its noise twice
    import shutil

    shutil.copy(rec, tmp_path / "copy.csv")
    shutil.copy(rec.with_suffix(".json"), tmp_path / "copy.json")
    with pytest.raises(DataError, match="copy.csv: the same data as"):
        recorded_information([rec, tmp_path / "copy.csv"], p)
    rc, e = run_cli("design", "--params", str(TRUTH), "--out", str(tmp_path / "x.csv"), "--given", str(TRUTH), *common)
    assert rc == 2 and str(TRUTH) in e["error"] and not (tmp_path / "x.csv").exists()


def test_simulated_repeats_scatter_like_recordings_of_the_same_experiment(tmp_path):
    """identify's simulated repeats of a sampled-data experiment (the drive's loop on quantized
    encoders whose zeros fall anywhere within a count, replayed on its own encoders) scatter the
    linearised estimates as recordings of that experiment with other noise seeds do."""
    import dataclasses

    from identification.experiment import Experiment
    from identification.recording import save_recording
    from identification.repeats import simulated_repeats
    from identification.replay import closed_loop_fixed, loop_setup
    from identification.synthesis import FourierTrajectory, RecordOptions, synthesize
    from robotau_jax.params import load_params

    p = load_params(TRUTH)
    traj = FourierTrajectory.random(np.random.default_rng(3), 1.0, 3, (0.3, 0.05, 0.05))
    ro = RecordOptions(duration=1.0, sample_rate=1000.0, controller_period=1e-3,
                       excitation=Experiment(traj), motor_counts_per_rev=1024)
    recs = []
    for s in range(16):
        cols, meta = synthesize(p, seed=s, opts=ro)
        save_recording(tmp_path / f"rec{s}.csv", cols, meta)
        recs.append(load_recording(tmp_path / f"rec{s}.csv"))
    groups = [("KT2v",), ("KT1h",), ("Jmv", "Jp1v")]
    prob = Problem(recs[0], p, groups)
    J = prob.jacobian(np.zeros(3))
    pinv = np.linalg.pinv(J)

    @jax.jit
    def residual(measured, meas):
        y, _ = closed_loop_fixed(prob.model, p, dataclasses.replace(prob.setup, measured=measured),
                                 n_sub=prob.n_sub)
        return ((y[:, prob.idx] - meas) * prob._w).ravel()

    real = np.array([-(pinv @ np.asarray(residual(
        loop_setup(rec, p, measured_feedback=True).measured,
        jnp.asarray(np.column_stack([rec.columns[c] for c in prob.signals]))))) for rec in recs])
    rep = simulated_repeats(prob, np.zeros(3), J, n=48)
    sd_real = real.std(axis=0, ddof=1)
    sd_rep = np.sqrt(np.diag(rep["cov"]))
    assert np.all((sd_rep / sd_real > 0.6) & (sd_rep / sd_real < 1.6)), (sd_rep, sd_real)
    se = sd_real * math.sqrt(1 / 16 + 1 / 48)
    assert np.all(np.abs(real.mean(axis=0) - rep["bias"]) < 3 * se), (real.mean(axis=0), rep["bias"], se)
    # the model's encoders in the replay's controller: no quantization inside its loop to repeat
    with pytest.raises(ValueError, match="recorded encoders"):
        simulated_repeats(Problem(recs[0], p, groups, measured_feedback=False), np.zeros(3), J)


def test_a_repeats_residuals_are_those_of_its_replay_on_its_own_encoders(tmp_path):
    """The simulated repeats take a repeat's residuals from its own run: replaying it on the
    readings its controller read, as identify replays a recording, drives the same arm."""
    import dataclasses

    from identification.experiment import Experiment
    from identification.recording import save_recording
    from identification.repeats import repeat_draws, repeat_residuals, repeat_run
    from identification.replay import closed_loop_fixed
    from identification.synthesis import FourierTrajectory, RecordOptions, synthesize
    from robotau_jax.params import load_params

    p = load_params(TRUTH)
    traj = FourierTrajectory.random(np.random.default_rng(4), 1.0, 3, (0.3, 0.05, 0.05))
    ro = RecordOptions(duration=1.0, sample_rate=1000.0, controller_period=1e-3,
                       excitation=Experiment(traj), motor_counts_per_rev=1024)
    cols, meta = synthesize(p, seed=0, opts=ro)
    save_recording(tmp_path / "rec.csv", cols, meta)
    prob = Problem(load_recording(tmp_path / "rec.csv"), p, [("KT2v",), ("KT1h",), ("Jmv", "Jp1v")])
    z = np.array([0.1, -0.2, 0.05])
    r = repeat_residuals(prob, z, n=3, seed=5)
    offsets, keys = repeat_draws(3, seed=5)            # the repeats repeat_residuals drew
    pz = prob.params(jnp.asarray(z))
    for k in range(3):
        y, meas, ok = repeat_run(prob)(pz, offsets[k], keys[k])
        assert bool(ok)
        # the quantization inside the loop: the motor readings are off the exact angles
        assert float(jnp.max(jnp.abs(meas[:, :3] - y[:, :3]))) > 0
        y_r, ok_r = closed_loop_fixed(prob.model, pz, dataclasses.replace(prob.setup, measured=meas[:, :3]),
                                      n_sub=prob.n_sub)
        replayed = np.asarray(prob.weighted(y_r, meas[:, prob.idx]))
        assert bool(ok_r) and np.max(np.abs(replayed - r[k])) < 1e-6, np.max(np.abs(replayed - r[k]))
        assert np.sqrt(np.mean(replayed ** 2)) > 0.5          # the sensors' noise, not zero


def test_the_repeats_bias_is_removed_along_the_directions_determined_to_the_cap():
    """corrected() removes the repeats' bias along the fit's directions whose σ is within the
    cap (a shaft's damping against its motor's, 0.05–0.3) and leaves it where the data see
    next to nothing; σ is the repeats' spread, whatever the cap."""
    from identification.repeats import BIAS_DIRECTIONS_STD, corrected
    from identification.statistics import covariance

    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    dir_std = np.array([0.01, 0.15, 2.0])                      # σ of each direction at σ̂ = 1
    J = np.vstack([np.diag(1.0 / dir_std) @ Q.T, np.zeros((97, 3))])
    r = rng.normal(size=100)
    st = covariance(J, r)
    st["sigma2"] = 1.0
    bias = Q @ np.array([0.02, -0.3, 1.0])                     # along each direction
    rep = {"bias": bias, "cov": np.diag([1e-4, 4e-4, 9e-4]), "n": 64}
    z = np.array([0.1, 0.2, 0.3])
    for cap, kept in ((0.1, [0.0, -0.3, 1.0]), (BIAS_DIRECTIONS_STD, [0.0, 0.0, 1.0])):
        zc, std = corrected(z, st, rep, directions_std=cap)
        np.testing.assert_allclose(Q.T @ (zc - z + bias), kept, atol=1e-12)   # what is left of it
        np.testing.assert_allclose(std, np.sqrt(np.array([1e-4, 4e-4, 9e-4]) * (1 + 1 / 64)))
    assert 0.15 <= BIAS_DIRECTIONS_STD < 2.0


def test_a_drifting_reference_moves_each_period_along_by_its_drift():
    """The drift adds d·t to the reference and d to its speed, so each period starts d·period
    further along; :func:`quantization_drift` is one motor count over the experiment."""
    from identification.optimal_design import DesignOptions, quantization_drift
    from identification.synthesis import FourierTrajectory
    from robotau_jax.drive import motor_to_link_ratio
    from robotau_jax.params import load_params

    periodic = FourierTrajectory.random(np.random.default_rng(5), 0.5, 3, (0.02, 0.005, 0.005))
    d = np.array([1e-6, -2e-7, 3e-7])
    drifting = FourierTrajectory(periodic.a, periodic.b, periodic.period, periodic.centre, d)
    t = np.linspace(0.0, 2.0, 401)
    (q0, qd0), (q1, qd1) = periodic(t), drifting(t)
    assert np.allclose(q1 - q0, np.outer(t, d), rtol=0, atol=1e-14) and np.allclose(qd1 - qd0, d, rtol=0, atol=1e-14)
    assert np.allclose(drifting(t + 0.5)[0] - q1, d * 0.5, rtol=0, atol=1e-12)
    p = load_params(TRUTH)
    opts = DesignOptions(duration=30.0)
    one_count = quantization_drift(p, opts) * opts.duration * np.asarray(motor_to_link_ratio(p), float)
    assert np.allclose(one_count, 2 * np.pi / opts.record.motor_counts_per_rev, rtol=1e-12)


def test_the_design_predicts_the_repeats_spread_only_for_a_controller_on_the_recorded_encoders():
    """Only a controller that runs once per sample is replayed on the recorded encoders, with its
    quantization inside the loop to repeat; for the others (continuous, several cycles per
    sample) and with ``repeats=0`` the bound is the prediction."""
    from identification.optimal_design import DesignOptions, predicted_spread
    from robotau_jax.params import load_params

    p = load_params(TRUTH)
    assert predicted_spread(p, DesignOptions(controller_period=None), None) is None
    assert predicted_spread(p, DesignOptions(repeats=0), None) is None
    assert predicted_spread(p, DesignOptions(sample_rate=1000.0, controller_period=2.5e-4), None) is None


def test_the_design_criterion_and_the_criterion_for_one_group():
    """The regularised D-criterion is the mean of log(λ + 1/s²); the criterion for one group is
    the log of the inverse of its Cramér–Rao variance with the others unknown (and a unit prior):
    information another group's direction shares with it counts, a separate group's does not."""
    from identification.optimal_design import information

    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    F = A @ A.T * 50.0
    lam = np.linalg.eigvalsh(F)
    assert float(information(jnp.asarray(F))) == pytest.approx(np.mean(np.log(lam + 1 / 0.02 ** 2)), rel=1e-12)
    t = 2
    var = np.linalg.inv(F + np.eye(6))[t, t]
    assert float(information(jnp.asarray(F), t)) == pytest.approx(-0.5 * np.log(var), rel=1e-12)
    # a block-diagonal F: the other block's information leaves the target's criterion unchanged
    B = np.zeros((6, 6))
    B[:3, :3], B[3:, 3:] = F[:3, :3], F[3:, 3:]
    g = np.asarray(jax.grad(lambda M: information(M, 0))(jnp.asarray(B)))
    assert np.all(np.abs(g[3:, :]) < 1e-15) and np.all(np.abs(g[:, 3:]) < 1e-15)
    assert g[0, 0] > 0                                       # more of its own information helps
    # in the same block, information correlated with the target's moves it
    assert np.abs(g[:3, :3]).min() > 0
    # the design's objective: the criterion of the whole experiment's information, for its target
    from types import SimpleNamespace

    from identification.optimal_design import _Design

    stub = SimpleNamespace(fisher=lambda a, b, v: (jnp.asarray(F), None), given=None,
                           opts=SimpleNamespace(periods=3, criterion="D"), target=t, penalty=lambda a, b, y: 0.0)
    val, (info, _, F3) = _Design.objective(stub, None, None)
    assert np.asarray(F3) == pytest.approx(3 * F, rel=1e-12)
    assert float(info) == pytest.approx(float(information(jnp.asarray(3 * F), t)), rel=1e-12)
    assert float(val) == pytest.approx(-float(info), rel=1e-12)


def test_the_count_criterion_pulls_hardest_on_the_groups_near_the_target():
    """The soft count of groups within 2 % (plus the D-criterion) is what its docstring states;
    its gradient in each group's log information is the largest for a group bounded at the
    target; for one far inside it or far short of it the count adds next to nothing to the D
    term's (which weighs the best-determined group the most)."""
    from identification.optimal_design import COUNT_WIDTH, DesignOptions, _Design, information
    from robotau_jax.params import load_params

    rng = np.random.default_rng(4)
    A = rng.normal(size=(5, 5))
    F = A @ A.T * 3e3
    var = np.diag(np.linalg.inv(F + np.eye(5)))
    soft = 1 / (1 + np.exp(-(np.log(0.02) - 0.5 * np.log(var)) / COUNT_WIDTH))
    assert float(information(jnp.asarray(F), criterion="count")) == pytest.approx(
        soft.sum() + float(information(jnp.asarray(F))), rel=1e-12)
    # three separate groups bounded at 0.2 %, 2 % and 20 %
    bound = np.array([0.002, 0.02, 0.2])
    logF = jnp.log(1.0 / bound ** 2 - 1.0)
    g_count = np.asarray(jax.grad(lambda x: information(jnp.diag(jnp.exp(x)), criterion="count"))(logF))
    g_d = np.asarray(jax.grad(lambda x: information(jnp.diag(jnp.exp(x))))(logF))
    soft_part = g_count - g_d
    assert soft_part[1] > 1e3 * max(abs(soft_part[0]), abs(soft_part[2]))
    assert g_d[0] > g_d[1] > g_d[2]                      # the D term: the best-determined the most
    assert g_count[1] > g_count[0] > g_count[2]          # the count: the group at the target
    with pytest.raises(ValueError, match="--criterion E"):
        _Design(load_params(TRUTH), DesignOptions(criterion="E"), np.arange(11) / 1000.0)


def test_the_bound_is_computed_with_integration_steps_it_does_not_depend_on():
    """Steps too coarse for an experiment change its bound (the belts damped numerically); the
    design's check doubles them until the bound of every group within reach stays put."""
    from identification.optimal_design import STEP_CHECK_REACH, STEP_CHECK_RTOL, DesignOptions, _Design
    from robotau_jax.params import load_params

    opts = DesignOptions(duration=1.0, periods=1, n_harmonics=3, repeats=0)
    d = _Design(load_params(TRUTH), opts, np.arange(1001) / 1000.0)
    a, b, _ = d._init_coeffs(np.random.default_rng(0))
    v = d.init_voltage() + math.log(4.0)
    d.n_sub = 1
    F, y, checks = d.check_steps(a, b, v)
    assert checks[0]["substeps"] == 1 and checks[0]["max_bound_change"] > STEP_CHECK_RTOL
    assert d.n_sub > 1 and checks[-1]["max_bound_change"] <= STEP_CHECK_RTOL
    assert y.shape == (1001, 9)
    accepted = crb(F)
    d.n_sub *= 4
    finer = crb(np.asarray(jax.jit(d.fisher)(a, b, v)[0]))
    near = finer <= STEP_CHECK_REACH * 0.02
    assert near.sum() >= 10
    np.testing.assert_allclose(accepted[near], finer[near], rtol=2 * STEP_CHECK_RTOL)


def test_an_interrupted_design_resumes_to_the_same_experiment(tmp_path, copy_checkpoint_at):
    """The checkpoint a design leaves when Ctrl-C stops it at the progress bar after 2 of 4
    iterations (it is saved before the bar moves), resumed: the same experiment, bound and
    history as the design run through; a checkpoint of another design or one that cannot be
    read is refused, naming it."""
    from identification import io, optimal_design
    from identification.optimal_design import DesignOptions, design
    from robotau_jax.params import load_params

    p = load_params(TRUTH)
    opts = DesignOptions(duration=0.5, periods=1, n_harmonics=2, iterations=4, repeats=0)
    ck, at2 = tmp_path / "exc.csv.ckpt.npz", tmp_path / "at2.ckpt.npz"
    restore_bar = copy_checkpoint_at(optimal_design, ck, at2, 2)
    whole = design(p, opts, progress=False, checkpoint=ck)
    restore_bar()
    assert int(np.load(at2)["iteration"]) == 2
    again = design(p, opts, progress=False, checkpoint=at2, resume=True)
    np.testing.assert_array_equal(again["after"], whole["after"])
    np.testing.assert_array_equal(again["trajectory"].a, whole["trajectory"].a)
    np.testing.assert_array_equal(again["experiment"].voltage.amplitudes, whole["experiment"].voltage.amplitudes)
    drop = lambda h: [{k: v for k, v in e.items() if k != "elapsed_s"} for e in h]   # noqa: E731
    assert len(whole["history"]) == 4 and drop(again["history"]) == drop(whole["history"])

    with pytest.raises(ValueError, match="at2.ckpt.npz: checkpoint belongs to a different design"):
        design(p, dataclasses.replace(opts, seed=1), progress=False, checkpoint=at2, resume=True)
    at2.write_bytes(b"not a checkpoint")
    with pytest.raises(io.DataError, match="at2.ckpt.npz: the checkpoint is unreadable"):
        design(p, opts, progress=False, checkpoint=at2, resume=True)
