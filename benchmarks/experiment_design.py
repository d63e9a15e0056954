"""Design → record → identify on truths the design never saw, and the Cramér–Rao bound against
the spread of estimates over noise seeds.

    python benchmarks/experiment_design.py [--duration 30] [--rate 1000] [--truths 2] [--seeds 10]
                                           [--json-out benchmarks/experiment_design.json]

1. ``robotau design``'s computation (:func:`identification.experiment.design`) at the shipped
   truth (``data/robotau_synthetic_01_true_params.json``): the experiment, timed.
2. For each of ``--truths`` new truths (all 33 unknowns of the shipped truth multiplied by
   log-uniform factors in [0.5, 2], numpy seed 100 + k, k from ``--first-truth``): a recording of that experiment with a
   sampled-data PID at the sample rate on quantized encoders (``record --excitation``,
   ``--controller-period 1/rate``), identified by ``identify`` from a start whose 24 groups are
   off by log-uniform factors in [1/3, 3] (``--starts``, ``--spread``, ``--window``; timed).
   Reported: the groups within 2 % relative σ, each one's error against its truth in % and in
   σ.
3. For the first truth: ``--seeds`` recordings differing only in the noise seed, each
   identified from the truth; the standard deviation of the estimates of every identifiable
   group against its Cramér–Rao bound at that truth (the ratio should lie in [1/1.5, 1.5]);
   with 20 seeds or more, the same check on each disjoint ten of them too.

``--periodic`` runs the same with the designed reference's drift removed, the baseline for what
the drift does to the simulated repeats' spread.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from identification.experiment import TARGET_REL_STD, crb, save_experiment  # noqa: E402
from identification.optimal_design import (DesignOptions, _Design, design, predicted_spread,  # noqa: E402
                                            recording_options)
from identification.identify import identify  # noqa: E402
from identification.parametrization import BASE_GROUPS_UNKNOWN  # noqa: E402
from identification.recording import save_recording  # noqa: E402
from identification.statistics import REL_STD_MAX  # noqa: E402
from identification.synthesis import RecordOptions, synthesize  # noqa: E402
from robotau_jax.params import UNKNOWN_NAMES, load_params  # noqa: E402

TRUTH = ROOT / "data" / "robotau_synthetic_01_true_params.json"


def new_truth(base, seed: int):
    rng = np.random.default_rng(seed)
    f = np.exp(rng.uniform(math.log(0.5), math.log(2.0), len(UNKNOWN_NAMES)))
    return base.replace(**{n: getattr(base, n) * fk for n, fk in zip(UNKNOWN_NAMES, f)})


def group_values(p) -> np.ndarray:
    return np.array([sum(float(getattr(p, n)) for n in g) for g in BASE_GROUPS_UNKNOWN])


def start_from(p, seed: int):
    rng = np.random.default_rng(seed)
    f = np.exp(rng.uniform(-math.log(3.0), math.log(3.0), len(BASE_GROUPS_UNKNOWN)))
    return p.replace(**{n: getattr(p, n) * fk for g, fk in zip(BASE_GROUPS_UNKNOWN, f) for n in g})


def scored(out: dict, p_true, names) -> dict:
    """An identification result (``identify``'s dict) against the truth: every group's σ, its
    error in % and in σ; the groups within 2 % relative σ, the worst error among them."""
    truth_g = group_values(p_true)
    rows = {}
    for i, n in enumerate(names):
        g = out["groups"][n]
        rows[n] = {"rel_std_pct": g["rel_std_pct"], "error_pct": 100 * (g["value"] / truth_g[i] - 1),
                   "error_sigma": (g["value"] - truth_g[i]) / g["std"] if g["std"] else None,
                   "gauss_newton_rel_std_pct": g.get("gauss_newton_rel_std_pct"),
                   "fitted_error_pct": 100 * (g.get("fitted", g["value"]) / truth_g[i] - 1)}
    ident = [n for n in names if rows[n]["rel_std_pct"] is not None
             and rows[n]["rel_std_pct"] <= 100 * TARGET_REL_STD]
    return {"iterations": out["iterations"], "converged": out["converged"], "sigma_hat": out["fit"]["sigma_hat"],
            "warnings": out["warnings"], "uncertainty": out["uncertainty"],
            "drives": out["fit"].get("drives"),
            "window_redrawn": (out.get("window_start") or {}).get("redrawn"),
            "integration": out.get("integration"),
            "within_2pct": ident, "n_within_2pct": len(ident),
            "worst_error_pct": max(abs(rows[n]["error_pct"]) for n in ident) if ident else None,
            "worst_error_sigma": max(abs(rows[n]["error_sigma"]) for n in ident) if ident else None,
            "groups": rows}


def record(p, exp, opts: DesignOptions, seed: int, path: Path):
    cols, meta = synthesize(p, seed=seed, opts=recording_options(opts, exp))
    save_recording(path, cols, meta)
    return path


def _whole(p, opts: DesignOptions, exp):
    """The design's model over the whole recorded experiment at ``p`` (its integration steps
    checked as the design checks them), the experiment's design variables as its Fisher
    functions take them, and its Fisher matrix."""
    import jax.numpy as jnp

    dd = _Design(p, opts, np.arange(int(round(opts.duration * opts.sample_rate)) + 1) / opts.sample_rate)
    v = None if exp.voltage is None else jnp.log(jnp.asarray(exp.voltage.amplitudes))
    x = (jnp.asarray(exp.reference.a), jnp.asarray(exp.reference.b), v)
    F, _, _ = dd.check_steps(*x)          # at the integration steps the design's bound takes
    return dd, x, F


def fisher(p, opts: DesignOptions, exp) -> np.ndarray:
    """The whole experiment's Fisher matrix in the log groups at ``p``."""
    return _whole(p, opts, exp)[2]


