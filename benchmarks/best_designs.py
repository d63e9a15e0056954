"""The best experiment for each group the designed experiment leaves short of 2 %: the design
for that group alone (``robotau design --target GROUP``) at the truth, known here, and what
stops it.

    python benchmarks/best_designs.py [--case TRUTH:GROUP ...] [--faster 2]
                                      [--json-out benchmarks/best_designs.json]

TRUTH is ``shipped`` (``data/robotau_synthetic_01_true_params.json``, where the shipped
experiment is designed) or k, the new truth of ``benchmarks/experiment_design.py`` with numpy
seed 100 + k. Each case is designed with that benchmark's options (30 s at 1 kHz, 15 periods,
the sampled PID at 1 ms, 8192-count motor encoders; no simulated repeats), at the case's
truth, for its group alone (the other 23 unknown too). Reported: its Cramér–Rao bound for the
group against the designed experiment's there (read from
``benchmarks/experiment_design_truths.json``), the design's peak reference speeds and simulated
voltages against their limits, and its bound with the duration ×4, encoders 4× finer, ADC noise ÷4 (as
``--limits`` reports them); with ``--faster F`` the same design again with every speed limit
×F. The defaults are the groups short of 2 % at the shipped truth, and the motors' viscous
damping at the three new truths where the identification ends with 19 of 24. A case
``TRUTH:all`` is the design over all 24 groups (``robotau design``'s default criterion) computed
at that truth instead of the shipped one: how many groups the experiment ``design`` makes for
that arm determines, were the arm known; a case ``TRUTH:count`` the design for the most groups
within 2 % (``robotau design --criterion count``) at that truth.

    python benchmarks/best_designs.py --case 1:all --case 4:all --case 9:all --case 10:all \
        --json-out benchmarks/designs_at_truth.json
    python benchmarks/best_designs.py --case 1:count --case 4:count --case 9:count --case 10:count \
        --json-out benchmarks/counts_at_truth.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import experiment_design as E  # noqa: E402  (sets float64 and the import path)
import numpy as np  # noqa: E402

from identification.experiment import TARGET_REL_STD  # noqa: E402
from identification.io import write_json  # noqa: E402
from identification.optimal_design import design  # noqa: E402

DEFAULT_CASES = ("shipped:c2b", "shipped:c2h", "shipped:c2v",
                 "1:cmh+c1h", "1:cmv+c1v", "4:cmh+c1h", "4:cmv+c1v", "9:cmh+c1h", "9:cmv+c1v")
ALL = "all"          # a case TRUTH:all is the D-design over all 24 groups at that truth
COUNT = "count"      # a case TRUTH:count the design for the most groups within 2 % there
TRUTHS_JSON = ROOT / "benchmarks" / "experiment_design_truths.json"


def designed_bound(truth: str, group: str) -> float | None:
    """The designed experiment's bound [%] for the group at that truth, from the ten-truth run."""
    if not TRUTHS_JSON.exists():
        return None
    res = json.loads(TRUTHS_JSON.read_text())
    if truth == "shipped":
        rows = res.get("limits") or {}
    else:
        rows = next((t.get("limits") or {} for t in res["truths"] if t["truth_seed"] == 100 + int(truth)), {})
    row = rows.get(group)
    return None if row is None else row["as designed"]


def all_groups(p, opts, criterion: str = "D") -> dict:
    """The design over all 24 groups (``robotau design``'s default criterion, or ``criterion``)
    computed at ``p`` itself."""
    d = design(p, dataclasses.replace(opts, criterion=criterion), progress=False)
    b = dict(zip(d["names"], (100 * d["after"]).tolist()))
    return {"wall_s": d["wall_s"], "n_within_2pct": sum(v <= 100 * TARGET_REL_STD for v in b.values()),
            "bound_pct_all": b, "integration": d["integration"]}


def one(p, opts, group: str) -> dict:
    o = dataclasses.replace(opts, target=group)
    d = design(p, o, progress=False)
    i = d["names"].index(group)
    f = d["feasibility"]
    return {"wall_s": d["wall_s"], "bound_pct": float(100 * d["after"][i]),
            "start_bound_pct": float(100 * d["before"][i]),
            "max_speed": f["max_speed"], "speed_limit": list(o.max_speed),
            "peak_voltage_fraction": f["peak_voltage_fraction"], "voltage_limit_fraction": o.voltage_fraction,
            "limits": E.limits(p, o, d["experiment"], d["names"], only=[group])[group],
            "bound_pct_all": dict(zip(d["names"], (100 * d["after"]).tolist()))}


