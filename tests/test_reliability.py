"""Bad input and faults: one clear error, never a traceback, never a lost or replaced file.

One test per class of fault; every case fails before any simulation runs, so the file is cheap.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from identification import io, solve

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
TRUTH = DATA / "robotau_synthetic_01_true_params.json"


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def rec(tmp_path):
    """A copy of the shipped recording in a scratch folder: (csv, sidecar)."""
    csv, side = tmp_path / "REC.csv", tmp_path / "REC.json"
    shutil.copy(DATA / "robotau_synthetic_01.csv", csv)
    shutil.copy(DATA / "robotau_synthetic_01.json", side)
    return csv, side


def _fails(run_cli, *argv, match: str):
    rc, obj = run_cli(*argv)
    assert rc == 2, obj
    assert match in obj["error"], obj["error"]
    assert "Traceback" not in obj["error"]
    return obj["error"]


# --- 1. an output over another output or over an input --------------------------------------
def test_outputs_differ_from_each_other_and_from_inputs(run_cli, rec, tmp_path):
    csv, side = rec
    before = {p: _digest(p) for p in (csv, side)}
    _fails(run_cli, "identify", str(csv), "--out", str(tmp_path / "R.png"), "--plot",
           str(tmp_path / "R.png"), match="output files must differ")
    _fails(run_cli, "identify", str(csv), "--out", str(side), match="refusing to overwrite an input")
    link = tmp_path / "link.csv"
    link.symlink_to(csv)
    _fails(run_cli, "simulate", "--input", str(csv), "--out", str(link),
           match="refusing to overwrite an input")
    params = tmp_path / "P.json"
    params.write_text('{"KT2v": 2e4}')
    _fails(run_cli, "sweep", "--params", str(params), "--param", "KT2v=1e4:2e4:2", "--controller",
           "pid-step", "--out", str(params), match="refusing to overwrite an input")
    assert params.read_text() == '{"KT2v": 2e4}'
    assert {p: _digest(p) for p in (csv, side)} == before
    assert not (tmp_path / "R.png").exists()


# --- 2. file-system faults ---------------------------------------------------------------------
def test_file_system_faults_are_one_line(run_cli, rec, tmp_path):
    csv, _ = rec
    _fails(run_cli, "identify", str(tmp_path), "--out", str(tmp_path / "R.json"),
           match="is a directory")
    (tmp_path / "afile").write_text("x")
    _fails(run_cli, "simulate", "--step", "vertical=1", "--out", str(tmp_path / "afile" / "s.csv"),
           match="is a file, not a directory")
    _fails(run_cli, "simulate", "--step", "vertical=1", "--out", str(tmp_path), match="is a directory")
    binary = tmp_path / "bin.csv"
    binary.write_bytes(b"t,u_b\n\xff\xfe\x00\x01")
    _fails(run_cli, "simulate", "--input", str(binary), "--out", str(tmp_path / "s.csv"),
           match=f"{binary}: not a UTF-8")


def test_byte_order_mark_is_accepted(rec):
    from identification.recording import load_recording

    csv, _ = rec
    csv.write_bytes(b"\xef\xbb\xbf" + csv.read_bytes())
    assert load_recording(csv).n > 0


# --- 3. checkpoints ----------------------------------------------------------------------------
class _Line:
    """The smallest problem the shared LM loop accepts: r(z) = A·z − b."""

    def __init__(self):
        self.P, self.m, self._compiled = 2, 6, {}
        self.A = jnp.asarray(np.arange(12.0).reshape(6, 2) + 1.0)
        self.b = jnp.asarray(np.linspace(1.0, 2.0, 6))

    def residual(self, z, *, forward=True, scale=1.0):
        return (self.A @ z - self.b) * scale

    def primal_residual(self, z):
        return self.residual(jnp.asarray(z))


KW = dict(optimizer="lm", max_iter=3, lr=0.05, progress=False,
          callback=None, fingerprint="line")


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04trunc", np.random.default_rng(7).bytes(64)],
                         ids=["empty", "truncated zip", "random bytes"])
def test_corrupt_checkpoint_says_how_to_go_on(tmp_path, content):
    ck = tmp_path / "R.json.ckpt.npz"
    ck.write_bytes(content)
    with pytest.raises(io.DataError, match="checkpoint is unreadable.*without --resume"):
        solve.run(_Line(), np.zeros((1, 2)), checkpoint=ck, resume=True, **KW)


def test_checkpoint_missing_a_key_and_stale_temp_files(tmp_path):
    ck = tmp_path / "R.json.ckpt.npz"
    stale = tmp_path / ".R.json.ckpt.npz.abc123.tmp"
    stale.write_bytes(b"")                                 # left by a run killed mid-write
    io.save_checkpoint(ck, Z=np.zeros((1, 2)))
    assert not stale.exists()
    with pytest.raises(io.DataError, match="incomplete"):
        solve.run(_Line(), np.zeros((1, 2)), checkpoint=ck, resume=True, **KW)


def test_resume_without_checkpoint_says_so(tmp_path, caplog):
    caplog.set_level("INFO", logger="robotau")
    run = solve.run(_Line(), np.zeros((1, 2)), checkpoint=tmp_path / "none.npz", resume=True, **KW)
    assert not run["resumed"]
    assert "no checkpoint" in caplog.text


# --- 4. valid JSON of the wrong shape ----------------------------------------------------------
@pytest.mark.parametrize("key, value, match", [
    ("n_samples", None, "'n_samples' must be an integer"),
    ("columns", 5, "'columns' must be a list"),
    ("voltage_noise_std", float("nan"), "NaN is not a number"),
    ("sample_rate_hz", float("inf"), "Infinity is not a number"),
])
def test_sidecar_of_the_wrong_shape(run_cli, rec, key, value, match):
    csv, side = rec
    meta = json.loads(side.read_text())
    meta[key] = value
    side.write_text(json.dumps(meta))
    msg = _fails(run_cli, "validate", str(csv), "--params", str(TRUTH), match=match)
    assert str(side) in msg


@pytest.mark.parametrize("text, match", [
    ('{"parameters": {"KT2v": {"val": 2e4}}}', "without a 'value'"),
    ('{"KT2v": 1' + "0" * 400 + "}", "beyond the range of a float"),
    ('{"KT2v": NaN}', "not a number in strict JSON"),
])
def test_params_file_of_the_wrong_shape(run_cli, tmp_path, text, match):
    p = tmp_path / "P.json"
    p.write_text(text)
    _fails(run_cli, "simulate", "--step", "vertical=1", "--params", str(p), "--out",
           str(tmp_path / "s.csv"), match=match)


@pytest.mark.parametrize("text, match", [("[1, 2]", "expected a JSON object of gains"),
                                         ('{"gains": {"foo": 1}}', "unknown ['foo']"),
                                         ('{"kp": [1, 2], "ki": 1, "kd": 1}', "has shape [2]")])
def test_gains_of_the_wrong_shape(run_cli, tmp_path, text, match):
    g = tmp_path / "G.json"
    g.write_text(text)
    _fails(run_cli, "track", "--gains", str(g), match=match)


# --- 5. non-finite or non-physical numbers -----------------------------------------------------
@pytest.mark.parametrize("argv, match", [
    (["simulate", "--step", "vertical=1", "--duration", "inf"], "--duration: must be a finite"),
    (["simulate", "--step", "vertical=1", "--rate", "0"], "--rate: must be > 0"),
    (["simulate", "--step", "vertical=nan"], "must be a finite number"),
    (["figure22", "--duration", "-1"], "--duration: must be > 0"),
    (["sweep", "--param", "KT2v=1e4:2e4:2", "--controller", "pid-step", "--t-final", "0"],
     "--t-final: must be > 0"),
    (["sweep", "--param", "KT2v=-2e4:2e4:3", "--controller", "pid-step"], "KT2v"),
    (["sweep", "--param", "Jp4v=0:1e-3:2", "--controller", "pid-step"], "Jp4v"),
    (["identify", "REC.csv", "--spread", "0"], "--spread: must be a factor"),
])
def test_numbers_are_checked_before_the_work(run_cli, tmp_path, argv, match):
    out = ["--out", str(tmp_path / ("f.png" if argv[0] == "figure22" else "o.csv"))]
    _fails(run_cli, *argv, *out, match=match)


# --- 6. options checked up front -------------------------------------------------------------
def test_plot_format_and_metric_checked_before_the_work(run_cli, rec, tmp_path):
    csv, _ = rec
    _fails(run_cli, "identify", str(csv), "--out", str(tmp_path / "R.json"), "--plot",
           str(tmp_path / "R.txt"), match="a figure needs a file suffix")
    _fails(run_cli, "sweep", "--param", "KT2v=1e4:2e4:2", "--controller", "pid-step", "--out",
           str(tmp_path / "s.csv"), "--plot", str(tmp_path / "s.png"), "--metric", "bogus",
           match="not a metric of this sweep")
    assert not (tmp_path / "s.csv").exists()


# --- 7. usage errors with --json -------------------------------------------------------------
@pytest.mark.parametrize("argv", [["fk", "1", "2"], ["simulate", "--bogus"], ["bogus"],
                                  ["poles", "--model", "nope"]])
def test_usage_errors_still_print_one_json_object(run_cli, argv):
    rc, obj = run_cli(*argv)
    assert rc == 2 and obj["error"]


# --- 8. results: strict JSON, the mode a plain open() gives ----------------------------------
def test_results_are_strict_json_with_plain_file_mode(tmp_path):
    path = tmp_path / "R.json"
    io.write_json(path, {"cost": float("nan"), "std": [1.0, float("inf")]})
    assert json.loads(path.read_text()) == {"cost": None, "std": [1.0, None]}
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_compilation_cache_folder_from_the_environment(tmp_path, monkeypatch):
    import jax

    from identification.cli import CACHE_ENV, compilation_cache

    before = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.setenv(CACHE_ENV, "off")
        assert compilation_cache() is None
        blocker = tmp_path / "file"
        blocker.write_text("x")
        monkeypatch.setenv(CACHE_ENV, str(blocker / "cache"))     # under a file: no cache, no error
        assert compilation_cache() is None
        monkeypatch.setenv(CACHE_ENV, str(tmp_path / "c"))
        assert compilation_cache() == tmp_path / "c" and (tmp_path / "c").is_dir()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_ctrl_c_python_drops_in_a_finaliser_stops_the_next_step_of_long_work():
    """Python drops an exception raised in a ``__del__``: the Ctrl-C it carried must still
    stop the loop at its next progress step instead of letting the run go on."""
    import signal

    from identification import progress

    old = signal.getsignal(signal.SIGINT)
    try:
        progress.catch_interrupts()
        handler = signal.getsignal(signal.SIGINT)

        class Finaliser:
            def __del__(self):
                handler(signal.SIGINT, None)          # raises KeyboardInterrupt, dropped

        f = Finaliser()
        del f
        bar = progress.progress_bar(3, "work", enabled=False)
        with pytest.raises(KeyboardInterrupt):
            bar.update(1)
    finally:
        signal.signal(signal.SIGINT, old)
        progress._interrupted = False
    progress.progress_bar(3, "work", enabled=False).update(1)     # without Ctrl-C: no stop
