"""Parameter sweeps: the table, the batched evaluation, failures, sharding, the NumPy baseline."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

import bench
import numpy_model
from identification import sweep as S
from robotau_jax import preset
from robotau_jax.models import Lagrange

ROOT = Path(__file__).resolve().parents[1]
MODEL = Lagrange()
TS = np.linspace(0.0, 0.3, 31)


# --- the parameter table ----------------------------------------------------------------------
def test_parse_param():
    s = S.parse_param("KT2v=1e4:4e4:5")
    assert (s.name, s.lo, s.hi, s.n) == ("KT2v", 1e4, 4e4, 5)
    assert S.parse_param(" c3v = 0.1 : 1 ", need_n=False).n is None


@pytest.mark.parametrize("text, match", [
    ("KT2z=1:2:3", "unknown parameter 'KT2z'.*Valid names: Jmb"),
    ("KT2v=1:2", "missing N"),
    ("KT2v", "expected NAME=LO:HI:N"),
    ("KT2v=a:2:3", "must be numbers"),
    ("KT2v=3:2:3", "above HI"),
    ("KT2v=1:2:0", "at least 1"),
    ("KT2v=1:2:x", "must be an integer"),
    ("KT2v=1:2:1", "N = 1 needs LO == HI"),
])
def test_parse_param_errors(text, match):
    with pytest.raises(ValueError, match=match):
        S.parse_param(text)


def test_grid_and_samples():
    specs = [S.parse_param("KT2v=1e4:4e4:3"), S.parse_param("c3v=0.1:10:2")]
    g = S.grid(specs, log=True)
    assert g["KT2v"].tolist() == pytest.approx([1e4, 1e4, 2e4, 2e4, 4e4, 4e4])
    assert g["c3v"].tolist() == pytest.approx([0.1, 10] * 3)
    assert S.grid(specs)["KT2v"].tolist() == pytest.approx([1e4, 1e4, 2.5e4, 2.5e4, 4e4, 4e4])
    d = S.random_samples(specs, 500, log=True, seed=3)
    assert d["c3v"].min() >= 0.1 and d["c3v"].max() <= 10 and len(d["KT2v"]) == 500
    assert np.mean(d["c3v"] < 1.0) == pytest.approx(0.5, abs=0.08)     # log-uniform
    with pytest.raises(ValueError, match="LO > 0"):
        S.grid([S.parse_param("c3v=0:1:3")], log=True)
    with pytest.raises(ValueError, match="more than once"):
        S.grid([specs[0], specs[0]])
    with pytest.raises(ValueError, match="at least one"):
        S.grid([])
    bp = S.stack_params(preset(), g)
    assert np.asarray(bp.KT2v).shape == (6,) and np.all(np.asarray(bp.Jmb) == preset().Jmb)


# --- batched evaluation -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def step_case():
    """A closed-loop PID step (0.3 s) on 3 members, the middle one diverging."""
    fn = S.pid_step_member(MODEL, TS, "vertical", 0.01, max_steps=4000)
    p = preset()
    values = {"KT2v": np.array([1e4, -1e8, 3e4]), "c3v": np.array([0.3, 0.5, 0.8])}
    batched = S.stack_params(p, values)
    res = S.evaluate(fn, batched, chunk_size=2)          # two chunks, the last one padded
    single = jax.jit(fn)
    alone = [jax.tree.map(np.asarray, single(S.member(batched, k))) for k in (0, 2)]
    return res, alone


def test_batch_equals_loop(step_case):
    res, alone = step_case
    for k, a in zip((0, 2), alone):
        assert res["ok"][k] == 1
        for name in ("ise", "overshoot_pct", "steady_state_error", "peak_voltage"):
            np.testing.assert_allclose(res[name][k], a[name], rtol=1e-9, atol=1e-15)
        assert res["num_steps"][k] == a["num_steps"]
    assert np.isfinite(res["ise"][[0, 2]]).all()


def test_diverging_member_is_marked(step_case):
    res, _ = step_case
    assert res["ok"].tolist() == [1, 0, 1]
    assert np.isnan(res["ise"][1]) and np.isnan(res["peak_voltage"][1])
    assert np.isfinite(res["ise"][0]) and np.isfinite(res["ise"][2])


def test_an_interrupted_sweep_resumes_to_the_same_table(tmp_path):
    """Ctrl-C after two of three chunks keeps their members in the checkpoint; resumed, only the
    last chunk is computed and the table is the one a sweep run through gives; a checkpoint of
    another sweep, or one that cannot be read, is refused naming it."""
    from identification.io import DataError

    fn = S.pid_step_member(MODEL, TS, "vertical", 0.01, max_steps=4000)
    values = {"KT2v": np.linspace(1e4, 5e4, 5), "c3v": np.linspace(0.3, 0.8, 5)}
    batched = S.stack_params(preset(), values)
    compiled = S.batched_function(fn, S.make_mesh())
    kw = dict(chunk_size=2, compiled=compiled)
    whole = S.evaluate(fn, batched, **kw)
    ck = tmp_path / "w.csv.ckpt.npz"

    def ctrl_c_after_two_chunks(done, total):
        if done >= 4:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        S.evaluate(fn, batched, checkpoint=ck, fingerprint="f", progress=ctrl_c_after_two_chunks, **kw)
    assert int(np.load(ck)["done"]) == 4
    seen: list[int] = []
    again = S.evaluate(fn, batched, checkpoint=ck, resume=True, fingerprint="f",
                       progress=lambda done, total: seen.append(done), **kw)
    assert seen == [4, 5]                   # the members held, then the last chunk only
    assert set(again) == set(whole)
    for k in whole:
        np.testing.assert_array_equal(again[k], whole[k], err_msg=k)
    with pytest.raises(ValueError, match="w.csv.ckpt.npz: checkpoint belongs to a different sweep"):
        S.evaluate(fn, batched, checkpoint=ck, resume=True, fingerprint="g", **kw)
    ck.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="w.csv.ckpt.npz: the checkpoint is unreadable"):
        S.evaluate(fn, batched, checkpoint=ck, resume=True, fingerprint="f", **kw)


def test_two_devices_equal_one():
    script = textwrap.dedent("""
        import json, numpy as np, jax
        jax.config.update("jax_enable_x64", True)
        from identification import sweep as S
        from robotau_jax import preset
        from robotau_jax.models import Lagrange
        assert jax.device_count() == 2, jax.devices()
        fn = S.voltage_step_member(Lagrange(), np.linspace(0, 0.2, 21), "h", 5.0, max_steps=4000)
        bp = S.stack_params(preset(), {"KT2h": np.array([1e4, 2e4, 4e4]), "c3h": np.array([0.2, 0.5, 1.0])})
        two = S.evaluate(fn, bp, chunk_size=4)               # 3 members padded to 4 over 2 devices
        one = S.evaluate(fn, bp, chunk_size=4, devices=jax.devices()[:1])
        print(json.dumps({k: [two[k].tolist(), one[k].tolist()] for k in two}))
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["ok"][0] == [1, 1, 1]
    for k, (two, one) in res.items():
        np.testing.assert_allclose(two, one, rtol=1e-10, atol=1e-14, err_msg=k)