def table(res: dict) -> str:
    """The cases as a markdown table: the group's bound [%] in the designed experiment, in the best
    one for it, with the speed limits ×F, and the best one's with each resource changed; its own
    drive's peak reference speed and simulated voltage against their limits."""
    targeted = [c for c in res["cases"] if c["group"] not in (ALL, COUNT)]
    rows = [] if not targeted else ["| truth | group | designed | best for it | groups within 2 % in it | speed limits ×F "
            "| duration ×4 | encoders 4× finer | ADC noise ÷4 | all three | its drive's peak reference speed, voltage |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    fmt = (lambda x: "" if x is None else f"{x:.3g}")
    for c in targeted:
        b, j = c["best"], "bhv".index(c["group"][-1])
        lim = b["limits"]
        fast = c.get("faster")
        n = sum(v <= 100 * TARGET_REL_STD for v in b["bound_pct_all"].values())
        rows.append(f"| {c['truth']} | {c['group']} | {fmt(c['designed_bound_pct'])} | {fmt(b['bound_pct'])} | {n} | "
                    + ("" if fast is None else f"{fmt(fast['bound_pct'])} (×{fast['factor']:g})")
                    + f" | {fmt(lim['duration x4'])} | {fmt(lim['encoders /4'])} | {fmt(lim['voltage noise /4'])} | "
                    f"{fmt(lim['all three'])} | {b['max_speed'][j] / b['speed_limit'][j]:.0%} of its speed limit, "
                    f"{b['peak_voltage_fraction'][j]:.0%} of Umax |")
    for kind, title in ((ALL, "D-design"), (COUNT, "design for the most groups")):
        at_truth = [c for c in res["cases"] if c["group"] == kind]
        if not at_truth:
            continue
        rows += ([""] if rows else []) + [f"| truth | {title} at that truth: groups within 2 % | short of 2 % [%] |",
                                          "|---|---:|---|"]
        rows += [f"| {c['truth']} | {c['best']['n_within_2pct']} | "
                 + ", ".join(f"{n} {fmt(v)}" for n, v in c["best"]["bound_pct_all"].items()
                             if v > 100 * TARGET_REL_STD) + " |" for c in at_truth]
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", action="append", default=None, metavar="TRUTH:GROUP")
    ap.add_argument("--faster", type=float, default=None, metavar="F",
                    help="also design each case with every speed limit x F")
    ap.add_argument("--json-out", default=str(ROOT / "benchmarks" / "best_designs.json"))
    a = ap.parse_args(argv)
    cases = a.case or list(DEFAULT_CASES)
    opts = dataclasses.replace(E.design_options(E.parser().parse_args([])), repeats=0)
    shipped = E.load_params(E.TRUTH)
    res = {"command": "python benchmarks/best_designs.py " + " ".join(argv or sys.argv[1:]),
           "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
           "cases": []}
    for c in cases:
        truth, group = c.split(":", 1)
        p = shipped if truth == "shipped" else E.new_truth(shipped, 100 + int(truth))
        t0 = time.perf_counter()
        entry = {"truth": truth if truth == "shipped" else 100 + int(truth), "group": group}
        if group in (ALL, COUNT):
            entry["best"] = all_groups(p, opts, "D" if group == ALL else COUNT)
            said = (f"the {'D-design' if group == ALL else 'design for the most groups'} at that truth, "
                    f"{entry['best']['n_within_2pct']} groups within 2 %")
        else:
            entry.update(designed_bound_pct=designed_bound(truth, group), best=one(p, opts, group))
            if a.faster:
                fast = dataclasses.replace(opts, max_speed=tuple(a.faster * v for v in opts.max_speed))
                entry["faster"] = {"factor": a.faster, **one(p, fast, group)}
            b = entry["best"]
            said = (f"designed {entry['designed_bound_pct']} %, best for it {b['bound_pct']:.3g} % "
                    f"(speeds {np.round(b['max_speed'], 3).tolist()}, voltage "
                    f"{np.round(b['peak_voltage_fraction'], 3).tolist()})"
                    + (f", speed limits x{a.faster:g}: {entry['faster']['bound_pct']:.3g} %" if a.faster else ""))
        res["cases"].append(entry)
        print(f"{c}: {said}  [{time.perf_counter() - t0:.0f} s]", flush=True)
        write_json(a.json_out, res)
    print(table(res))
    print(f"wrote {a.json_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
