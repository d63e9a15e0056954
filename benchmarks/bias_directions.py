"""How far along the fit's weak directions the quantization bias should be removed.

    python benchmarks/bias_directions.py [--truths 11 0] [--seeds 8] [--caps 0.1 0.3]
                                         [--json-out benchmarks/bias_directions.json]

The designed experiment of ``benchmarks/experiment_design.py`` (30 s at 1 kHz, the sampled PID
on 8192-count motor encoders, designed at the shipped truth) is recorded ``--seeds`` times at
each truth k (numpy seed 100 + k, as that benchmark draws it; noise seeds 600, 601, …), and
each recording is fitted from its truth (one start, no window, ``identify --repeats 0``: the
fit's own minimum). At the minimum the 64 simulated repeats that ``identify`` uses
(:mod:`identification.repeats`) give the estimator's bias; it is removed along the fit's
directions (right singular vectors of J) whose σ is at most each ``--caps`` value
(:func:`identification.repeats.corrected`, ``directions_std``). Reported per cap: for every
group whose σ is within 30 %, the mean and the root mean square of the estimates' error in σ
over the seeds (an unbiased estimator with a right σ: mean 0 ± 1/√seeds, RMS 1), and the
standard deviation of the log estimates over the seeds against the reported σ.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import experiment_design as E  # noqa: E402  (sets float64 and the import path)
import numpy as np  # noqa: E402

from identification.identify import Problem, identify  # noqa: E402
from identification.io import write_json  # noqa: E402
from identification.optimal_design import design  # noqa: E402
from identification.parametrization import parse_estimate  # noqa: E402
from identification.recording import load_recording  # noqa: E402
from identification.repeats import corrected, simulated_repeats  # noqa: E402
from identification.statistics import covariance  # noqa: E402

WEAK = 0.3          # the groups summarised: relative σ within 30 %


def one_seed(p_true, csv: Path, caps) -> dict:
    """The fit of ``csv`` from the truth and its estimate for every cap, in log units against
    the truth."""
    t0 = time.perf_counter()
    out = identify(csv, estimate="unknown", init=p_true, n_starts=1, window_s=None, progress=False, repeats=0)
    names = list(out["groups"])
    truth = E.group_values(p_true)
    z = np.log(np.array([out["groups"][n]["value"] for n in names]) / truth)
    prob = Problem(load_recording(csv), p_true, parse_estimate("unknown"),
                   n_sub=out["integration"]["substeps_per_sample"])
    assert list(prob.names) == names
    J = np.asarray(prob.jacobian(z))
    st = covariance(J, np.asarray(prob.primal_residual(z)))
    rep = simulated_repeats(prob, z, J)
    std = corrected(z, st, rep)[1]
    dir_std = math.sqrt(st["sigma2"]) / st["s"]
    return {"wall_s": time.perf_counter() - t0, "names": names, "fitted": z.tolist(), "std": std.tolist(),
            "corrected": {str(c): corrected(z, st, rep, directions_std=c)[0].tolist() for c in caps},
            "direction_std": dir_std.tolist(), "bias_along": (st["Vt"] @ rep["bias"]).tolist()}


def summary(runs: list[dict], caps) -> dict:
    """Per cap (and the fit's minimum, ``fitted``): over the seeds, every group's mean and RMS
    error in σ, and the spread of its log estimates over its mean σ."""
    names = runs[0]["names"]
    std = np.array([r["std"] for r in runs])
    weak = np.mean(std, axis=0) <= WEAK
    out = {}
    for key in ["fitted"] + [str(c) for c in caps]:
        z = np.array([r["fitted"] if key == "fitted" else r["corrected"][key] for r in runs])
        e = z / std
        out[key] = {n: {"mean_error_sigma": float(np.mean(e[:, i])), "rms_error_sigma": float(np.sqrt(np.mean(e[:, i] ** 2))),
                        "spread_over_std": float(np.std(z[:, i], ddof=1) / np.mean(std[:, i])) if len(runs) > 1 else None,
                        "mean_error_pct": float(100 * np.mean(np.expm1(z[:, i]))), "std_pct": float(100 * np.mean(std[:, i]))}
                    for i, n in enumerate(names) if weak[i]}
    return out


def report(res: dict) -> str:
    """A result's summary as a markdown table: per truth and group (relative σ within 30 %, above
    0.5 %), the mean and RMS error in σ over the seeds at the fit's minimum and for every cap."""
    out = []
    for t, e in res["truths"].items():
        sm = e["summary"]
        keys = list(sm)
        out.append(f"truth seed {t}, {len(e['runs'])} noise seeds: mean / RMS error over the seeds, in σ")
        out.append("")
        out.append("| group | σ [%] | " + " | ".join("minimum" if k == "fitted" else f"removed to {float(k):.0%}"
                                                       for k in keys) + " |")
        out.append("|---|---:|" + "---:|" * len(keys))
        for n, v in sm["fitted"].items():
            if v["std_pct"] > 0.5:
                out.append(f"| {n} | {v['std_pct']:.3g} | " + " | ".join(
                    f"{sm[k][n]['mean_error_sigma']:+.2f} / {sm[k][n]['rms_error_sigma']:.2f}" for k in keys) + " |")
        out.append("")
    rows = [(e["summary"], n) for e in res["truths"].values() for n, v in e["summary"]["fitted"].items()
            if v["std_pct"] > 0.5]
    keys = list(rows[0][0]) if rows else []
    out.append("Pooled over those rows (root mean square of the RMS errors): " + ", ".join(
        ("the minimum" if k == "fitted" else f"removed to {float(k):.0%}")
        + f" {math.sqrt(sum(sm[k][n]['rms_error_sigma'] ** 2 for sm, n in rows) / len(rows)):.2f}σ"
        for k in keys) + ".")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--truths", type=int, nargs="+", default=[11, 0], metavar="K")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--caps", type=float, nargs="+", default=[0.1, 0.3])
    ap.add_argument("--json-out", default=str(ROOT / "benchmarks" / "bias_directions.json"))
    ap.add_argument("--report", default=None, metavar="JSON", help="print a result's summary as markdown, and stop")
    a = ap.parse_args(argv)
    if a.report:
        print(report(json.loads(Path(a.report).read_text())))
        return 0
    res: dict = {"command": "python benchmarks/bias_directions.py " + " ".join(argv or sys.argv[1:]),
                 "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores", "truths": {}}
    opts = E.design_options(E.parser().parse_args([]))
    d = design(E.load_params(E.TRUTH), opts, progress=False)
    res["design_wall_s"] = d["wall_s"]
    print(f"design: {d['wall_s']:.0f} s", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="robotau-bias-"))
    for k in a.truths:
        p_true = E.new_truth(E.load_params(E.TRUTH), 100 + k)
        runs = []
        for s in range(a.seeds):
            csv = E.record(p_true, d["experiment"], opts, seed=600 + s, path=tmp / f"rec{k}_{s}.csv")
            runs.append(one_seed(p_true, csv, a.caps))
            r = runs[-1]
            show = [i for i, n in enumerate(r["names"]) if r["std"][i] <= WEAK and r["std"][i] > 0.005]
            print(f"truth {100 + k} seed {s} ({r['wall_s']:.0f} s): " + "  ".join(
                f"{r['names'][i]} {r['fitted'][i] / r['std'][i]:+.1f}σ→"
                + "/".join(f"{r['corrected'][str(c)][i] / r['std'][i]:+.1f}" for c in a.caps) for i in show), flush=True)
            res["truths"][str(100 + k)] = {"runs": runs, "summary": summary(runs, a.caps) if len(runs) > 1 else None}
            write_json(Path(a.json_out), res)
        for key, rows in res["truths"][str(100 + k)]["summary"].items():
            print(f"truth {100 + k}, {key}: " + "  ".join(
                f"{n} mean {v['mean_error_sigma']:+.2f}σ rms {v['rms_error_sigma']:.2f}" for n, v in rows.items()
                if v["std_pct"] > 0.5), flush=True)
    print(f"wrote {a.json_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
