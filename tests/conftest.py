"""Shared test set-up: float64, ``benchmarks/`` importable, and the in-process CLI runner."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))   # import bench, numpy_model
jax.config.update("jax_enable_x64", True)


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
