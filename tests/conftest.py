"""Shared test set-up: float64, ``benchmarks/`` importable, and the in-process CLI runner."""

from __future__ import annotations

import atexit
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

# Most of the suite's time is XLA compiling hundreds of small programs that then run a few
# times each; LLVM's optimisation of their machine code costs more than it saves there. The
# level sets how fast the generated code runs, not which operations XLA's graph holds; a
# user's runs keep XLA's default.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402  (after XLA_FLAGS: the backend reads them when it starts)
import pytest  # noqa: E402

from identification.cli import compilation_cache

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))   # import bench, numpy_model
jax.config.update("jax_enable_x64", True)
# the CLI's persistent compilation cache: one per test process (each pytest-xdist worker
# has its own, as JAX writes its entries non-atomically), not the user's, and on from the
# first test, so that tests compiling the same program share it
os.environ["ROBOTAU_CACHE_DIR"] = tempfile.mkdtemp(prefix="robotau-test-cache-")
atexit.register(shutil.rmtree, os.environ["ROBOTAU_CACHE_DIR"], True)
compilation_cache()


@pytest.fixture
def run_cli(capsys):
    """``run_cli(*argv)``: ``robotau ARGV --json`` in-process; its exit status and its one JSON object."""
    from identification.cli import main

    def run(*argv):
        rc = main([*argv, "--json"])
        out = capsys.readouterr().out
        lines = out.strip().splitlines()
        assert len(lines) == 1, out          # exactly one JSON object on stdout
        return rc, json.loads(lines[0])

    return run


@pytest.fixture
def copy_checkpoint_at(monkeypatch):
    """``copy_checkpoint_at(module, ck, at, n)``: every ``module.progress_bar`` copies the
    checkpoint ``ck`` to ``at`` when its bar reaches ``n``, where Ctrl-C would stop the loop
    (each bar's ``update`` is the loop's interruption point); the returned function puts the
    real bar back."""
    def install(module, ck: Path, at: Path, n: int):
        real_bar = module.progress_bar

        def bar_copying_the_checkpoint(*a, **k):
            bar, done = real_bar(*a, **k), []

            def update(m=1):
                done.append(m)
                if sum(done) == n:
                    shutil.copy(ck, at)
            bar.update = update
            return bar

        monkeypatch.setattr(module, "progress_bar", bar_copying_the_checkpoint)
        return lambda: monkeypatch.setattr(module, "progress_bar", real_bar)
    return install
