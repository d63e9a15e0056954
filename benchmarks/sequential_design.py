"""Two experiments in sequence: the designed experiment identified at a new truth, then the
experiment designed at that identification's result for a group it leaves short of 2 %
(``robotau design --params R.json --target GROUP``), recorded at the same truth and identified
from the same start.

    python benchmarks/sequential_design.py [--truth 4] [--target cmh+c1h | --criterion count] [--given]
                                           [--seeds N] [--json-out benchmarks/sequential_design.json]

TRUTH k is the new truth of ``benchmarks/experiment_design.py`` with numpy seed 100 + k; the
first experiment, its recording (noise seed 200 + k) and the start (seed 300 + k, every group
off by a log-uniform factor in [1/3, 3]) are that benchmark's, so its first identification
repeats that benchmark's for truth k. The second experiment is designed with the same options
(30 s at 1 kHz, 15 periods, the sampled PID at 1 ms, 8192-count motor encoders) at the first
identification's estimate, the truth unknown to it, for ``--target`` alone or, with
``--criterion count``, for the most groups within 2 % (``robotau design --criterion count``);
its recording has noise seed 400 + k. ``--given``: the second experiment designed for both
recordings together (``robotau design --given rec1.csv``: the criterion on the first
recording's information at the estimate plus the experiment's).
Reported for each identification: the groups within 2 % relative σ and each one's error
against its truth; the same for both recordings identified together (``robotau identify
rec1.csv rec2.csv``, :func:`identification.joint.identify_joint`, from the same start, and
from the first identification's result, ``--first r1.json``: its time, and its largest change
from the former in σ); and the
Cramér–Rao bound at the truth of the first experiment, the second, and the two together (the
sum of their Fisher matrices: what the joint identification is bounded by). ``--seeds N``: N more recordings of the second experiment
(noise seeds 600 + i), each identified from the truth: their spread against its bound, the
design's simulated repeats and ``identify``'s own σ (``experiment_design.crb_check``).

    python benchmarks/sequential_design.py --report R.json [R.json ...]

prints the runs' results as a markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import experiment_design as E  # noqa: E402  (sets float64 and the import path)
import numpy as np  # noqa: E402

from identification.experiment import TARGET_REL_STD, crb  # noqa: E402
from identification.identify import identify  # noqa: E402
from identification.joint import identify_joint  # noqa: E402
from identification.optimal_design import DesignOptions, design, recorded_information  # noqa: E402
from robotau_jax.params import load_params  # noqa: E402


def identified(csv: Path, p_true, start, names, out: Path) -> dict:
    t0 = time.perf_counter()
    r = identify(csv, estimate="unknown", init=start, out=out, progress=False)
    wall = time.perf_counter() - t0
    return {"identify_wall_s": wall, **E.scored(r, p_true, names)}


def bound_row(names, F) -> dict:
    b = 100 * crb(F)
    return {"n_within_2pct": int(np.sum(b <= 100 * TARGET_REL_STD)),
            "rel_std_pct": dict(zip(names, b.tolist()))}


def worst_reported(s: dict):
    """The groups within 2 % with the largest error in % and in σ: ``(name, row, name, row)``."""
    reported = [(n, g) for n, g in s["groups"].items() if g["rel_std_pct"] <= 100 * TARGET_REL_STD]
    n_pct, g_pct = max(reported, key=lambda ng: abs(ng[1]["error_pct"]))
    n_sig, g_sig = max(reported, key=lambda ng: abs(ng[1]["error_sigma"]))
    return n_pct, g_pct, n_sig, g_sig


def joint_cell(b: dict | None) -> str:
    if b is None:
        return "not run"
    n_pct, g_pct, n_sig, g_sig = worst_reported(b)
    return (f"{b['n_within_2pct']}, {n_pct} {g_pct['error_pct']:+.3g} %, {n_sig} {g_sig['error_sigma']:+.2f}σ, "
            f"{b['identify_wall_s']:.0f} s")


def first_result_cell(b: dict | None) -> str:
    return "not run" if b is None else f"{b['identify_wall_s']:.0f} s, {b['max_abs_change_sigma']:.2g}σ"


def report(paths) -> str:
    """One row per run: each identification's groups within 2 %, the worst error among them
    (in % and in σ) and its time, the groups the second leaves short, and the bound's count at
    the truth for the first, the second and both."""
    rows = ["| truth | second designed for | first: groups within 2 %, identify | second: groups within 2 % "
            "(at the estimate, by the design), identify | worst reported error in the second | short of 2 % "
            "in the second [%] | both together: groups within 2 %, worst error, identify | both from the "
            "first's result: identify, largest change | by the bound at the truth: first, second, both |",
            "|---:|---|---|---|---|---|---|---|---|"]
    for path in paths:
        r = json.loads(Path(path).read_text())
        f, s = r["first"], r["second"]
        at_est = s.get("designed_n_within_2pct_at_estimate")
        n_pct, g_pct, n_sig, g_sig = worst_reported(s)
        short = ", ".join(f"{n} {g['rel_std_pct']:.3g}" for n, g in s["groups"].items()
                          if g["rel_std_pct"] > 100 * TARGET_REL_STD)
        b = r["bound_at_truth"]
        rows.append(f"| {r['truth_seed']} | {r.get('criterion') and 'the most groups' or r['target']}"
                    + (", both together" if r.get("given_first") else "") + " | "
                    f"{f['n_within_2pct']}, {f['identify_wall_s']:.0f} s | {s['n_within_2pct']}"
                    + ("" if at_est is None else f" ({at_est})") + f", {s['identify_wall_s']:.0f} s | "
                    f"{n_pct} {g_pct['error_pct']:+.3g} %, {n_sig} {g_sig['error_sigma']:+.2f}σ | {short} | "
                    f"{joint_cell(r.get('both'))} | {first_result_cell(r.get('both_from_first_result'))} | "
                    f"{b['first']['n_within_2pct']}, "
                    f"{b['second']['n_within_2pct']}, {b['both']['n_within_2pct']} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "--report":
        print(report(argv[1:]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--truth", type=int, default=4)
    ap.add_argument("--target", default="cmh+c1h")
    ap.add_argument("--criterion", choices=("count",), default=None,
                    help="design the second experiment for the most groups within 2 %% instead of --target")
    ap.add_argument("--given", action="store_true",
                    help="design the second experiment for both recordings together (design --given rec1.csv)")
    ap.add_argument("--seeds", type=int, default=0)
    ap.add_argument("--json-out", default=str(ROOT / "benchmarks" / "sequential_design.json"))
    a = ap.parse_args(argv)
    k = a.truth
    # the simulated repeats only predict the designs' spread: not needed here
    opts = dataclasses.replace(E.design_options(E.parser().parse_args([])), repeats=0)
    shipped = load_params(E.TRUTH)
    p_true = E.new_truth(shipped, 100 + k)
    start = E.start_from(p_true, 300 + k)
    tmp = Path(tempfile.mkdtemp(prefix="robotau-sequential-"))
    res = {"command": "python benchmarks/sequential_design.py " + " ".join(argv),
           "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
           "truth_seed": 100 + k}
    second = {"criterion": a.criterion} if a.criterion else {"target": a.target}
    res.update(second, given_first=a.given)

    d1 = design(shipped, opts, progress=True)
    names = d1["names"]
    res["first"] = {"design_wall_s": d1["wall_s"]}
    csv1 = E.record(p_true, d1["experiment"], opts, seed=200 + k, path=tmp / "rec1.csv")
    res["first"].update(identified(csv1, p_true, start, names, tmp / "r1.json"))
    f = res["first"]
    print(f"first: {f['n_within_2pct']}/24 within 2 %, identify {f['identify_wall_s']:.0f} s", flush=True)

    p_first = load_params(tmp / "r1.json")
    given = recorded_information([csv1], p_first) if a.given else None
    d2 = design(p_first, dataclasses.replace(opts, **second), given=given, progress=True)
    at_estimate = 100 * d2["after"]
    res["second"] = {"design_wall_s": d2["wall_s"], "design_integration": d2["integration"]}
    if a.given:
        res["second"]["designed_n_within_2pct_together_at_estimate"] = int(
            np.sum(d2["after_together"] <= TARGET_REL_STD))
    if a.criterion:
        res["second"].update(designed_n_within_2pct_at_estimate=int(np.sum(at_estimate <= 100 * TARGET_REL_STD)),
                             designed_bound_pct_at_estimate=dict(zip(names, at_estimate.tolist())))
    else:
        res["second"]["designed_bound_pct_at_estimate"] = float(at_estimate[names.index(a.target)])
    csv2 = E.record(p_true, d2["experiment"], opts, seed=400 + k, path=tmp / "rec2.csv")
    res["second"].update(identified(csv2, p_true, start, names, tmp / "r2.json"))
    s = res["second"]
    print(f"second: {s['n_within_2pct']}/24 within 2 %, identify {s['identify_wall_s']:.0f} s", flush=True)

    # the sequence as run: the joint fit from the first identification's RESULT.json (first, so
    # that any compilation it leaves cached favours the identification from scratch after it)
    t0 = time.perf_counter()
    rf = identify_joint([csv1, csv2], estimate="unknown", init=start, first=tmp / "r1.json",
                        out=tmp / "both_first.json", progress=False)
    wall_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    rj = identify_joint([csv1, csv2], estimate="unknown", init=start, out=tmp / "both.json", progress=False)
    wall_scratch = time.perf_counter() - t0
    res["both_from_first_result"] = {
        "identify_wall_s": wall_first, "joint_iterations": rf["iterations"],
        "n_within_2pct": E.scored(rf, p_true, names)["n_within_2pct"],
        # against the identification from scratch: the same minimum from the same estimate
        "max_abs_change_sigma": max(abs(rf["groups"][n]["value"] - rj["groups"][n]["value"]) / rj["groups"][n]["std"]
                                    for n in names)}
    res["both"] = {"identify_wall_s": wall_scratch, **E.scored(rj, p_true, names),
                   "joint_iterations": rj["iterations"],
                   "recordings": [{"sigma_hat": x["fit"]["sigma_hat"],
                                   "substeps_per_sample": x["integration"]["substeps_per_sample"]}
                                  for x in rj["recordings"]]}
    b = res["both"]
    print(f"both together: {b['n_within_2pct']}/24 within 2 %, identify {b['identify_wall_s']:.0f} s", flush=True)
    b = res["both_from_first_result"]
    print(f"both together from the first's result: {b['n_within_2pct']}/24 within 2 %, identify "
          f"{b['identify_wall_s']:.0f} s, at most {b['max_abs_change_sigma']:.2g}σ from the above", flush=True)

    F1, F2 = E.fisher(p_true, opts, d1["experiment"]), E.fisher(p_true, opts, d2["experiment"])
    res["bound_at_truth"] = {"first": bound_row(names, F1), "second": bound_row(names, F2),
                             "both": bound_row(names, F1 + F2)}
    print("bound at the truth, groups within 2 %: " + ", ".join(
        f"{n} {r['n_within_2pct']}" for n, r in res["bound_at_truth"].items()), flush=True)
    if a.seeds > 1:
        res["second"]["crb_check"] = E.crb_check(p_true, dataclasses.replace(opts, repeats=DesignOptions().repeats),
                                                 d2["experiment"], names, a.seeds, tmp, first_seed=600)
    shutil.rmtree(tmp)
    out = Path(a.json_out)
    part = out.with_suffix(".json.tmp")
    part.write_text(json.dumps(res, indent=1, default=float) + "\n")
    os.replace(part, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