def limits(p, opts: DesignOptions, exp, names, only=None) -> dict:
    """The Cramér–Rao relative σ [%] of the groups the designed experiment leaves above 2 %, at
    the design point, as recorded and with one resource changed: the duration ×4 (the
    information of a periodic experiment grows with its periods), encoders 4× finer (motor and
    link; the controller's quantization jitter shrinks with them), ADC noise on the voltages
    ÷4. From the Fisher matrix split by signal (identification.optimal_design._Design.fisher_blocks).
    ``only``: these groups' rows, whatever their bound."""
    from identification.recording import OUTPUTS, U_COLS

    dd, x, _ = _whole(p, opts, exp)
    B = np.asarray(jax.jit(dd.fisher_blocks)(*x))
    sig = np.asarray(dd.sigma)
    adc = opts.record.voltage_noise_std
    jitter = np.array([max(sig[OUTPUTS.index(c)] ** 2 - adc ** 2, 0.0) for c in U_COLS])
    is_u = np.array([c in U_COLS for c in OUTPUTS])

    def bound(enc=1.0, adc_f=1.0):
        new = sig.copy()
        new[~is_u] = sig[~is_u] / enc
        new[is_u] = np.sqrt((adc * adc_f) ** 2 + jitter / enc ** 2)
        return crb(np.einsum("s,sij->ij", (sig / new) ** 2, B))

    base = bound()
    cases = {"as designed": base, "duration x4": base / 2.0, "encoders /4": bound(enc=4.0),
             "voltage noise /4": bound(adc_f=0.25), "all three": bound(enc=4.0, adc_f=0.25) / 2.0}
    return {n: {k: float(100 * c[i]) for k, c in cases.items()}
            for i, n in enumerate(names) if (base[i] > TARGET_REL_STD if only is None else n in only)}


