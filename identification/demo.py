"""The main job on the shipped data: identify the synthetic recording in ``data/`` and compare
the result with the truth it was made from."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from robotau_jax.params import load_params

from .identify import identify
from .parametrization import BASE_GROUPS_UNKNOWN

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
SHIPPED = DATA_DIR / "robotau_synthetic_01.csv"
SHIPPED_TRUTH = DATA_DIR / "robotau_synthetic_01_true_params.json"


def identify_shipped(out_dir, *, quick: bool = True) -> dict:
    """Identify the shipped synthetic recording; write ``identify_result.json`` and
    ``identify.png`` into ``out_dir``; return a summary with estimate/truth per identifiable group.

    ``quick=True``: one start from a guess off by up to a factor 2 in every base parameter
    (truth × exp(U(−ln 2, ln 2)), numpy seed 0: the same draw every time), to convergence
    (under a minute on 2 cores, ``docs/identification_speed.md``). ``quick=False``: from the thesis's own guesses
    (damping 100–450× too high), 4 starts, up to 150 iterations: much longer.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res_path = out_dir / "identify_result.json"
    fig_path = out_dir / "identify.png"
    truth_p = load_params(SHIPPED_TRUTH)
    if quick:
        rng = np.random.default_rng(0)
        f = np.exp(rng.uniform(-math.log(2.0), math.log(2.0), len(BASE_GROUPS_UNKNOWN)))
        init = truth_p.replace(**{n: getattr(truth_p, n) * fk for g, fk in zip(BASE_GROUPS_UNKNOWN, f)
                                  for n in g})
        res = identify(SHIPPED, estimate="unknown", init=init, out=res_path, plot=fig_path,
                       n_starts=1, progress=True)
    else:
        res = identify(SHIPPED, estimate="unknown", out=res_path, plot=fig_path, n_starts=4,
                       max_iter=150, progress=True)
    ratio = {}
    for name in res["identifiable"]:
        g = res["groups"][name]
        true = sum(float(getattr(truth_p, n)) for n in g["members"])
        ratio[name] = g["value"] / true
    return {"result": str(res_path), "plot": str(fig_path), "quick": quick,
            "identifiable": res["identifiable"],
            "unidentifiable": [u["names"] for u in res["unidentifiable"]],
            "estimate_over_truth": ratio,
            "rel_std_pct": {n: res["groups"][n]["rel_std_pct"] for n in res["identifiable"]},
            "fit_rel_err_pct": res["fit"]["rel_err_pct"], "sigma_hat": res["fit"]["sigma_hat"],
            "converged": res["converged"], "iterations": res["iterations"],
            "wall_time_s": res["wall_time_s"]}


def design_record_identify(out_dir, design_at=None, *, duration: float = 6.0, rate: float = 1000.0,
                           seed: int = 11) -> dict:
    """An identification experiment designed, recorded and identified: ``robotau design`` at
    ``design_at`` (a parameter file, e.g. the result of :func:`identify_shipped`; default the
    shipped truth), ``robotau record --excitation`` of the shipped truth with a sampled-data
    PID at the sample rate (noise seed ``seed``), ``robotau identify`` of that recording from
    the design point with its defaults (for such a recording the window start: 8 starts within
    ×3 fitted to the first 0.5 s, combined per drive; the drive's controller replayed on the
    recorded encoders). Writes ``experiment.csv/.json/.png``, ``experiment_recording.csv/.json``,
    ``experiment_result.json`` and ``experiment_identify.png``; returns the predicted and the
    achieved relative σ per group."""
    from .experiment import TARGET_REL_STD, save_experiment
    from .optimal_design import DesignOptions, design
    from .plots import plot_experiment
    from .recording import save_recording
    from .synthesis import RecordOptions, synthesize

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    p_design = load_params(design_at if design_at is not None else SHIPPED_TRUTH)
    opts = DesignOptions(duration=duration, sample_rate=rate, controller_period=1.0 / rate,
                         periods=3, iterations=15)
    d = design(p_design, opts)
    plot_experiment(out_dir / "experiment.png", d)
    save_experiment(out_dir / "experiment.csv", d)
    truth_p = load_params(SHIPPED_TRUTH)
    cols, meta = synthesize(truth_p, seed=seed, opts=RecordOptions(
        duration=duration, sample_rate=rate, controller_period=1.0 / rate, excitation=d["experiment"],
        extra={"true_params": SHIPPED_TRUTH.name}))
    rec = out_dir / "experiment_recording.csv"
    save_recording(rec, cols, meta)
    # identify's defaults for a recording that resolves the belt modes: the window start
    res = identify(rec, estimate="unknown", init=p_design, out=out_dir / "experiment_result.json",
                   plot=out_dir / "experiment_identify.png", progress=True)
    got = {n: g["rel_std_pct"] for n, g in res["groups"].items()}
    ratio = {}
    for name in res["identifiable"]:
        g = res["groups"][name]
        ratio[name] = g["value"] / sum(float(getattr(truth_p, n)) for n in g["members"])
    return {"files": ["experiment.csv", "experiment.json", "experiment.png", "experiment_recording.csv",
                      "experiment_result.json", "experiment_identify.png"],
            "within_2pct_before": int(np.sum(d["before"] <= TARGET_REL_STD)),
            "within_2pct_predicted": int(np.sum(d["after"] <= TARGET_REL_STD)),
            "within_2pct_predicted_repeats": None if d["after_repeats"] is None
            else int(np.sum(d["after_repeats"] <= TARGET_REL_STD)),
            "within_2pct_identified": int(sum(v is not None and v <= 100 * TARGET_REL_STD for v in got.values())),
            "predicted_rel_std_pct": {n: float(100 * a) for n, a in zip(d["names"], d["after"])},
            "identified_rel_std_pct": got, "estimate_over_truth": ratio,
            "sigma_hat": res["fit"]["sigma_hat"], "warnings": res["warnings"],
            "uncertainty": res["uncertainty"],
            "design_s": d["wall_s"], "identify_s": res["wall_time_s"]}
