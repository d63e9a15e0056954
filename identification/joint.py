r"""Identification from several recordings of the same arm at once (``robotau identify A.csv B.csv``).

Two experiments on one arm determine more than either: a second experiment designed at the first
one's estimate (``robotau design --params R.json``) puts its excitation where the first left
groups short, and the two recordings together bound every group by the sum of their Fisher
matrices. Their residuals, each recording's own signals over its own noise,

    r(z) = [r₁(z); r₂(z); …]        (each rₖ as :class:`~identification.identify.Problem` has it)

are one output-error problem in the same log groups ``z``: the recordings are independent, so
its Gauss–Newton information is the sum of theirs.

The first recording is identified as by itself (``identify``: its starts, its window start,
its integration check), which chooses the basin; the others have no starts of their own. Where
that identification has been made already (the one the second experiment was designed at), its
RESULT.json is the start instead (``robotau identify A.csv B.csv --first RA.json``). All
recordings are then fitted together from that estimate by Levenberg–Marquardt, each replayed
with the RK4 steps its own step-doubling check accepts at that estimate (and checked again at
the joint estimate). For sampled-data controllers that read the recorded encoders the σ is the
spread of simulated repeats of every experiment, each recording's repeats independent of the
others', linearised through the joint fit (:func:`identification.repeats.linearised_errors`),
and the estimate is corrected for their bias, as for one recording.
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from robotau_jax.models import get_model
from robotau_jax.params import Params, load_params, preset

from . import solve
from .identify import (AT_ESTIMATE, STEP_CHECK_COST, Problem, _estimated, _f, _Steps, drive_levels,
                       final_residuals, fit_warnings, identify, refine_at_estimate, steps_warning,
                       window_checkpoint)
from .io import DataError, check_outputs, read_json, write_json
from .parametrization import group_initial_values, group_name, parse_estimate, scale_groups
from .plots import plot_identification, plot_joint_std
from .progress import log
from .recording import load_recording, refuse_copies
from .replay import loop_setup, reads_recorded_encoders, substeps
from .repeats import N_REPEATS, linearised_errors, repeat_residuals
from .statistics import covariance, relative_errors


class Joint:
    """Several recordings' weighted residuals in the same log groups, as one problem: the
    concatenation of theirs (the interface :func:`identification.solve.run` fits)."""

    def __init__(self, problems: Sequence[Problem]):
        self.problems = tuple(problems)
        first = self.problems[0]
        for q in self.problems[1:]:
            if q.names != first.names or not np.array_equal(q.g0, first.g0):
                raise ValueError("Joint: every recording's problem must estimate the same groups "
                                 "from the same initial values")
        self.p0, self.groups, self.names, self.g0, self.P = first.p0, first.groups, first.names, first.g0, first.P
        self.m = sum(q.m for q in self.problems)
        self.measured_feedback = all(q.measured_feedback for q in self.problems)
        self._compiled: dict = {}
        self._primal = jax.jit(lambda z: self.residual(z, forward=False))
        self._jac = jax.jit(jax.jacfwd(lambda z: self.residual(z, forward=True)))

    def residual(self, z, *, forward: bool = True, scale=1.0):
        return jnp.concatenate([q.residual(z, forward=forward, scale=scale) for q in self.problems])

    def primal_residual(self, z):
        return self._primal(jnp.asarray(z))

    def jacobian(self, z) -> np.ndarray:
        return np.asarray(self._jac(jnp.asarray(z)))

    def params(self, z):
        return self.problems[0].params(z)

    def values(self, z) -> np.ndarray:
        return self.problems[0].values(z)

    def split(self, r: np.ndarray) -> list[np.ndarray]:
        """The joint residual vector (or the rows of its Jacobian) cut into the recordings'."""
        return np.split(np.asarray(r), np.cumsum([q.m for q in self.problems])[:-1])

    def fingerprint(self, extra=()) -> str:
        h = hashlib.sha256()
        for q in self.problems:
            h.update(q.fingerprint(extra).encode())
        return h.hexdigest()[:16]