def description_error(tmp: Path, seed: int = 3) -> dict:
    """σ̂ at the true parameters of a 6 s, 1 kHz recording of the shipped truth made with a
    sampled-data PID (record's random trajectory, no added voltage), replayed as the sidecar
    describes it (sampled: the controller on the recorded encoders), as sampled but with the
    controller on the model's (unquantized) encoders, and as if the PID had been continuous."""
    from identification.identify import Problem
    from identification.parametrization import parse_estimate
    from identification.recording import load_recording

    p = load_params(TRUTH)
    cols, meta = synthesize(p, seed=seed, opts=RecordOptions(duration=6.0, sample_rate=1000.0,
                                                             candidates=0, controller_period=1e-3))
    save_recording(tmp / "sampled.csv", cols, meta)
    cont = json.loads(json.dumps(meta))
    for k in ("sample_period_s", "delay_samples"):
        cont["controller"].pop(k)
    cont["controller"]["velocity"] = "exact"
    save_recording(tmp / "continuous.csv", cols, cont)
    out = {}
    for name, csv, recorded in (("sampled", "sampled", None), ("sampled, model's encoders", "sampled", False),
                                ("continuous", "continuous", None)):
        prob = Problem(load_recording(tmp / f"{csv}.csv"), p, parse_estimate("unknown"),
                       measured_feedback=recorded)
        r = np.asarray(prob.primal_residual(np.zeros(prob.P))).reshape(-1, len(prob.signals))
        out[name] = {"sigma_hat_at_truth": float(np.sqrt(np.mean(r ** 2))),
                     "per_signal": dict(zip(prob.signals, np.sqrt(np.mean(r ** 2, axis=0)).tolist()))}
    return out


