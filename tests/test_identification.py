"""Identification: truth recovered on a tiny noiseless recording, resume, Jacobian vs FD, CLI."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identification import identify as idf
from identification import solve
from identification.recording import load_recording, save_recording, sidecar_path
from identification.synthesis import RecordOptions, synthesize
from robotau_jax.params import preset

TRUTH = dict(KT2v=2.4e4, c3v=0.04)
NOISELESS = RecordOptions(duration=1.0, sample_rate=100.0, candidates=0, periods=1, n_harmonics=2,
                          amplitude=(0.02, 0.008, 0.008), motor_counts_per_rev=1 << 40,
                          link_counts_per_rev=1 << 40, linear_resolution=1e-12, voltage_noise_std=0.0)
EST = "KT2v,c3v"


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    d = tmp_path_factory.mktemp("ident")
    p = preset(**TRUTH)
    cols, meta = synthesize(p, seed=5, opts=NOISELESS)
    path = d / "noiseless.csv"
    save_recording(path, cols, meta)
    (d / "init.json").write_text(json.dumps({"KT2v": 2.4e4 * 1.6, "c3v": 0.04 / 1.8}))
    return path, d / "init.json"


def test_two_parameters_recovered(rec, tmp_path):
    path, init = rec
    res = idf.identify(path, estimate=EST, init=init, out=tmp_path / "res.json", n_starts=1,
                       max_iter=25, progress=False)
    assert res["converged"]
    for n, v in TRUTH.items():
        assert abs(res["parameters"][n]["value"] / v - 1) < 1e-4, (n, res["parameters"][n])
        assert res["parameters"][n]["initial"] != pytest.approx(v)
    assert set(res["identifiable"]) == {"KT2v", "c3v"}
    # a 1 s, 100 Hz recording does not resolve the belt modes: no window start by default
    assert res["multistart"] == {"starts": 1, "spread": 1.5, "window_s": None}
    assert set(res["fit"]["rel_err_pct"]) == {"theta_mb", "theta_mh", "theta_mv", "theta", "r", "z",
                                              "u_b", "u_h", "u_v"}
    on_disk = json.loads((tmp_path / "res.json").read_text())
    assert on_disk["parameters"]["KT2v"]["value"] == res["parameters"]["KT2v"]["value"]
    assert np.asarray(on_disk["correlation"]["matrix"]).shape == (2, 2)
    assert not (tmp_path / "res.json.ckpt.npz").exists()      # removed once the result is written
    # the result feeds straight back as parameters
    from robotau_jax.params import load_params
    assert load_params(tmp_path / "res.json").KT2v == pytest.approx(TRUTH["KT2v"], rel=1e-4)


def test_resume_from_checkpoint(rec, tmp_path):
    """Interrupted after 2 iterations, resumed: the same iterates as an uninterrupted run."""
    path, _ = rec
    prob = idf.Problem(load_recording(path), preset(KT2v=2.4e4 * 1.6, c3v=0.04 / 1.8),
                       idf.parse_estimate(EST))
    Z0 = idf.start_points(prob.P, 2, 1.3, 0)
    kw = dict(optimizer="lm", max_iter=12, lr=0.05, progress=False,
              fingerprint="test")
    full = solve.run(prob, Z0, checkpoint=None, resume=False, callback=None, **kw)
    ck = tmp_path / "ck.npz"

    def stop(it, z, loss):
        if it == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        solve.run(prob, Z0, checkpoint=ck, resume=False, callback=stop, **kw)
    assert ck.exists()
    again = solve.run(prob, Z0, checkpoint=ck, resume=True, callback=None, **kw)
    assert again["resumed"] and again["resumed_at"] == 2
    assert again["iterations"] == full["iterations"]
    np.testing.assert_allclose(again["Z"], full["Z"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(again["hist_loss"], full["hist_loss"], rtol=1e-12)
    with pytest.raises(ValueError, match="different run"):
        solve.run(prob, Z0, checkpoint=ck, resume=True, callback=None,
                 **{**kw, "fingerprint": "other"})


def test_jacobian_matches_finite_differences(rec):
    path, _ = rec
    r = load_recording(path)
    p0 = preset(**TRUTH)
    prob = idf.Problem(r, p0, [("KT2v",), ("c3v",), ("Jmv", "Jp1v")])
    z = jnp.array([0.1, -0.2, 0.15])
    J = np.asarray(jax.jit(jax.jacfwd(lambda zz: prob.residual(zz, forward=True)))(z))
    # reference: central differences of a much more accurate solve
    tight = idf.Problem(r, p0, prob.groups, rtol=1e-12, atol=1e-14, max_steps=1_000_000)
    f = jax.jit(lambda zz: tight.residual(zz, forward=False))
    h = 1e-5
    for k in range(3):
        e = jnp.zeros(3).at[k].set(h)
        fd = (np.asarray(f(z + e)) - np.asarray(f(z - e))) / (2 * h)
        assert np.linalg.norm(J[:, k] - fd) < 1e-3 * np.linalg.norm(fd), k


def test_structural_sum_reported_unidentifiable():
    J = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    st = idf.covariance(J * 1e4, np.ones(3) * 0.01)
    ident, unid = idf.identifiability(["Jmb+Jp1b", "KT1b"], [("Jmb", "Jp1b"), ("KT1b",)], st, p0=preset())
    assert ident == ["Jmb+Jp1b", "KT1b"]
    assert unid[0]["names"] == ["Jmb", "Jp1b"] and "only as the sum" in unid[0]["reason"]
    # two columns that are the same direction: named together
    J2 = np.array([[1.0, 1.0], [2.0, 2.0 + 1e-9], [0.5, 0.5]]) * 100
    st2 = idf.covariance(J2, np.full(3, 1.0))
    ident2, unid2 = idf.identifiability(["KT1h", "KT2h"], [("KT1h",), ("KT2h",)], st2)
    assert ident2 == [] and sorted(unid2[0]["names"]) == ["KT1h", "KT2h"]


def test_cli_identify_validate(rec, tmp_path, capsys):
    from identification.cli import main

    path, init = rec
    before = path.read_bytes(), sidecar_path(path).read_bytes()
    out = tmp_path / "r.json"
    rc = main(["identify", str(path), "--estimate", EST, "--init", str(init), "--out", str(out),
               "--starts", "1", "--max-iter", "25", "--json", "--plot", str(tmp_path / "fig.png")])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert summary["converged"] and (tmp_path / "fig.png").stat().st_size > 10_000
    rc = main(["validate", str(path), "--params", str(out), "--json"])
    assert rc == 0
    val = json.loads(capsys.readouterr().out)
    assert max(val["rel_err_pct"].values()) < 1e-2
    assert (path.read_bytes(), sidecar_path(path).read_bytes()) == before
