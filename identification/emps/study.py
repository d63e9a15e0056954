r"""The EMPS study that ``robotau emps`` reports: IDIM-LS, the published parameters in our
closed loop, output-error fits of several axis models, the choice of the best one and the
separability of the asymmetric friction terms."""

from __future__ import annotations

import time

from identification.progress import log

from .data import PUBLISHED, EmpsData, controller_residual, relative_errors
from .idim import idim_ls
from .output_error import identify
from .simulation import evaluate, simulate_params

# Starting values beyond the friction of the asym fit. two_mass: a resonance above the
# loop's ≈25 Hz closed-loop mode, half the mass on each side, lightly damped. compliant:
# a deflection of ~0.2 mm under 100 N that settles in ~0.1 s.
EXTRA_START = {"two_mass": {"alpha": 0.5, "f_res": 30.0, "zeta": 0.2},
               "compliant": {"k": 5e5, "tau_c": 0.1}}


def _values(params: dict) -> dict:
    return {k: v["value"] for k, v in params.items()}


def run_study(est: EmpsData, val: EmpsData, models=("rigid", "asym", "compliant")) -> dict:
    """Everything ``robotau emps`` reports (see identification/commands/emps.py)."""
    from robotau_jax.emps_axis import Axis

    t_all = time.perf_counter()
    log(f"controller check: vir − ν(qm) rms {controller_residual(est) * 1e3:.1f} mV (estimation), "
        f"{controller_residual(val) * 1e3:.1f} mV (validation, pulses included)")
    out = {}

    log("IDIM-LS (rigid inverse model, filtered, decimated by 10)")
    idim = idim_ls(est, "rigid", validate=val)
    out["idim_ls"] = {"parameters": idim["parameters"], **evaluate(est, val, Axis("rigid"), _values(idim["parameters"])),
                      "cond": idim["cond"], "inverse_model_force_error": idim["force_error"]}

    log("published parameters in our closed loop")
    pub = {k: v[0] for k, v in PUBLISHED["parameters"].items()}
    out["published"] = {
        "parameters": {k: {"value": v[0], "std": v[1]} for k, v in PUBLISHED["parameters"].items()},
        **evaluate(est, val, Axis("rigid"), pub),
        # the benchmark's Simulink clock, t(10) − t(9), drifts against the recording; on
        # that clock our loop reproduces the published position errors as well
        "benchmark_clock": {
            "dt_s": {"estimation": est.dt_benchmark, "validation": val.dt_benchmark},
            "estimation": relative_errors(est, simulate_params(est, Axis("rigid"), pub, "benchmark")),
            "validation": relative_errors(val, simulate_params(val, Axis("rigid"), pub, "benchmark")),
        },
        "reported": {"estimation": PUBLISHED["estimation"], "validation": PUBLISHED["validation"]},
    }

    fits = {}
    out["models"] = {}
    start_rigid = _values(idim["parameters"])
    idim_asym = idim_ls(est, "asym")
    start_asym = _values(idim_asym["parameters"])
    for name in models:
        log(f"output-error identification, {name} model")
        axis = Axis(name)
        if name == "rigid":
            start, fixed = start_rigid, None
        elif name == "asym":
            # the offset is absorbed in Fc± (see separability): fixed at 0
            start, fixed = start_asym, {"offset": 0.0}
        else:
            base = _values(fits["asym"]["parameters"]) if "asym" in fits else start_asym
            start = {**{k: v for k, v in base.items() if k != "offset"}, **EXTRA_START[name]}
            fixed = {"offset": 0.0}
        fit = identify(est, axis, start, fixed=fixed, tag=name)
        fits[name] = fit
        out["models"][name] = {
            "parameters": fit["parameters"],
            **evaluate(est, val, axis, _values(fit["parameters"])),
            "fit": {k: fit["info"][k] for k in ("iterations", "n_fev", "n_jev", "converged", "wall_s")},
            "separability": fit["separability"],
        }

    # A fit can exploit integration error where a model is stiff (two_mass drives its
    # encoder-side mass towards 0): re-simulate with 4× the substeps, and only a model whose
    # estimation force error moves by < 1 % of itself may be "best". Among those, the one
    # the estimation data prefers (its force error): the validation file plays no part.
    for name, R in out["models"].items():
        axis = Axis(name, n_sub=4 * Axis(name).n_sub)
        f4 = relative_errors(est, simulate_params(est, axis, _values(R["parameters"])))["force"]
        R["substep_check"] = {"force_4x_substeps": f4,
                              "converged": abs(f4 - R["estimation"]["force"]) < 0.01 * R["estimation"]["force"]}
    eligible = [k for k, R in out["models"].items() if R["substep_check"]["converged"]] or list(out["models"])
    best = min(eligible, key=lambda k: out["models"][k]["estimation"]["force"])
    out["best"] = {"model": best, **out["models"][best]}

    log("separability: asymmetric model with the offset left free")
    if "asym" in fits:
        free = identify(est, Axis("asym"), {**start_asym, "offset": 0.0}, tag="asym+offset")
        sep = free["separability"]
    else:
        sep = None
    idim_full = idim_ls(est, "asym_full")
    out["separability"] = {
        "idim_asym_with_offset_cond": idim_full["cond"],
        "oe_asym_with_offset": sep,
        "handling": "offset fixed at 0 in the asymmetric models: while the axis moves, "
                    "Fc+·[q̇>0] − Fc−·[q̇<0] + offset takes only two values, so only Fc+ + offset "
                    "and Fc− − offset are identifiable, and those are what Fc+ and Fc− then "
                    "estimate; the rigid model keeps the published Fc, offset pair",
    }
    out["wall_s"] = time.perf_counter() - t_all
    return out


__all__ = ["EXTRA_START", "run_study"]