WORDS = {2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven", 8: "eight", 9: "nine", 10: "ten"}


def _limits_table(rows: dict) -> list[str]:
    out = ["  | group | as designed | duration ×4 | encoders 4× finer | ADC noise ÷4 | all three |",
           "  |---|---:|---:|---:|---:|---:|"]
    # the columns in the order limits() makes them
    return out + [f"  | {n} | " + " | ".join(f"{x:.3g}" for x in r.values()) + " |" for n, r in rows.items()]


def truth_report(e: dict) -> str:
    """One truth's run of the result (``--truths``) as the docs' markdown bullet."""
    g = e["groups"]
    ident = e["within_2pct"]
    u = e["uncertainty"]
    s = (f"- truth seed {e['truth_seed']}: {e['identify_wall_s']:.0f} s in all ({e['iterations']} iterations "
         f"on the whole recording after the window and the first seconds), σ̂ = {e['sigma_hat']:.3f}, "
         + ("each drive's signals " + ", ".join(f"{d} {v['excess_sd']:+.1f}" for d, v in e["drives"].items())
            + " standard deviations from their noise, " if e.get("drives") else "")
         + ("no warning" if not e["warnings"] else "warnings: " + "; ".join(e["warnings"])))
    if u.get("method") == "simulated repeats":
        s += (f"; σ from {u['repeats']} simulated repeats ({u['wall_s']:.0f} s; up to "
              f"{u['max_std_over_gauss_newton']:.2f}× the Gauss–Newton σ, the quantization's bias removed: up to "
              f"{u['max_bias_in_gauss_newton_sigma']:.2f} Gauss–Newton σ)")
    belts = [n for n in ("KT1b", "KT1h", "KT1v") if n in g]
    s += f"; **{e['n_within_2pct']} of 24 groups** with σ below 2 %"
    if ident:
        worst_pct = max(ident, key=lambda n: abs(g[n]["error_pct"]))
        worst_sig = max(ident, key=lambda n: abs(g[n]["error_sigma"]))
        s += (f", every one within {abs(g[worst_pct]['error_pct']):.2f} % ({worst_pct}) and "
              f"{abs(g[worst_sig]['error_sigma']):.2f}σ ({worst_sig}) of the truth")
    s += (f", the first belts {', '.join(belts)} within "
          + ", ".join(f"{abs(g[n]['error_pct']):.2f} %" for n in belts) + ".")
    short = [n for n in g if n not in ident]
    if short:
        s += " Short of 2 %: " + ", ".join(
            f"{n} ({g[n]['rel_std_pct']:.3g} %)" if g[n]["rel_std_pct"] is not None else f"{n} (undetermined)"
            for n in short) + "."
    for w in e.get("window_redrawn") or []:
        drives, unsettled = w["drives"], w.get("unsettled") or {}
        why = []
        if drives:
            why.append(f"drive{'s' if len(drives) > 1 else ''} {', '.join(drives)} ("
                       + ", ".join(f"{x:.1f}" for x in drives.values()) + " standard deviations above its noise)")
        if unsettled:
            why.append(f"drive{'s' if len(unsettled) > 1 else ''} {', '.join(unsettled)} (another arrangement of "
                       "its chain within " + ", ".join(f"{x:.2g}" for x in unsettled.values()) + " of its ½Σr²)")
        better = w.get("improved") or {}
        rest = [d for d in w.get("searched") or [] if d not in drives and d not in unsettled]
        s += (f" The window redrew {' and '.join(why)}" + (f", and drive{'s' if len(rest) > 1 else ''} "
              f"{', '.join(rest)} with it," if rest else "") + f" with {w['starts']} starts" if why
              else f" The window searched every drive again with {w['starts']} drawn starts")
        s += (f" ({w['placed']} of them with a mode moved to the residual's peak at "
              + ", ".join(f"{w['residual_peak_hz'][d]:.0f}" for d in drives if d in w["residual_peak_hz"]) + " Hz)"
              if w["placed"] else "")
        s += (": " + ", ".join(f"drive {d}'s best window fit {x:.2g} lower in ½Σr²" for d, x in better.items()) + "."
              if better else ".")
    it = e.get("integration")
    if it:
        s += (f" Integration: {it['substeps_per_sample']} RK4 steps per sample in the end ("
              + "; ".join(f"at the {c['at']}, {c['substeps']} → {2 * c['substeps']} steps: "
                          f"½Σ(Δr)² = {c['doubling_error']:.2g}" for c in it["step_doubling"]) + ").")
    lim = e.get("limits")
    if lim is not None:
        fine = [n for n, r in lim.items() if r["encoders /4"] <= 100 * TARGET_REL_STD]
        s += (" The experiment's bound at this truth, and what would bring each group the bound puts short "
              "of 2 % there to 2 %" + (f" (with 4× finer encoders: {', '.join(fine)})" if fine else "") + ":")
        if lim:
            s += "\n\n" + "\n".join(_limits_table(lim))
    return s


def truths_report(res: dict) -> str:
    """The ``--truths`` runs of a result as the docs' markdown: a bullet per truth and the summary."""
    ts = res["truths"]
    out = [truth_report(e) for e in ts]
    found = [e for e in ts if e["within_2pct"]]
    if not found:
        return "\n\n".join(out)
    worst = max(found, key=lambda e: e["worst_error_pct"])
    name = max(worst["within_2pct"], key=lambda n: abs(worst["groups"][n]["error_pct"]))
    gw = worst["groups"][name]
    out.append(f"Over the {WORDS.get(len(ts), len(ts))} truths: " + ", ".join(str(e["n_within_2pct"]) for e in ts)
               + " of 24 groups within 2 % relative σ, in " + ", ".join(f"{e['identify_wall_s']:.0f}" for e in ts)
               + f" s; every reported group within {worst['worst_error_pct']:.2f} % and "
               f"{max(e['worst_error_sigma'] for e in found):.2f}σ of its truth (the largest, {name} at truth seed "
               f"{worst['truth_seed']}, is {abs(gw['error_sigma']):.2f}σ of its σ of {gw['rel_std_pct']:.2g} %).")
    out.append(identifiable_report(ts))
    return "\n\n".join(out)


def identifiable_report(ts: list[dict]) -> str:
    """The groups ``identify`` reports identifiable (relative σ below ``REL_STD_MAX``) at each
    truth, and the worst error among them, in % and in σ."""
    lim = 100 * REL_STD_MAX
    per = [[(n, g) for n, g in e["groups"].items() if g["rel_std_pct"] is not None and g["rel_std_pct"] < lim]
           for e in ts]
    (pe, (npct, gpct)), (se, (nsig, gsig)) = (
        max(((e, ng) for e, gs in zip(ts, per) for ng in gs), key=lambda x: abs(x[1][1][key]))
        for key in ("error_pct", "error_sigma"))
    return (f"The groups `identify` reports identifiable (relative σ below {lim:g} %): "
            + ", ".join(str(len(gs)) for gs in per) + f" of 24; every one within {abs(gpct['error_pct']):.2f} % "
            f"({npct} at truth seed {pe['truth_seed']}) and {abs(gsig['error_sigma']):.2f}σ ({nsig} at truth "
            f"seed {se['truth_seed']}) of its truth.")


def crb_check(p_true, opts: DesignOptions, exp, names, seeds: int, tmp: Path, first_seed: int,
              highpass_hz: float | None = None) -> dict:
    """``seeds`` recordings of ``exp`` at ``p_true`` differing only in the noise seed (from
    ``first_seed``), each identified from the truth with one start: the standard deviation of
    the log estimates against the Cramér–Rao bound at the truth, against the design's simulated
    repeats (``opts.repeats``) and against ``identify``'s own σ; with 20 seeds or more, the
    bound's check on each disjoint ten too."""
    bound = crb(fisher(p_true, opts, exp))
    t_rep = time.perf_counter()
    expected = predicted_spread(p_true, opts, exp)
    t_rep = time.perf_counter() - t_rep
    est, reported = [], []
    for s in range(seeds):
        csv = record(p_true, exp, opts, seed=first_seed + s, path=tmp / f"seed{s}.csv")
        out = identify(csv, estimate="unknown", init=p_true, n_starts=1, progress=False, highpass_hz=highpass_hz)
        est.append([math.log(out["groups"][n]["value"]) for n in names])
        reported.append([out["groups"][n]["rel_std_pct"] or math.inf for n in names])
        print(f"seed {s}: {out['iterations']} iterations", flush=True)
    spread = np.std(np.asarray(est), axis=0, ddof=1)
    ratio = _over(spread, bound, names)
    # identify's own σ (the mean over the seeds) against the same spread
    reported_ratio = _over(spread, np.mean(np.asarray(reported), axis=0) / 100, names)
    res = {"seeds": seeds, "spread_over_crb": ratio,
           "crb_rel_std_pct": dict(zip(names, (100 * bound).tolist())),
           "spread_rel_std_pct": dict(zip(names, (100 * spread).tolist())),
           "within_1.5": all(1 / 1.5 <= r <= 1.5 for r in ratio.values()),
           "spread_over_identify_std": reported_ratio}
    if seeds >= 20:
        # the ten-seed check on each disjoint ten: how much of its miss is its own sampling
        res["by_ten"] = [by_ten(np.asarray(est)[j:j + 10], bound, names, j) for j in range(0, seeds - 9, 10)]
        for t in res["by_ten"]:
            print(f"  seeds {t['seeds']}: {t['within_1.5']} of {len(t['spread_over_crb'])} within 1.5", flush=True)
    if expected is not None:
        # the design's own prediction with the quantization inside the loop
        rep_ratio = _over(spread, expected, names)
        res.update({"repeats_rel_std_pct": dict(zip(names, (100 * expected).tolist())),
                    "spread_over_repeats": rep_ratio, "repeats_wall_s": t_rep})
        print(f"spread/predicted (simulated repeats) in [{min(rep_ratio.values()):.2f}, "
              f"{max(rep_ratio.values()):.2f}] over {len(rep_ratio)} groups", flush=True)
    print(f"CRB check: spread/CRB in [{min(ratio.values()):.2f}, {max(ratio.values()):.2f}] over "
          f"{len(ratio)} groups; spread/identify's sigma in [{min(reported_ratio.values()):.2f}, "
          f"{max(reported_ratio.values()):.2f}] over {len(reported_ratio)}", flush=True)
    return res


def _over(spread: np.ndarray, ref: np.ndarray, names) -> dict:
    """``spread / ref`` for the groups that ``ref`` (a predicted relative σ) puts within 2 %."""
    return {n: float(spread[i] / ref[i]) for i, n in enumerate(names) if ref[i] <= TARGET_REL_STD}


def by_ten(est: np.ndarray, bound: np.ndarray, names, first: int) -> dict:
    """The spread of ten seeds' log estimates against the bound, for the groups within 2 %."""
    ratio = _over(np.std(est, axis=0, ddof=1), bound, names)
    return {"seeds": f"{first}-{first + len(est) - 1}", "spread_over_crb": ratio,
            "within_1.5": sum(1 / 1.5 <= r <= 1.5 for r in ratio.values())}


def _ratios(r: dict) -> str:
    """A ratio set as 'lo–hi, n of N within a factor 1.5 (outside: …), pooled p' (pooled: the
    root mean square of the ratios)."""
    v = np.array(list(r.values()))
    out = {n: x for n, x in r.items() if not 1 / 1.5 <= x <= 1.5}
    return (f"{v.min():.2f}–{v.max():.2f}, {len(r) - len(out)} of {len(r)} within a factor 1.5"
            + (" (outside: " + ", ".join(f"{n} {x:.2f}" for n, x in out.items()) + ")" if out else "")
            + f", pooled {np.sqrt(np.mean(v ** 2)):.2f}")


def seeds_report(res: dict) -> str:
    """The ``--seeds`` check of a result as the docs' paragraph."""
    c = res["crb_check"]
    s = (f"Over {c['seeds']} noise seeds the standard deviation of the estimates against the bound: "
         + _ratios(c["spread_over_crb"]))
    if "spread_over_repeats" in c:
        s += "; against the design's simulated repeats: " + _ratios(c["spread_over_repeats"])
    s += "; against `identify`'s own σ: " + _ratios(c["spread_over_identify_std"]) + "."
    if c.get("by_ten"):
        s += (" The check on each disjoint ten of them, the bound against the spread of its ten seeds: "
              + "; ".join(f"seeds {t['seeds']}: " + _ratios(t["spread_over_crb"]) for t in c["by_ten"]) + ".")
    return s


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--periods", type=int, default=15)
    ap.add_argument("--iterations", type=int, default=120)
    ap.add_argument("--truths", type=int, default=2)
    ap.add_argument("--first-truth", type=int, default=0, metavar="K",
                    help="the first new truth is numpy seed 100 + K (noise seed 200 + K, start 300 + K)")
    ap.add_argument("--motor-counts", type=int, default=8192, help="motor encoder counts per revolution")
    ap.add_argument("--highpass", type=float, default=None, help="design for and identify with --highpass HZ")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--starts", type=int, default=None,
                    help="identify's starts (the first at the perturbed guess; default identify's)")
    ap.add_argument("--spread", type=float, default=None, help="identify's --spread of the other starts")
    ap.add_argument("--window", type=float, default=None, metavar="S",
                    help="identify's --window S (starts fitted to the first S seconds, kept per drive; "
                         "default identify's, 0: none)")
    ap.add_argument("--description-error", action="store_true",
                    help="also: a sampled-data recording replayed as sampled and as continuous")
    ap.add_argument("--periodic", action="store_true",
                    help="the designed reference without its drift: every period reads the encoders at "
                         "the same place within a count (the baseline the drift is measured against)")
    ap.add_argument("--limits", action="store_true",
                    help="also: what would bring the groups short of 2 %% there, at the design point and at "
                         "each truth (CRB with 4x the "
                         "duration, 4x finer encoders, 4x less voltage noise)")
    ap.add_argument("--json-out", default=str(ROOT / "benchmarks" / "experiment_design.json"))
    ap.add_argument("--report", default=None, metavar="JSON",
                    help="print the truths' runs and the seeds' check of a result of this benchmark as "
                         "markdown, and stop")
    return ap