def _steps_at(steps: _Steps, z, where: str) -> Problem:
    """The recording's problem with the steps its integration needs at ``z``: checked by
    doubling for a replay on the recorded encoders (whose integration error accumulates over
    the recording), else the closed loop's rule at ``z``."""
    if reads_recorded_encoders(steps.rec):
        return steps(steps.fine(z, where))
    p_z = scale_groups(steps.p0, [tuple(g) for g in steps.groups], jnp.asarray(z))
    return steps(substeps(get_model(steps.model), p_z, loop_setup(steps.rec, p_z)))


def _first_steps(steps: _Steps, first: dict, z0) -> Problem:
    """The first recording's problem with the steps its own identification ended with, where
    that identification's doubling check at its estimate (the joint fit's start) passed: a check
    made again there would only repeat it."""
    integ = first["integration"]
    last = (integ.get("step_doubling") or [None])[-1]
    if (reads_recorded_encoders(steps.rec) and last is not None and last["at"] == AT_ESTIMATE
            and last["substeps"] == integ["substeps_per_sample"] and last["doubling_error"] <= STEP_CHECK_COST):
        steps.checks.append({**last, "at": "first recording's estimate"})
        return steps(last["substeps"])
    return _steps_at(steps, z0, "first recording's estimate")


def _first_result(path: str | os.PathLike, rec, groups, *, model: str, highpass_hz) -> tuple[dict, list[float]]:
    """The first recording's own identification, read from its RESULT.json, and its fit's group
    values: it must be ``identify``'s result for that recording (same CSV and sidecar), with the
    same groups, model and high-pass as this identification."""
    res = read_json(path, "identification result")
    need = ("recording_fingerprint", "estimated", "groups", "integration", "fit", "warnings", "recording",
            "converged", "iterations", "identifiable", "starts", "window_start", "wall_time_s")
    if not isinstance(res, dict) or "recordings" in res or any(k not in res for k in need):
        raise DataError(f"{path}: not the result of `robotau identify` of one recording")
    if res["recording_fingerprint"] != rec.fingerprint():
        raise DataError(f"{path}: the result of {res['recording']}, not of {rec.path} (the first recording "
                        "given), or that recording or its sidecar has changed since")
    names = [group_name(g) for g in groups]
    if res["estimated"] != names:
        raise DataError(f"{path}: it estimates {', '.join(map(str, res['estimated']))}; this identification "
                        f"estimates {', '.join(names)} (--estimate)")
    for key, want, option in (("model", model, "--model"), ("highpass_hz", highpass_hz, "--highpass")):
        if res.get(key) != want:
            raise DataError(f"{path}: identified with {key} {res.get(key)}, this identification uses {want} ({option})")
    try:
        # the fit's own minimum, where its step check was made (not the bias-corrected value)
        values = [float(res["groups"][n].get("fitted", res["groups"][n]["value"])) for n in names]
        fit_ok = res["fit"]["simulation_ok"] is True
    except (KeyError, TypeError, ValueError, AttributeError):
        raise DataError(f"{path}: its groups or fit are not an identification result's") from None
    bad = [n for n, v in zip(names, values) if not (math.isfinite(v) and v > 0)]
    if bad or not fit_ok:
        raise DataError(f"{path}: " + (f"group {bad[0]} is not a positive number" if bad
                                        else "its simulation failed at its estimate"))
    return res, values


