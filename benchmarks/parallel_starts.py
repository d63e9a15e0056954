"""A batch of starts as one computation on one thread against split over every core
(:mod:`identification.parallel`), on the shipped recording and on a 30 s, 1 kHz recording of a
designed experiment with a sampled PID (its simulated repeats too, and one start on the whole
recording, whose Jacobian's columns are split).

    python benchmarks/parallel_starts.py [--json-out benchmarks/parallel_starts.json]

Every timing is taken after the compilation of the function it times; the two ways give the
same iterates (``max_difference``, log units). Also: whether a jitted ``jnp.linalg.eigh`` of a
Gauss–Newton matrix, run by two threads at once, finishes (in a subprocess, with a time limit;
the reason :func:`identification.lm.decrement` uses a Cholesky solve).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from identification import parallel, solve  # noqa: E402
from identification.identify import Problem  # noqa: E402
from identification.optimal_design import DesignOptions, design, recording_options  # noqa: E402
from identification.parametrization import parse_estimate, start_points  # noqa: E402
from identification.recording import load_recording, save_recording  # noqa: E402
from identification.repeats import simulated_repeats  # noqa: E402
from identification.synthesis import synthesize  # noqa: E402
from identification.window_starts import head  # noqa: E402
from robotau_jax.params import load_params  # noqa: E402

REC = ROOT / "data" / "robotau_synthetic_01.csv"
TRUTH = ROOT / "data" / "robotau_synthetic_01_true_params.json"


def designed_recording(truth):
    """A 30 s, 1 kHz recording at ``truth`` (noise seed 1) of an experiment designed there
    (a short design: its recording is what matters here), the drive's PID sampled at 1 ms."""
    opts = DesignOptions(duration=30.0, sample_rate=1000.0, controller_period=1e-3, periods=15,
                         iterations=2, repeats=0)
    exp = design(truth, opts, progress=False)["experiment"]
    tmp = Path(tempfile.mkdtemp(prefix="robotau-designed-"))
    cols, meta = synthesize(truth, seed=1, opts=recording_options(opts, exp))
    save_recording(tmp / "rec.csv", cols, meta)
    return load_recording(tmp / "rec.csv")


def with_workers(k: int, fn):
    """``fn()`` with batches split in ``k`` parts."""
    saved = parallel.workers
    parallel.workers = lambda: k
    try:
        return fn()
    finally:
        parallel.workers = saved


def starts(prob: Problem, n: int, iterations: int, cores: int) -> dict:
    """``n`` starts within ×1.5, ``iterations`` LM iterations, one thread against every core."""
    Z0 = start_points(prob.P, n, 1.5, 0)
    kw = dict(optimizer="lm", lr=0.0, checkpoint=None, resume=False, progress=False,
              callback=None, fingerprint="", ftol=0.0, xtol=0.0)
    out, runs = {"starts": n, "iterations": iterations, "samples": prob.rec.n}, {}
    for label, k in (("one_thread_s", 1), ("every_core_s", cores)):
        with_workers(k, lambda: solve.run(prob, Z0, max_iter=1, **kw))       # compiles
        t = time.perf_counter()
        runs[label] = with_workers(k, lambda: solve.run(prob, Z0, max_iter=iterations, **kw))
        out[label] = time.perf_counter() - t
    out["ratio"] = out["one_thread_s"] / out["every_core_s"]
    out["max_difference"] = float(np.max(np.abs(runs["one_thread_s"]["Z"] - runs["every_core_s"]["Z"])))
    return out


def repeats(prob: Problem, n: int, cores: int) -> dict:
    z = np.zeros(prob.P)
    J = prob.jacobian(z)
    out = {"repeats": n, "samples": prob.rec.n}
    res = {}
    for label, k in (("one_thread_s", 1), ("every_core_s", cores)):
        with_workers(k, lambda: simulated_repeats(prob, z, J, n=8))           # compiles
        t = time.perf_counter()
        res[label] = with_workers(k, lambda: simulated_repeats(prob, z, J, n=n))
        out[label] = time.perf_counter() - t
    out["ratio"] = out["one_thread_s"] / out["every_core_s"]
    out["max_difference"] = float(np.max(np.abs(res["one_thread_s"]["cov"] - res["every_core_s"]["cov"])))
    return out


EIGH_ON_TWO_THREADS = """
import jax, jax.numpy as jnp, numpy as np
from concurrent.futures import ThreadPoolExecutor
jax.config.update("jax_enable_x64", True)
A = jnp.asarray(np.random.default_rng(0).normal(size=(3000, 24)))
from identification import lm
H = lambda z: (A * z).T @ (A * z)
f = jax.jit(jax.vmap(lambda z: {op}))
Z = jnp.ones((4, 24))
jax.block_until_ready(f(Z))
with ThreadPoolExecutor(2) as ex:
    [x.result() for x in [ex.submit(lambda: [jax.block_until_ready(f(Z)) for _ in range(20)])
                          for _ in range(2)]]
"""


def eigh_on_two_threads(limit_s: float = 60.0) -> dict:
    """Run :data:`EIGH_ON_TWO_THREADS` in a subprocess with ``jnp.linalg.eigh`` and, for
    comparison, with :func:`identification.lm.decrement`: did each finish within ``limit_s``?"""
    out = {"limit_s": limit_s, "jax": jax.__version__}
    for name, op in (("eigh", "jnp.linalg.eigh(H(z))[0]"), ("lm.decrement", "lm.decrement(jnp.ones(24), H(z))")):
        try:
            subprocess.run([sys.executable, "-c", EIGH_ON_TWO_THREADS.replace("{op}", op)],
                           timeout=limit_s, check=True, capture_output=True, cwd=ROOT)
            out[name] = "finished"
        except subprocess.TimeoutExpired:
            out[name] = f"still running after {limit_s:g} s"
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json-out", default=str(ROOT / "benchmarks" / "parallel_starts.json"))
    a = ap.parse_args(argv)
    cores = parallel.workers()
    res: dict = {"command": "python benchmarks/parallel_starts.py " + " ".join(argv or sys.argv[1:]),
                 "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
                 "cores_used": cores}
    truth = load_params(TRUTH)
    groups = parse_estimate("unknown")
    res["shipped_recording"] = starts(Problem(load_recording(REC), truth, groups), 4, 10, cores)
    print("shipped recording, 4 starts:", res["shipped_recording"], flush=True)
    rec = designed_recording(truth)
    res["window_1khz"] = starts(Problem(head(rec, 0.5), truth, groups), 8, 10, cores)
    print("0.5 s window of the 1 kHz recording, 8 starts:", res["window_1khz"], flush=True)
    # one start: its Jacobian's columns in parts, one per core, against in one computation
    res["one_start_1khz"] = starts(Problem(rec, truth, groups), 1, 5, cores)
    print("the whole 1 kHz recording, one start:", res["one_start_1khz"], flush=True)
    res["repeats_1khz"] = repeats(Problem(rec, truth, groups), 32, cores)
    print("simulated repeats of the 1 kHz recording:", res["repeats_1khz"], flush=True)
    res["eigh_on_two_threads"] = eigh_on_two_threads()
    print("jitted eigh on two threads at once:", res["eigh_on_two_threads"], flush=True)
    Path(a.json_out).write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {a.json_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
