"""The simulated repeats (:func:`identification.repeats.repeat_residuals`) from each repeat's own
run, against replaying every repeat on its own encoders (a second simulation per repeat, the
way a recording is replayed): the time of both and how far apart their residuals and their
bias and spread are.

    python benchmarks/repeats_replay.py [--repeats 64] [--json-out benchmarks/repeats_replay.json]

On a 30 s, 1 kHz recording of a designed experiment at the shipped truth (a short design: its
recording is what matters here) with the drive's PID sampled at 1 ms, 8192-count motor
encoders, the 24 base groups at the truth, with the RK4 steps per sample the replay's rule
picks there and with three times as many (a designed experiment that drives the belts at
their modes can need that many). Each timing is taken after the compilation of the function
it times; both ways draw the same encoder zeros and voltage noise.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from identification.identify import Problem  # noqa: E402
from identification.parametrization import parse_estimate  # noqa: E402
from identification.repeats import BATCH, batched_repeats, linearised_errors, repeat_residuals, repeat_run  # noqa: E402
from identification.replay import closed_loop_fixed  # noqa: E402
from parallel_starts import designed_recording  # noqa: E402
from robotau_jax.params import load_params  # noqa: E402

TRUTH = ROOT / "data" / "robotau_synthetic_01_true_params.json"


def replayed_residuals(prob: Problem, z: np.ndarray, *, n: int, seed: int = 0) -> np.ndarray:
    """The baseline: :func:`repeat_residuals`' repeats (the same draws), each replayed on its
    own readings by a second simulation."""
    run = repeat_run(prob)

    @jax.jit
    @functools.partial(jax.vmap, in_axes=(None, 0, 0))
    def residual(p, offsets, key):
        _, meas, ok = run(p, offsets, key)
        y_r, ok_r = closed_loop_fixed(prob.model, p, dataclasses.replace(prob.setup, measured=meas[:, :3]),
                                      n_sub=prob.n_sub)
        return prob.weighted(y_r, meas[:, prob.idx]), ok & ok_r

    return batched_repeats(residual, prob.params(jnp.asarray(z)), n=n, seed=seed)


def compare(prob: Problem, n: int) -> dict:
    z = np.zeros(prob.P)
    J = prob.jacobian(z)
    out: dict = {"substeps_per_sample": prob.n_sub, "repeats": n}
    res = {}
    for label, fn in (("replayed_s", replayed_residuals), ("own_run_s", repeat_residuals)):
        fn(prob, z, n=BATCH)                                      # compiles
        t = time.perf_counter()
        res[label] = fn(prob, z, n=n)
        out[label] = time.perf_counter() - t
    out["ratio"] = out["replayed_s"] / out["own_run_s"]
    a, b = res["replayed_s"], res["own_run_s"]
    out["max_abs_residual_difference_sigma"] = float(np.max(np.abs(a - b)))
    ea, eb = linearised_errors([a], J), linearised_errors([b], J)
    sd_a, sd_b = np.sqrt(np.diag(ea["cov"])), np.sqrt(np.diag(eb["cov"]))
    # in units of each group's spread: what the σ and the bias correction identify reports would see
    out["max_spread_relative_difference"] = float(np.max(np.abs(sd_b / sd_a - 1.0)))
    out["max_bias_difference_in_spread"] = float(np.max(np.abs(eb["bias"] - ea["bias"]) / sd_a))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=64)
    ap.add_argument("--json-out", default=str(ROOT / "benchmarks" / "repeats_replay.json"))
    a = ap.parse_args(argv)
    res: dict = {"command": "python benchmarks/repeats_replay.py " + " ".join(argv or sys.argv[1:]),
                 "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"}
    truth = load_params(TRUTH)
    rec = designed_recording(truth)
    groups = parse_estimate("unknown")
    prob = Problem(rec, truth, groups)
    res["cases"] = []
    for n_sub in (prob.n_sub, 3 * prob.n_sub):
        c = compare(Problem(rec, truth, groups, n_sub=n_sub), a.repeats)
        res["cases"].append(c)
        print(f"{n_sub} RK4 steps per sample, {a.repeats} repeats: replayed {c['replayed_s']:.1f} s, "
              f"own run {c['own_run_s']:.1f} s (×{c['ratio']:.2f}); residuals within "
              f"{c['max_abs_residual_difference_sigma']:.2g}σ, spread within "
              f"{c['max_spread_relative_difference']:.2g} (relative), bias within "
              f"{c['max_bias_difference_in_spread']:.2g} of the spread", flush=True)
    Path(a.json_out).write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {a.json_out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