def identify_joint(rec_paths: Sequence[str | os.PathLike], *, estimate=None,
                   init: str | os.PathLike | Params | None = None,
                   preset_name: str = "thesis_tables", model: str = "lagrange",
                   out: str | os.PathLike | None = None, plot: str | os.PathLike | None = None,
                   resume: bool = False, n_starts: int | None = None, spread: float | None = None,
                   seed: int = 0, max_iter: int = solve.DEFAULT_MAX_ITER, highpass_hz: float | None = None,
                   window_s: float | str | None = "auto", repeats: int = N_REPEATS,
                   first: str | os.PathLike | None = None, progress: bool = True) -> dict:
    """Identify ``estimate`` from every recording in ``rec_paths`` together; write RESULT.json
    atomically; return it. The first recording is identified alone first (:func:`identify`
    with ``n_starts``, ``spread``, ``window_s``), or, with ``first``, read from that RESULT.json
    of its own identification; its estimate starts the joint fit. ``plot`` F.png: every
    group's relative std from each recording alone and from all together, and one figure of
    the fit per recording, F-1.png, F-2.png, … in the order given."""
    t_start = time.perf_counter()
    paths = [Path(p) for p in rec_paths]
    if len(paths) < 2:
        raise ValueError("identify_joint: give at least two recordings (one is identify's)")
    if first is not None:
        given = [o for o, v in (("--starts", n_starts is not None), ("--spread", spread is not None),
                                ("--window", window_s != "auto")) if v]
        if given:
            raise ValueError(f"{', '.join(given)} with --first: the first recording's starts are those of "
                             f"its identification, {first}")
    recs = [load_recording(p) for p in paths]
    refuse_copies(recs)
    figures = [] if plot is None else [Path(plot).with_name(f"{Path(plot).stem}-{k + 1}{Path(plot).suffix}")
                                       for k in range(len(recs))]
    ck = Path(str(out) + ".ckpt.npz") if out is not None else None
    ck_first = Path(str(out) + ".first.ckpt.npz") if out is not None else None
    inputs = [x for r in recs for x in (r.path, r.sidecar)] + [
        x for x in (init, first) if isinstance(x, (str, os.PathLike))]
    check_outputs([out, ck, ck_first, window_checkpoint(ck_first)], inputs,
                  figures=figures + ([] if plot is None else [plot]))
    p0 = init if isinstance(init, Params) else (
        load_params(init, base=preset_name) if init is not None else preset(preset_name))
    groups = parse_estimate(estimate)

    first_from = first
    if first is not None:
        first, start = _first_result(first, recs[0], groups, model=model, highpass_hz=highpass_hz)
        log(f"joint identification of {len(recs)} recordings from {paths[0].name}'s result {first_from}")
    else:
        log(f"joint identification of {len(recs)} recordings: {paths[0].name} first, alone")
        first = identify(paths[0], estimate=estimate, init=p0, preset_name=preset_name, model=model,
                         resume=resume, n_starts=n_starts, spread=spread, seed=seed, max_iter=max_iter,
                         highpass_hz=highpass_hz, window_s=window_s, repeats=0, progress=progress,
                         checkpoint=ck_first)
        start = [first["groups"][group_name(g)]["value"] for g in groups]
    z0 = np.log(np.array(start) / group_initial_values(p0, groups))
    steps = [_Steps(rec, p0, groups, model=model, highpass_hz=highpass_hz) for rec in recs]
    probs = [_first_steps(steps[0], first, z0)] + [_steps_at(s, z0, "first recording's estimate") for s in steps[1:]]
    joint = Joint(probs)
    log(f"joint fit of {', '.join(p.name for p in paths)} from {paths[0].name}'s estimate "
        f"({joint.m} residuals; RK4 steps per sample {', '.join(str(q.n_sub) for q in probs)})")
    run = solve.run(joint, z0[None], optimizer="lm", max_iter=max_iter, lr=0.0, checkpoint=ck,
                    resume=resume, progress=progress, callback=None,
                    fingerprint=joint.fingerprint(extra=("joint", z0.tolist())),
                    damping0=first["fit"]["lm_damping"])
    # each recording's integration checked again at the joint estimate
    probs, run, refined = refine_at_estimate(steps, probs, Joint, run, "joint estimate",
                                             max_iter=max_iter, progress=progress)
    if refined is not None:
        joint = refined

    result = _finish(joint, run, steps, repeats=repeats, seed=seed)
    result["first_recording"] = {k: first[k] for k in (
        "recording", "converged", "iterations", "identifiable", "starts", "window_start", "integration",
        "wall_time_s")}
    result["first_recording"].update(fit=first["fit"], result=None if first_from is None else str(first_from))
    result["warnings"] = [f"{paths[0].name} alone: {w}" for w in first["warnings"]] + result["warnings"] + [
        f"{Path(q.rec.path).name}: {steps_warning(q.n_sub, s.checks[-1]['doubling_error'])}"
        for s, q in zip(steps, joint.problems) if s.checks and s.checks[-1]["doubling_error"] > STEP_CHECK_COST]
    result["wall_time_s"] = float(time.perf_counter() - t_start)
    if not result["fit"]["simulation_ok"]:
        raise RuntimeError("the closed-loop simulation of a recording fails at the joint estimate; "
                           "no result written")
    for f, q, r in zip(figures, joint.problems, joint.split(np.asarray(final_residuals(joint, run, 0)[0]))):
        sim = q.meas + r.reshape(q.meas.shape) * q.sigma
        plot_identification(f, q.rec.t, q.signals, q.meas, sim, run, result, q.g0,
                            title=f"joint identification: {Path(q.rec.path).name}")
    if plot is not None:
        g = result["groups"]
        gn = "gauss_newton_rel_std_pct" if result["uncertainty"]["method"] == "simulated repeats" else "rel_std_pct"
        plot_joint_std(plot, result["estimated"],
                       {Path(x["recording"]).name + " alone": [_inf(x["rel_std_pct_alone"][n]) for n in result["estimated"]]
                        for x in result["recordings"]},
                       [_inf(g[n][gn]) for n in result["estimated"]],
                       [_inf(g[n]["rel_std_pct"]) for n in result["estimated"]] if gn != "rel_std_pct" else None)
    if out is not None:
        write_json(out, result)
        for c in (ck, ck_first, window_checkpoint(ck_first)):
            if c.exists():
                c.unlink()
    return result