# --- the benchmark's baseline -----------------------------------------------------------------
def test_numpy_rhs_equals_jax_rhs():
    assert numpy_model.rhs_check(MODEL, preset()) < 1e-9
    p = preset(KT2v=3e4, c2h=0.2, KT1b=5e3)
    assert numpy_model.rhs_check(MODEL, p, n=5, seed=7) < 1e-9


def test_scipy_and_batch_give_same_trajectories():
    ts = np.linspace(0.0, 0.5, 51)
    vals = bench.parameter_sets(2, seed=5)
    bp = jax.tree.map(np.asarray, S.stack_params(preset(), vals))
    links, ok, _ = jax.jit(lambda b: bench.solve_batch(MODEL, b, ts))(bp)
    assert np.asarray(ok).all()
    for k in range(2):
        q, _ = numpy_model.scipy_solve(S.member(bp, k), ts, "LSODA")
        np.testing.assert_allclose(np.asarray(links)[k], q, atol=2e-6)


# --- the command line -------------------------------------------------------------------------
def _robotau(*args):
    return subprocess.run([sys.executable, "-m", "identification.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=180)


def test_cli_sweep_heatmap(tmp_path):
    out, png = tmp_path / "s.csv", tmp_path / "s.png"
    r = _robotau("sweep", "--param", "KT2v=1e4:4e4:2", "--param", "c3v=0.2:1:2", "--log",
                 "--controller", "pid-step", "--ref", "z=0.005", "--t-final", "0.2",
                 "--rate", "200", "--out", str(out), "--plot", str(png), "--json", "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    info = json.loads(r.stdout)
    assert info["members"] == 4 and info["failed"] == 0
    import csv

    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 4 and {"index", "KT2v", "c3v", "ise", "ok", "num_steps"} <= set(rows[0])
    assert [float(r["ok"]) for r in rows] == [1, 1, 1, 1]
    assert all(np.isfinite(float(r["ise"])) for r in rows)
    assert png.stat().st_size > 1000
    assert not Path(str(out) + ".ckpt.npz").exists()        # the finished sweep's checkpoint is gone


def test_cli_errors(tmp_path):
    r = _robotau("sweep", "--param", "nope=1:2:3", "--step", "v=1", "--out",
                 str(tmp_path / "x.csv"), "--json")
    assert r.returncode == 2
    assert "unknown parameter 'nope'" in json.loads(r.stdout)["error"]
    r = _robotau("sweep", "--param", "KT2v=1:2:2", "--step", "q=1", "--out", str(tmp_path / "x.csv"))
    assert r.returncode == 2 and "unknown joint" in r.stderr


def test_two_processes_over_loopback_equal_one(tmp_path):
    """The multi-host path (jax.distributed over 127.0.0.1): two processes, one CPU device each,
    give the table one process gives; the worker prints one JSON object too."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = ["sweep", "--param", "KT2h=1e4:2e4:2", "--step", "h=5", "--t-final", "0.2", "--rate",
            "100", "--json", "--no-progress"]
    cmd = [sys.executable, "-m", "identification.cli"]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen(cmd + argv + ["--out", str(tmp_path / "two.csv"), "--coordinator",
                                            f"127.0.0.1:{port}", "--num-processes", "2",
                                            "--process-id", str(i)],
                              cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
        assert len(out.strip().splitlines()) == 1
    one = subprocess.run(cmd + argv + ["--out", str(tmp_path / "one.csv")], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-2000:]
    assert json.loads(outs[0][0])["devices"] == 2
    two = np.genfromtxt(tmp_path / "two.csv", delimiter=",", names=True)
    ref = np.genfromtxt(tmp_path / "one.csv", delimiter=",", names=True)
    for name in ref.dtype.names:
        np.testing.assert_allclose(two[name], ref[name], rtol=1e-10, atol=1e-14, err_msg=name)


def test_a_grid_too_large_to_evaluate_is_refused_naming_its_parameters():
    specs = [S.parse_param("KT2v=1e4:2e4:100000"), S.parse_param("KT1h=1e4:2e4:100")]
    with pytest.raises(ValueError, match=r"KT2v 100000 × KT1h 100\) has 1e\+07 parameter sets"):
        S.grid(specs)
    assert S.batch_size(S.grid([S.parse_param("KT2v=1e4:2e4:3")])) == 3
