"""EMPS benchmark: IDIM-LS, the closed loop against the published numbers, gradients, errors.

The recordings are not part of the repository: tests that need them read
``$ROBOTAU_EMPS_DIR`` or ``../shared/data/emps`` and skip, saying so, where it is absent.
The full study runs in ``benchmarks/emps_bench.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from identification import emps as E

DATA_DIR = E.default_data_dir()
EST = DATA_DIR / "DATA_EMPS.mat"
VAL = DATA_DIR / "DATA_EMPS_PULSES.mat"
needs_data = pytest.mark.skipif(
    not (EST.is_file() and VAL.is_file()),
    reason=f"EMPS recordings not found in {DATA_DIR} (set ROBOTAU_EMPS_DIR to the folder "
           "holding DATA_EMPS.mat and DATA_EMPS_PULSES.mat)",
)


@pytest.fixture(scope="module")
def est():
    return E.load_emps(EST)


@pytest.fixture(scope="module")
def val():
    return E.load_emps(VAL, require_pulses=True)


# ----------------------------------------------------------------- errors (no data needed)

def test_missing_file_is_named(tmp_path):
    p = tmp_path / "nope.mat"
    with pytest.raises(FileNotFoundError, match="nope.mat"):
        E.load_emps(p)


def test_missing_variable_is_named(tmp_path):
    import scipy.io

    p = tmp_path / "bad.mat"
    n = 300
    scipy.io.savemat(p, {"t": np.arange(n) * 1e-3, "qg": np.zeros(n), "vir": np.zeros(n),
                         "kp": 160.18, "kv": 243.45, "gtau": 35.15})
    with pytest.raises(ValueError, match=r"bad\.mat.*missing variable.*qm"):
        E.load_emps(p)


def test_garbage_file_and_cli_error(tmp_path, capsys):
    from identification.cli import main

    p = tmp_path / "junk.mat"
    p.write_bytes(b"this is not a mat file at all" * 10)
    with pytest.raises(ValueError, match="junk.mat"):
        E.load_emps(p)
    rc = main(["emps", "--json", "--data", str(p), "--validate", str(p)])
    assert rc == 2
    out = capsys.readouterr()
    assert "junk.mat" in out.out and '"error"' in out.out
    assert "junk.mat" in out.err


def test_validation_file_needs_pulses(tmp_path):
    import scipy.io

    p = tmp_path / "nopulse.mat"
    n = 300
    scipy.io.savemat(p, {"t": np.arange(n) * 1e-3, "qm": np.zeros(n), "qg": np.zeros(n),
                         "vir": np.zeros(n), "kp": 160.18, "kv": 243.45, "gtau": 35.15})
    assert E.load_emps(p).n == n
    with pytest.raises(ValueError, match="pulses_N"):
        E.load_emps(p, require_pulses=True)


# ----------------------------------------------------------------- on the recordings

@needs_data
def test_controller_alignment(est, val):
    # vir(k) is the command computed from qm(k): the alignment the simulation assumes
    assert E.controller_residual(est) < 0.01
    # pulses included; their recorded amplitude deviates a little from 5 V
    assert E.controller_residual(val) < 0.1


@needs_data
def test_idim_ls_matches_published(est, val):
    r = E.idim_ls(est, "rigid", validate=val)
    for k in ("M", "Fv", "Fc"):
        ref = E.PUBLISHED["parameters"][k][0]
        assert abs(r["parameters"][k]["value"] - ref) / ref < 0.003, (k, r["parameters"][k])
    assert abs(r["parameters"]["offset"]["value"] - E.PUBLISHED["parameters"]["offset"][0]) < 0.05
    assert abs(r["cond"] - E.PUBLISHED["cond"]) < 0.5
    assert abs(r["force_error"]["estimation"] - 4.08) < 0.2
    assert abs(r["force_error"]["validation"] - 5.98) < 0.2
    # σ of the same order as the published ones
    for k in ("M", "Fv", "Fc", "offset"):
        assert 0.5 < r["parameters"][k]["std"] / E.PUBLISHED["parameters"][k][1] < 2.0


@needs_data
def test_asymmetric_idim_with_offset_is_rank_deficient(est):
    # sign⁺ − sign⁻ equals the offset column wherever the axis moves
    assert E.idim_ls(est, "asym_full")["cond"] > 1e8
    assert E.idim_ls(est, "asym")["cond"] < 100


@needs_data
@pytest.mark.parametrize("which", ["estimation", "validation"])
def test_published_parameters_reproduce_published_errors(est, val, which):
    from robotau_jax.emps_axis import Axis

    d = est if which == "estimation" else val
    pub = {k: v[0] for k, v in E.PUBLISHED["parameters"].items()}
    ref = E.PUBLISHED[which]
    # on the benchmark script's clock, every published error within a factor 1.5
    e = E.relative_errors(d, E.simulate_params(d, Axis("rigid"), pub, "benchmark"))
    for k, v in ref.items():
        assert v / 1.5 < e[k] < v * 1.5, (which, k, e[k], v)
    # on the recording's own clock: the same except the position, which the clock drift
    # dominated and which is then several times smaller
    e = E.relative_errors(d, E.simulate_params(d, Axis("rigid"), pub, "recorded"))
    for k in ("velocity", "acceleration", "force"):
        assert ref[k] / 1.5 < e[k] < ref[k] * 1.5, (which, k, e[k], ref[k])
    assert e["position"] < ref["position"] / 2


@needs_data
def test_gradient_of_closed_loop_loss_matches_finite_difference(est):
    import jax
    import jax.numpy as jnp

    from robotau_jax import emps_axis as ea

    axis = ea.Axis("asym")
    loop = E.loop_of(est)
    q0, v0, u0 = E.start_of(est)
    base = {"M": 95.0, "Fv_pos": 170.0, "Fv_neg": 240.0, "Fc_pos": 20.0, "Fc_neg": 20.5, "offset": -1.0}
    F = jnp.asarray(est.force)
    qm = jnp.asarray(est.qm)

    @jax.jit
    def loss(logM):
        p = {**base, "M": jnp.exp(logM)}
        s = ea.simulate(p, est.qg, est.pulses, loop, axis, q0, v0, u0)
        return jnp.mean((s["force"] - F) ** 2) + 1e12 * jnp.mean((s["q"] - qm) ** 2)

    z = jnp.log(95.0)
    g = float(jax.grad(loss)(z))
    h = 1e-5
    fd = (float(loss(z + h)) - float(loss(z - h))) / (2 * h)
    assert abs(g) > 1.0
    assert abs(g - fd) < 1e-4 * abs(fd), (g, fd)
    # forward mode (what the identification uses) agrees with reverse mode
    gf = float(jax.jacfwd(loss)(z))
    assert abs(gf - g) < 1e-8 * abs(g)


@needs_data
def test_output_error_recovers_a_simulated_axis(est):
    """Identification on a recording made by the model itself returns its parameters."""
    import dataclasses

    from robotau_jax.emps_axis import Axis

    true = {"M": 90.0, "Fv": 210.0, "Fc": 18.0, "offset": -2.0}
    s = E.simulate_params(est, Axis("rigid"), true)
    synth = dataclasses.replace(est, qm=s["q"], vir=s["vir"])
    start = {"M": 95.1, "Fv": 203.5, "Fc": 20.4, "offset": -3.2}
    r = E.identify(synth, Axis("rigid"), start, max_iter=15)
    # the initial state is re-read from the synthetic record (filtered velocity, first
    # command), a little off the generating run's: hence 1e-3, not round-off
    for k, v in true.items():
        assert abs(r["parameters"][k]["value"] - v) < 1e-3 * max(abs(v), 1.0), (k, r["parameters"][k])


@needs_data
def test_compliant_model_reduces_to_rigid_and_is_not_stiff(est):
    from robotau_jax.emps_axis import Axis

    asym = {"M": 94.6, "Fv_pos": 170.0, "Fv_neg": 244.0, "Fc_pos": 19.9, "Fc_neg": 20.4, "offset": 0.0}
    a = E.simulate_params(est, Axis("asym"), asym)
    # an infinitely stiff transmission is the asymmetric rigid axis
    c = E.simulate_params(est, Axis("compliant"), {**asym, "k": 1e12, "tau_c": 0.08})
    assert np.max(np.abs(c["force"] - a["force"])) < 1e-3 * np.max(np.abs(a["force"]))
    # at the identified stiffness the deflection matters, and 10 substeps are converged
    soft = {**asym, "k": 1.1e6, "tau_c": 0.084}
    s10 = E.simulate_params(est, Axis("compliant"), soft)
    s40 = E.simulate_params(est, Axis("compliant", n_sub=40), soft)
    assert np.max(np.abs(s10["force"] - a["force"])) > 5.0
    assert np.max(np.abs(s10["force"] - s40["force"])) < 1e-6 * np.max(np.abs(a["force"]))
