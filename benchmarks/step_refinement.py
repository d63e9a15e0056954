"""Two rules of the fit against each other on designed experiments: the integration's steps
refined by prediction against doubling them, and Levenberg–Marquardt's extension of a step the
model underestimated against none.

    python benchmarks/step_refinement.py [--truths 1 4] [--json-out benchmarks/step_refinement.json]
    python benchmarks/step_refinement.py --compare extension --truths 10   # benchmarks/step_extension.json

The 30 s, 1 kHz experiment of ``benchmarks/experiment_design.py`` (designed at the shipped
truth, the same options), recorded at each of its truths ``--truths`` (indices k: truth seed
100 + k, noise seed 200 + k, start 300 + k, as that benchmark makes them), identified twice,
each time in a fresh process (compilation included, no compilation cache):

``--compare steps`` (the default):

- ``predicted``: as ``identify`` does, the steps after a failed doubling check are the fewest
  that RK4's n⁻⁸ law predicts within half of the check's limit
  (:func:`identification.identify.finer_steps`);
- ``doubled``: the baseline, the steps doubled after every failed check.

``--compare extension``:

- ``extended``: as ``identify`` does, a taken step with ρ ≥ ``lm.RHO_EXTEND`` is doubled while
  that lowers the cost (:mod:`identification.lm`);
- ``unextended``: the baseline, ``lm.EXTEND_MAX = 0``.

Reported per truth: wall time of each and their ratio (baseline over ``identify``'s rule),
iterations, the steps per sample and the doubling checks, and the largest difference between
the two estimates in units of the baseline's σ.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


# the baseline and identify's own rule, per comparison
RULES = {"steps": ("doubled", "predicted"), "extension": ("unextended", "extended")}
JSON_NAME = {"steps": "refinement", "extension": "extension"}


def _identify(rec: str, start: str, rule: str, out: str) -> None:
    """One identification in this (fresh) process, its result and wall time to ``out``."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import identification.identify as ident

    if rule == "doubled":
        ident.finer_steps = lambda n, err: 2 * n
    if rule == "unextended":
        import identification.lm as lm

        lm.EXTEND_MAX = 0
    t0 = time.perf_counter()
    res = ident.identify(rec, estimate="unknown", init=start, n_starts=8, spread=3.0, window_s=0.5,
                         progress=False)
    wall = time.perf_counter() - t0
    Path(out).write_text(json.dumps({
        "wall_s": wall, "iterations": res["iterations"], "integration": res["integration"],
        "groups": {n: {"value": g["value"], "std": g["std"]} for n, g in res["groups"].items()}}))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--compare", choices=sorted(RULES), default="steps")
    ap.add_argument("--truths", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--json-out", default=None,
                    help="default benchmarks/step_refinement.json (steps), benchmarks/step_extension.json (extension)")
    ap.add_argument("--one", nargs=4, metavar=("REC", "START", "RULE", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    a.json_out = a.json_out or str(ROOT / "benchmarks" / f"step_{JSON_NAME[a.compare]}.json")
    if a.one:
        _identify(*a.one)
        return 0

    import jax

    jax.config.update("jax_enable_x64", True)
    from experiment_design import TRUTH, design_options, new_truth, parser, record, start_from

    from identification.optimal_design import design
    from robotau_jax.params import load_params, save_params

    shipped = load_params(TRUTH)
    # that benchmark's default experiment; its simulated repeats are not needed here
    opts = dataclasses.replace(design_options(parser().parse_args([])), repeats=0)
    t0 = time.perf_counter()
    exp = design(shipped, opts, progress=False)["experiment"]
    print(f"design: {time.perf_counter() - t0:.0f} s", flush=True)
    res = {"command": "python benchmarks/step_refinement.py " + " ".join(argv or sys.argv[1:]),
           "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
           "truths": []}
    tmp_dir = tempfile.TemporaryDirectory(prefix="robotau-steps-")
    tmp = Path(tmp_dir.name)
    env = dict(os.environ, ROBOTAU_CACHE_DIR="off")
    for k in a.truths:
        p_true = new_truth(shipped, 100 + k)
        rec = record(p_true, exp, opts, seed=200 + k, path=tmp / f"rec{k}.csv")
        start = tmp / f"start{k}.json"
        save_params(start_from(p_true, 300 + k), start)
        runs = {}
        base_rule, ours = RULES[a.compare]
        for rule in (base_rule, ours):
            out = tmp / f"{rule}{k}.json"
            subprocess.run([sys.executable, __file__, "--one", str(rec), str(start), rule, str(out)],
                           check=True, env=env)
            runs[rule] = json.loads(out.read_text())
        d, p = runs[base_rule], runs[ours]
        shift = max(abs(p["groups"][n]["value"] - g["value"]) / g["std"]
                    for n, g in d["groups"].items() if g["std"])
        entry = {"truth_seed": 100 + k, "ratio": d["wall_s"] / p["wall_s"],
                 "max_estimate_difference_sigma": shift}
        for rule, r in runs.items():
            entry[rule] = {"wall_s": r["wall_s"], "iterations": r["iterations"],
                           "substeps_per_sample": r["integration"]["substeps_per_sample"],
                           "step_doubling": r["integration"]["step_doubling"]}
        res["truths"].append(entry)
        print(f"truth {100 + k}: " + ", ".join(
            f"{rule} {r['wall_s']:.0f} s ({r['integration']['substeps_per_sample']} steps, {r['iterations']} iterations)"
            for rule, r in runs.items()) + f": {entry['ratio']:.2f}x; estimates within {shift:.2f} sigma", flush=True)
    Path(a.json_out).write_text(json.dumps(res, indent=1) + "\n")
    tmp_dir.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