def design_options(a: argparse.Namespace) -> DesignOptions:
    """The design and recording options of the parsed arguments (a sampled-data PID at the rate)."""
    return DesignOptions(duration=a.duration, sample_rate=a.rate, controller_period=1.0 / a.rate,
                         periods=a.periods, iterations=a.iterations,
                         record=RecordOptions(motor_counts_per_rev=a.motor_counts), highpass_hz=a.highpass)


def main(argv=None) -> int:
    a = parser().parse_args(argv)
    if a.report:
        r = json.loads(Path(a.report).read_text())
        print("\n\n".join(([truths_report(r)] if r.get("truths") else [])
                           + ([seeds_report(r)] if r.get("crb_check") else [])))
        return 0
    res: dict = {"command": "python benchmarks/experiment_design.py " + " ".join(argv or sys.argv[1:]),
                 "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"}
    shipped = load_params(TRUTH)
    opts = design_options(a)
    d = design(shipped, opts, progress=True)
    if a.periodic:
        traj = dataclasses.replace(d["trajectory"], drift=None)
        d.update(trajectory=traj, experiment=dataclasses.replace(d["experiment"], reference=traj))
        t0 = time.perf_counter()
        d["after_repeats"] = predicted_spread(shipped, opts, d["experiment"])
        d["repeats_wall_s"] = time.perf_counter() - t0
    names = d["names"]
    res["design"] = {"wall_s": d["wall_s"], "feasibility": d["feasibility"],
                     "predicted_rel_std_pct": dict(zip(names, (100 * d["after"]).tolist())),
                     "repeats_rel_std_pct": None if d["after_repeats"] is None
                     else dict(zip(names, (100 * d["after_repeats"]).tolist())),
                     "repeats_wall_s": d["repeats_wall_s"],
                     "identifiable_repeats": None if d["after_repeats"] is None
                     else int(np.sum(d["after_repeats"] <= TARGET_REL_STD)),
                     "before_rel_std_pct": dict(zip(names, (100 * d["before"]).tolist())),
                     "identifiable_predicted": int(np.sum(d["after"] <= TARGET_REL_STD)),
                     "identifiable_before": int(np.sum(d["before"] <= TARGET_REL_STD))}
    print(f"design: {d['wall_s']:.0f} s, predicted within 2 %: {res['design']['identifiable_before']}/24 "
          f"before, {res['design']['identifiable_predicted']}/24 designed"
          + ("" if d["after_repeats"] is None else f" ({res['design']['identifiable_repeats']}/24 by the "
             "simulated repeats)"),
          flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="robotau-design-"))
    exc_csv, _ = save_experiment(tmp / "exc.csv", d)
    exp = d["experiment"]
    res["truths"] = []
    for k in range(a.first_truth, a.first_truth + a.truths):
        p_true = new_truth(shipped, 100 + k)
        csv = record(p_true, exp, opts, seed=200 + k, path=tmp / f"rec{k}.csv")
        t0 = time.perf_counter()
        out = identify(csv, estimate="unknown", init=start_from(p_true, 300 + k), n_starts=a.starts,
                       spread=a.spread,
                       window_s="auto" if a.window is None else (a.window or None), progress=False, highpass_hz=a.highpass)
        wall = time.perf_counter() - t0
        entry = {"truth_seed": 100 + k, "identify_wall_s": wall, **scored(out, p_true, names)}
        if a.limits:
            # the same experiment at this truth: what would bring its short groups to 2 %
            entry["limits"] = limits(p_true, opts, exp, names)
        res["truths"].append(entry)
        print(f"truth {k}: {entry['n_within_2pct']}/24 within 2 %, worst error {entry['worst_error_pct']:.3g} % / "
              f"{entry['worst_error_sigma']:.3g} sigma, identify {wall:.0f} s ({out['iterations']} iterations), "
              f"sigma_hat {out['fit']['sigma_hat']:.3f}", flush=True)
        for n, row in entry.get("limits", {}).items():
            print(f"  limit {n:10s} " + "  ".join(f"{k} {v:.3g} %" for k, v in row.items()), flush=True)
    if a.seeds > 1:
        res["crb_check"] = crb_check(new_truth(shipped, 100), opts, exp, names, a.seeds, tmp,
                                     first_seed=500, highpass_hz=a.highpass)
    if a.description_error:
        res["description_error"] = description_error(tmp)
        print("sigma_hat at the truth, sampled-data recording described as "
              + ", ".join(f"{k}: {v['sigma_hat_at_truth']:.3g}" for k, v in res["description_error"].items()),
              flush=True)
    if a.limits:
        res["limits"] = limits(shipped, opts, exp, names)
        for n, row in res["limits"].items():
            print(f"limit {n:10s} " + "  ".join(f"{k} {v:.3g} %" for k, v in row.items()), flush=True)
    Path(a.json_out).write_text(json.dumps(res, indent=1, default=float) + "\n")
    print(f"wrote {a.json_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