def _finish(joint: Joint, run: dict, steps: list[_Steps], *, repeats: int, seed: int) -> dict:
    z = run["Z"][0]
    r, J = map(np.asarray, final_residuals(joint, run, 0))
    ok = bool(np.all(np.isfinite(r)))

    def repeat():
        # each recording's repeats with their own noise: independent experiments
        return linearised_errors([repeat_residuals(q, z, n=repeats, seed=seed + k)
                                  for k, q in enumerate(joint.problems)], J)

    estimates, st = _estimated(joint, z, J, r, repeat if repeats and joint.measured_feedback and ok else None)
    recordings, warnings = [], []
    for q, rq, Jq, s in zip(joint.problems, joint.split(r), joint.split(J), steps):
        sim = q.meas + rq.reshape(q.meas.shape) * q.sigma
        per_signal = np.sqrt(np.mean(rq.reshape(-1, len(q.signals)) ** 2, axis=0))
        per_drive = drive_levels(q.groups, list(q.signals), rq)
        sigma_hat = math.sqrt(float(rq @ rq) / rq.size)
        name = Path(q.rec.path).name
        warnings += [f"{name}: {w}" for w in fit_warnings(sigma_hat, dict(zip(q.signals, per_signal)),
                                                           [0.0], 0, per_drive)]
        recordings.append({
            "recording": str(q.rec.path), "recording_fingerprint": q.rec.fingerprint(),
            "controller_reads": "recorded encoders" if q.measured_feedback else "model encoders",
            "signals": list(q.signals), "n_residuals": q.m,
            # what this recording alone determines at the joint estimate
            "rel_std_pct_alone": {n: _f(100 * e) for n, e in zip(q.names, covariance(Jq, rq)["std"])},
            "fit": {"rel_err_pct": relative_errors(sim, q.meas, q.signals),
                    "cost": float(0.5 * rq @ rq), "sigma_hat": sigma_hat,
                    "sigma_hat_per_signal": {c: float(v) for c, v in zip(q.signals, per_signal)},
                    "drives": {d: {"sigma_hat": float(a), "excess_sd": float(e)} for d, (a, e) in per_drive.items()}},
            "integration": {"method": "rk4 fixed steps", "substeps_per_sample": q.n_sub,
                            "step_doubling": s.checks}})
    for w in warnings:
        log(f"warning: {w}")
    done_at = run["done_at"]
    return {
        "recordings": recordings,
        "model": joint.problems[0].model_name, "optimizer": "lm", "highpass_hz": joint.problems[0].highpass_hz,
        "n_residuals": joint.m,
        **estimates,
        "fit": {"cost": float(0.5 * r @ r), "sigma_hat": math.sqrt(st["sigma2"]), "simulation_ok": ok},
        "warnings": warnings,
        "converged": bool(done_at[0] >= 0),
        "iterations": int(done_at[0]) if done_at[0] >= 0 else int(run["iterations"]),
        "best_start": 0,
        "resumed_from_iteration": int(run["resumed_at"]) if run["resumed"] else None,
        "optimizer_wall_time_s": float(run["elapsed"]),
    }


def _inf(x: float | None) -> float:
    return math.inf if x is None else x


__all__ = ["Joint", "identify_joint"]
