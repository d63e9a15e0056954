r"""Output-error identification of ROBOTAU's unknown drive parameters from a recording.

Method (DIDIM-style, Gautier et al.)
------------------------------------
The recorded controller (gains from the sidecar) runs in the loop with the differentiable
model (:func:`identification.replay.closed_loop`), driven by the recorded references,
from the equilibrium the arm held when the recording started. The residuals are the
differences between simulated and measured outputs, each divided by its measurement
standard deviation (quantization step/√12 for encoders, the ADC noise for voltages):

    r(z) = [(ŷ_s(t_k; p(z)) − y_s(t_k)) / σ_s]   for every sample k and signal s

over the motor encoders, the link positions and the logged voltages (the controller output
is an output of the closed loop; DIDIM fits the actuator effort in the same way). A
controller sampled once per sample reads the recorded encoders in the replay
(:mod:`identification.replay`): its voltage is then the drive's, and the information is in
the arm's response to it (closed-loop identification's direct method).

Parameters: base groups in log space (:mod:`identification.parametrization`).

Solver: :mod:`identification.solve` (Levenberg–Marquardt, :mod:`identification.lm`; several starts, a
checkpoint after every iteration so that ``--resume`` continues exactly).

Uncertainty and identifiability: :mod:`identification.statistics` (Gauss–Newton covariance
and the SVD of the scaled Jacobian ∂r/∂log g).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from robotau_jax.models import get_model
from robotau_jax.params import PARAM_NAMES, Params, load_params, preset

from . import solve
from .io import DataError, check_outputs, json_text, resume_checkpoint, save_checkpoint, write_json
from .parametrization import (group_initial_values, group_name, parse_estimate, scale_groups,
                              start_points)
from .plots import plot_identification, plot_signals
from .progress import log
from .recording import OUTPUTS, Recording, load_recording, noise_sigmas
from .repeats import BIAS_DIRECTIONS_STD, N_REPEATS, corrected, simulated_repeats
from .replay import (SIM_ATOL, SIM_RTOL, closed_loop, closed_loop_fixed, loop_setup,
                     oscillatory_modes_hz, reads_recorded_encoders, substeps)
from .statistics import covariance, highpass, identifiability, relative_errors
from .window_starts import (WINDOW_S, WINDOW_SPREAD, WINDOW_STARTS, drive_costs, resolves_belt_modes,
                            window_start)


class Problem:
    """Weighted output-error residuals of one recording as a function of log group values."""

    def __init__(self, rec: Recording, p0: Params, groups: Sequence[Sequence[str]], *,
                 model: str = "lagrange", rtol: float | None = None, atol: float | None = None,
                 max_steps: int = 100_000, n_sub: int | None = None, highpass_hz: float | None = None,
                 measured_feedback: bool | None = None):
        self.rec = rec
        self.p0 = p0
        self.groups = [tuple(g) for g in groups]
        self.names = [group_name(g) for g in self.groups]
        self.model_name = model
        self.model = get_model(model)
        # Tolerances given: the adaptive diffrax solve (the integrator of record) at them.
        # None: the sample-aligned fixed-step replay, RK4 with ``n_sub`` steps per sample
        # (default: as many as the fastest closed-loop mode needs, replay.substeps).
        self.adaptive = rtol is not None or atol is not None
        self.rtol = SIM_RTOL if rtol is None else rtol
        self.atol = SIM_ATOL if atol is None else atol
        self.max_steps = max_steps
        # None: the recorded encoders drive the replay's controller wherever they can
        self.measured_feedback = (reads_recorded_encoders(rec) if measured_feedback is None
                                  else measured_feedback)
        self.setup = loop_setup(rec, p0, measured_feedback=self.measured_feedback)
        self.n_sub = None if self.adaptive else (n_sub or substeps(self.model, p0, self.setup))
        self.signals = tuple(c for c in OUTPUTS if c in rec.columns)
        self.idx = np.array([OUTPUTS.index(c) for c in self.signals])
        self.sigma = noise_sigmas(rec.meta, self.signals, measured_feedback=self.measured_feedback)
        self.meas = np.column_stack([rec.columns[c] for c in self.signals])
        self.g0 = group_initial_values(p0, self.groups)
        self.P = len(self.groups)
        self.m = int(self.meas.size)
        if self.m <= self.P:
            raise DataError(f"{rec.path}: recording too short to identify anything: "
                            f"{self.m} residuals for {self.P} parameters")
        self._meas = jnp.asarray(self.meas)
        self._w = jnp.asarray(1.0 / self.sigma)
        # residuals high-passed above this frequency (None: as measured)
        self.highpass_hz = highpass_hz
        self._window = 0 if not highpass_hz else max(1, int(round(rec.sample_rate / highpass_hz)))
        self._compiled: dict = {}
        self._primal = jax.jit(lambda z: self.residual(z, forward=False))
        self._sim = jax.jit(lambda z: self.simulate(z))
        self._jac = jax.jit(jax.jacfwd(lambda z: self.residual(z, forward=True)))

    def primal_residual(self, z):
        """Weighted residuals (jitted, reverse-mode-capable solve)."""
        return self._primal(jnp.asarray(z))

    def jacobian(self, z) -> np.ndarray:
        """∂r/∂z by forward mode through the solver (jitted)."""
        return np.asarray(self._jac(jnp.asarray(z)))

    def sim(self, z):
        return self._sim(jnp.asarray(z))

    def params(self, z) -> Params:
        return scale_groups(self.p0, self.groups, z)

    def values(self, z) -> np.ndarray:
        return self.g0 * np.exp(np.asarray(z))

    def simulate(self, z, *, forward: bool = False):
        if not self.adaptive:
            return closed_loop_fixed(self.model, self.params(z), self.setup, n_sub=self.n_sub)
        adj = diffrax.ForwardMode() if forward else None
        return closed_loop(self.model, self.params(z), self.setup, adjoint=adj,
                           rtol=self.rtol, atol=self.atol, max_steps=self.max_steps)

    def residual(self, z, *, forward: bool = True, scale=1.0):
        """Weighted residuals times ``scale``; a failed solve gives :data:`solve.BIG_RESIDUAL` (inf)."""
        y, ok = self.simulate(z, forward=forward)
        return jnp.where(ok, self.weighted(y, self._meas) * scale, solve.BIG_RESIDUAL)

    def weighted(self, y, meas):
        """The residual vector of simulated outputs ``y`` (n, 9) against measured signals
        ``meas`` (n, signals): differences (high-passed where asked) over their σ."""
        return (highpass(y[:, self.idx] - meas, self._window) * self._w).ravel()

    def fingerprint(self, extra=()) -> str:
        h = hashlib.sha256()
        h.update(self.rec.fingerprint().encode())
        h.update(json.dumps([self.names, self.g0.tolist(), self.model_name, self.rtol, self.atol, self.n_sub,
                             self.highpass_hz, self.measured_feedback,
                             list(extra)]).encode())
        h.update(json.dumps({k: float(v) for k, v in self.p0.to_dict().items()}).encode())
        return h.hexdigest()[:16]


def _window_summary(window: dict) -> str:
    """One line on what the window start did (:func:`~identification.window_starts.window_start`'s report)."""
    out = f"window start: {window['samples']} samples; per drive from starts {window['chosen']}"
    for x in window["redrawn"]:
        why = ([f"drives {', '.join(x['drives'])} above their noise"] if x["drives"] else []) + (
            [f"drives {', '.join(x['unsettled'])} with two arrangements as good"] if x.get("unsettled") else [])
        out += f"; {' and '.join(why) or 'every drive searched again'}: {x['starts']} more starts"
        out += "".join(f", drive {d} {gain:.3g} lower" for d, gain in (x.get("improved") or {}).items())
        out += "".join(f", drive {d}'s mode moved to its residuals' {f:.1f} Hz in {x['placed']} of them"
                       for d, f in x["residual_peak_hz"].items() if x["placed"])
    for d, a in (window.get("alternatives") or {}).items():
        out += f"; drive {d}: two arrangements carried to the first seconds' fit, the {a['chosen']} kept"
    if window["refined_s"]:
        out += f"; then the first {window['refined_s']:.3g} s"
    return out


def identify(rec_path: str | os.PathLike, *, estimate=None, init: str | os.PathLike | Params | None = None,
             preset_name: str = "thesis_tables", model: str = "lagrange", out: str | os.PathLike | None = None,
             plot: str | os.PathLike | None = None, resume: bool = False, n_starts: int | None = None,
             spread: float | None = None, seed: int = 0, optimizer: str = "lm", max_iter: int = solve.DEFAULT_MAX_ITER,
             sim_rtol: float | None = None, sim_atol: float | None = None,
             lr: float = 0.05, progress: bool = True, checkpoint: str | os.PathLike | None = None,
             callback: Callable | None = None, highpass_hz: float | None = None,
             window_s: float | str | None = "auto", repeats: int = N_REPEATS) -> dict:
    """Identify ``estimate`` from the recording; write RESULT.json atomically; return it.

    The closed loop is replayed by fixed RK4 steps per sample (:func:`~identification.replay.closed_loop_fixed`);
    ``sim_rtol``/``sim_atol`` given replay it by diffrax's adaptive solver at those tolerances
    instead (slower; the integrator of record). Levenberg–Marquardt stops by
    :func:`identification.solve.converged`. ``window_s``: the ``n_starts`` starts are first
    fitted to the recording's first ``window_s`` seconds and combined per drive
    (:mod:`identification.window_starts`); the whole recording is then fitted from that one
    start. ``window_s="auto"`` (the default) chooses it where the recording resolves every
    oscillatory mode of the nominal arm's closed loop (``preset_name``), the belts' among them
    (:func:`~identification.window_starts.resolves_belt_modes`): then ``window_s`` =
    :data:`~identification.window_starts.WINDOW_S`, ``n_starts`` =
    :data:`~identification.window_starts.WINDOW_STARTS` and ``spread`` =
    :data:`~identification.window_starts.WINDOW_SPREAD` unless given; otherwise no window, 4
    starts within ×1.5. A sampled-data controller that runs once per sample is replayed on the recorded
    encoders (:func:`identification.replay.reads_recorded_encoders`); a single start of such a
    recording is fitted with the integration steps that a step-doubling check finds enough on
    the whole recording (:data:`STEP_CHECK_COST`, :func:`finer_steps`), before the fit (at the
    window's combination, or the start) and again at the estimate; its estimate is then
    corrected for
    the bias the encoders' quantization inside the loop causes, and its σ is the spread of
    ``repeats`` simulated repeats of the experiment (:mod:`identification.repeats`; 0: the
    Gauss–Newton σ and the estimate at the minimum).
    """
    t_start = time.perf_counter()
    rec = load_recording(rec_path)
    if isinstance(init, Params):
        p0 = init
    elif init is not None:
        p0 = load_params(init, base=preset_name)
    else:
        p0 = preset(preset_name)
    groups = parse_estimate(estimate)
    prob = Problem(rec, p0, groups, model=model, rtol=sim_rtol, atol=sim_atol, highpass_hz=highpass_hz)
    ck = Path(checkpoint) if checkpoint is not None else (
        Path(str(out) + ".ckpt.npz") if out is not None else None)
    wck = window_checkpoint(ck)
    inputs = (rec.path, rec.sidecar) + ((init,) if isinstance(init, (str, os.PathLike)) else ())
    check_outputs([out, plot, ck, wck], inputs)
    window_s, n_starts, spread = _start_defaults(rec, prob, preset(preset_name), window_s, n_starts,
                                                 spread, optimizer)
    Z0 = start_points(prob.P, n_starts, spread, seed)
    coarse = None if prob.adaptive else substeps(prob.model, p0, loop_setup(rec, p0))
    steps = _Steps(rec, p0, groups, model=model, highpass_hz=highpass_hz, have=prob)

    # Replayed on the recorded encoders the model's arm is not held by the feedback: the
    # integration's error accumulates over the recording (replay.H_LAMBDA_RECORDED_ENCODERS),
    # and a fit takes it up (the RK4 steps' numerical damping in place of the belts' own). So
    # the steps are measured, by doubling them, before the fits that set the estimate (on the
    # whole recording, at the window's combination or the start), and again at the estimate.
    stepped = (not prob.adaptive and prob.measured_feedback and optimizer == "lm"
               and (window_s is not None or n_starts == 1))
    checks = steps.checks
    fine: dict = {}

    def refine_at(r, z):
        fine["n"] = steps.fine(z, "window's combination")
        return Problem(r, p0, groups, model=model, highpass_hz=highpass_hz, n_sub=fine["n"])

    window = saved = None
    if window_s is not None:
        if n_starts < 2 or optimizer != "lm":
            raise ValueError("identify: a window start needs at least two starts (--starts) and "
                             "the lm optimizer")
        wfp = prob.fingerprint(extra=("window", optimizer, n_starts, spread, seed, lr, Z0.tolist(),
                                      window_s, max_iter))
        if resume and wck is not None and wck.is_file():
            saved = _read_window_checkpoint(wck, wfp, Z0.shape[1])
    if saved is not None:
        z, window = saved["z"], saved["window"]
        checks[:] = saved["checks"]
        log(f"resuming from {wck}: the window's start, without its fits")
    elif window_s is not None:
        # the window's fits choose the basins, with the closed loop's (coarser) steps
        z, window = window_start(
            lambda r: Problem(r, p0, groups, model=model, rtol=sim_rtol, atol=sim_atol,
                              highpass_hz=highpass_hz, n_sub=coarse),
            rec, Z0, window_s, max_iter=max_iter, progress=progress, spread=spread, seed=seed,
            refine_at=refine_at if stepped else None)
    if window is not None:
        log(_window_summary(window))
        if window["above_noise"]:
            # said now: the whole recording's fit from here can take many slow iterations
            log(f"warning: {window_warning(window['above_noise'])}")
        Z0 = z[None]
    if saved is not None:
        if saved["n_sub"] is not None:
            prob = steps(saved["n_sub"])
    elif window is not None:
        if stepped:
            prob = steps(fine["n"] if "n" in fine else steps.fine(z, "window's estimate"))
        elif coarse is not None:
            # the steps the arm needs are the estimate's, not the guess's (×3 off, its fastest
            # mode up to 3× off too)
            p_w = prob.params(z)
            prob = steps(substeps(prob.model, p_w, loop_setup(rec, p_w, measured_feedback=prob.measured_feedback)))
        if wck is not None:
            # the window's fits take a third of a long run: a Ctrl-C in the whole recording's
            # fit resumes after them
            save_checkpoint(wck, fingerprint=wfp, z=np.asarray(z, dtype=np.float64),
                            window=json_text(window, indent=None), checks=json_text(checks, indent=None),
                            n_sub=-1 if prob.n_sub is None else int(prob.n_sub))
    elif stepped:
        prob = steps(steps.fine(Z0[0], "start"))
    fp = prob.fingerprint(extra=(optimizer, n_starts, spread, seed, lr, Z0.tolist(), window_s))
    run = solve.run(prob, Z0, optimizer=optimizer, max_iter=max_iter, lr=lr,
               checkpoint=ck, resume=resume, progress=progress, callback=callback, fingerprint=fp,
               damping0=window["damping"] if window else None)
    if stepped:
        # the fit is only as good as its integration at the estimate
        (prob,), run, _ = refine_at_estimate([steps], [prob], lambda probs: probs[0], run, AT_ESTIMATE,
                                             max_iter=max_iter, progress=progress, callback=callback)
    result = finish(prob, run, Z0, optimizer=optimizer, t_start=t_start, repeats=repeats, seed=seed)
    if window and window["above_noise"]:
        w = window_warning(window["above_noise"], result["fit"].get("drives"))
        if w is None:
            log("window start: the whole recording's fit ends within the noise on drive(s) "
                + ", ".join(window["above_noise"]))
        result["warnings"] = ([] if w is None else [w]) + result["warnings"]
    result["integration"] = {"method": "adaptive" if prob.adaptive else "rk4 fixed steps",
                             "substeps_per_sample": prob.n_sub, "step_doubling": checks}
    if checks and checks[-1]["doubling_error"] > STEP_CHECK_COST:
        result["warnings"].append(steps_warning(prob.n_sub, checks[-1]["doubling_error"]))
    result["window_start"] = window
    result["multistart"] = {"starts": int(n_starts), "spread": float(spread), "window_s": window_s}
    if not result["fit"]["simulation_ok"]:
        raise RuntimeError(
            f"{rec.path}: the closed-loop simulation fails at the best estimate (non-finite state or "
            "the solver's step limit); no result written. The starting values are probably far from "
            "physical: try others (--init) or more starts")
    if plot is not None:
        sim = best_fit(prob, run, result["best_start"])[0]
        plot_identification(plot, prob.rec.t, prob.signals, prob.meas, sim,
                            run, result, prob.g0, title=f"identify {Path(prob.rec.path).name}")
    if out is not None:                   # last: a result on disk means the whole run succeeded
        write_json(out, result)
        for c in (ck, wck):
            if c is not None and c.exists():
                c.unlink()
    return result


WINDOW_CHECKPOINT_KEYS = ("fingerprint", "z", "window", "checks", "n_sub")


def window_checkpoint(ck: Path | None) -> Path | None:
    """Where a run with checkpoint ``ck`` (``R.json.ckpt.npz``) keeps its window's start
    (``R.json.ckpt.window.npz``): the start the whole recording's fit begins from, its report,
    and the integration steps chosen for it."""
    return None if ck is None else ck.with_name(ck.stem + ".window.npz")


def _read_window_checkpoint(path: Path, fp: str, n_groups: int) -> dict:
    """The window's start a ``--resume`` continues from (:func:`window_checkpoint`); one that
    cannot be read, is incomplete or belongs to another run is refused, naming it."""
    ck = resume_checkpoint(path, fp, WINDOW_CHECKPOINT_KEYS,
                           "run (recording, parameters, options or starts differ)")
    try:
        out = {"z": np.asarray(ck["z"], dtype=np.float64), "window": json.loads(str(ck["window"])),
               "checks": json.loads(str(ck["checks"])), "n_sub": int(ck["n_sub"])}
        ok = out["z"].shape == (n_groups,) and isinstance(out["window"], dict) and isinstance(out["checks"], list)
    except (ValueError, TypeError):
        ok = False
    if not ok:
        raise DataError(f"{path}: the checkpoint is incomplete (the window's start); delete it to "
                        "start over, or run without --resume")
    out["n_sub"] = None if out["n_sub"] < 0 else out["n_sub"]
    return out


def _start_defaults(rec, prob: Problem, nominal: Params, window_s, n_starts, spread, optimizer):
    """``(window_s, n_starts, spread)`` with the defaults resolved (see :func:`identify`). The
    belt modes are the nominal arm's (the preset's): an initial guess off by ×3 moves them by
    up to ×3, and whether a recording resolves them is a property of the recording and the arm."""
    if window_s == "auto":
        fast = (optimizer == "lm" and (n_starts is None or n_starts >= 2)
                and resolves_belt_modes(rec, oscillatory_modes_hz(prob.model, nominal, loop_setup(rec, nominal))))
        window_s = WINDOW_S if fast else None
        if fast:
            log(f"{Path(rec.path).name} resolves the belt modes: every start is fitted to its first "
                f"{WINDOW_S:g} s, each drive's groups taken from the best, then the whole recording "
                "fitted (window start)")
    elif window_s is not None and not (isinstance(window_s, (int, float)) and window_s > 0):
        raise ValueError(f"identify: window_s is a positive number of seconds, 'auto' or None; got {window_s!r}")
    if window_s is None:
        return None, 4 if n_starts is None else n_starts, 1.5 if spread is None else spread
    return (window_s, WINDOW_STARTS if n_starts is None else n_starts,
            WINDOW_SPREAD if spread is None else spread)


# The fixed-step replay's integration error, measured by doubling the steps: ½Σ(Δr)², Δr the
# change of the noise-scaled simulated signals (RK4: Δr is 15/16 of the n steps' own error e).
# Above this the steps are refined (finer_steps). An error e biases the estimates by the part
# of e that lies along the parameters' directions, at most |e| jointly in units of their σ (a
# belt mode's frequency error looks like its stiffness': most of it does): |e| ≤ 1 here, a
# bias of at most one σ jointly, on top of the noise's. It is measured before the fits that set the estimate
# as well as at the estimate: a fit with too few steps ends where their numerical damping
# stands in for the belts' damping (a damping group off by a large factor), and the walk from
# there to the finer steps' minimum, along the valley the damping groups make, takes tens of
# iterations on the whole recording.
STEP_CHECK_COST = 0.5
STEP_CHECK_ROUNDS = 2


class _Steps:
    """One recording's fixed-step problems by RK4 steps per sample (each built once, so that its
    compiled functions are reused), and the step-doubling checks made with them (``checks``)."""

    def __init__(self, rec: Recording, p0: Params, groups, *, model: str, highpass_hz,
                 have: Problem | None = None):
        self.rec, self.p0, self.groups, self.model, self.highpass_hz = rec, p0, groups, model, highpass_hz
        self.at = {} if have is None or have.adaptive else {have.n_sub: have}
        self.checks: list[dict] = []

    def __call__(self, n: int) -> Problem:
        if n not in self.at:
            self.at[n] = Problem(self.rec, self.p0, self.groups, model=self.model,
                                 highpass_hz=self.highpass_hz, n_sub=n)
        return self.at[n]

    def check(self, n: int, z, where: str) -> bool:
        """Whether ``n`` steps are within :data:`STEP_CHECK_COST` of ``2n`` at ``z`` (recorded)."""
        err = _doubling_error(self(n), self(2 * n), z)
        self.checks.append({"substeps": n, "at": where, "doubling_error": err})
        if err > STEP_CHECK_COST:
            log(f"integration: {n} RK4 steps per sample differ from {2 * n} by {err:.3g} "
                f"(½Σ(Δr)², noise units) at the {where}")
        return err <= STEP_CHECK_COST

    def fine(self, z, where: str) -> int:
        """The steps the check accepts at ``z``, from the replay's rule at ``z`` (at most
        :data:`STEP_CHECK_ROUNDS` refinements)."""
        p_z = scale_groups(self.p0, [tuple(g) for g in self.groups], z)
        n = substeps(get_model(self.model), p_z, loop_setup(self.rec, p_z, measured_feedback=True))
        for _ in range(STEP_CHECK_ROUNDS):
            if self.check(n, z, where):
                break
            n = finer_steps(n, self.checks[-1]["doubling_error"])
        return n


def finer_steps(n: int, err: float) -> int:
    r"""The RK4 steps per sample after ``n`` steps measured ``err`` = ½Σ(Δr)² against ``2n``:
    the fewest predicted to bring it within half of :data:`STEP_CHECK_COST`, at least ``n + 1``
    and at most ``2n``. RK4's global error goes as h⁴, so ½Σ(Δr)² as n⁻⁸:

        m = ⌈n·(err / (½·STEP_CHECK_COST))^{1/8}⌉.

    Doubling on every failed check would pay twice the steps for every fit that follows where
    a few more would do (the cost of a fit, its Jacobian and the simulated repeats grows with
    the steps); the cap keeps a prediction from outside the h⁴ regime to one doubling, and the
    steps chosen are checked again like the first."""
    m = math.ceil(n * (max(err, 0.0) / (0.5 * STEP_CHECK_COST)) ** 0.125)
    return int(min(max(m, n + 1), 2 * n))


def _doubling_error(a: Problem, b: Problem, z) -> float:
    """½Σ(r_b − r_a)² at ``z``: how far apart the two integrations' noise-scaled signals are."""
    d = np.asarray(b.primal_residual(z)) - np.asarray(a.primal_residual(z))
    return float(0.5 * np.sum(d ** 2))


def _polish(prob: Problem, run: dict, *, max_iter: int, progress: bool, callback) -> dict:
    """One start's fit continued on ``prob`` (the same objective, finer integration) from where
    ``run`` ended, with its damping; the two runs' histories joined."""
    n0 = int(run["iterations"])
    fine = solve.run(prob, run["Z"], optimizer="lm", max_iter=max(max_iter - n0, 1), lr=0.0,
                     checkpoint=None, resume=False, progress=progress, callback=callback,
                     fingerprint="", damping0=float(np.asarray(run["damping"]).reshape(-1)[0]))
    fine["iterations"] += n0
    fine["done_at"] = np.where(fine["done_at"] >= 0, fine["done_at"] + n0, fine["done_at"])
    fine["hist_loss"] = np.concatenate([run["hist_loss"], fine["hist_loss"][1:]])
    fine["hist_z"] = np.concatenate([run["hist_z"], fine["hist_z"][1:]])
    fine["elapsed"] += run["elapsed"]
    fine["resumed"], fine["resumed_at"] = run["resumed"], run["resumed_at"]
    fine["residual_evaluations"] = run["residual_evaluations"] + fine["residual_evaluations"]
    return fine


def refine_at_estimate(steps: Sequence[_Steps], probs: Sequence[Problem], build: Callable, run: dict,
                       where: str, *, max_iter: int, progress: bool, callback=None) -> tuple[list, dict, object]:
    """Each recording's integration checked by doubling its steps at ``run``'s estimate (those
    replayed on their recorded encoders; ``probs[k]`` built by ``steps[k]``); where a check
    fails, finer steps (:func:`finer_steps`) and the fit continued on ``build(probs)`` with them
    (:func:`_polish`), at most :data:`STEP_CHECK_ROUNDS` times, the last steps checked once more
    when the rounds run out. Returns the problems, the run and the last problem built (None
    when every check passed at once)."""
    probs, built = list(probs), None
    for _ in range(STEP_CHECK_ROUNDS):
        z = run["Z"][0]
        finer = [q.measured_feedback and not s.check(q.n_sub, z, where) for s, q in zip(steps, probs)]
        if not any(finer):
            return probs, run, built
        probs = [s(finer_steps(q.n_sub, s.checks[-1]["doubling_error"])) if f else q
                 for s, q, f in zip(steps, probs, finer)]
        built = build(probs)
        run = _polish(built, run, max_iter=max_iter, progress=progress, callback=callback)
    for s, q in zip(steps, probs):
        if q.measured_feedback:
            s.check(q.n_sub, run["Z"][0], where)
    return probs, run, built


def final_residuals(prob, run: dict, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Start ``k``'s noise-scaled residuals and their Jacobian at its result: from the solver's
    last evaluation where it made one (LM), else by a fresh simulation (``prob``: a
    :class:`Problem` or anything with its ``residual`` and ``jacobian``)."""
    if run.get("final") is not None:
        return run["final"]["r"][k] / run["scale"][k], run["final"]["J"][k] / run["scale"][k]
    z = run["Z"][k]
    return np.asarray(prob.residual(jnp.asarray(z), forward=False)), prob.jacobian(z)


def best_fit(prob: Problem, run: dict, k: int):
    """Start ``k``'s simulated signals (n, signals), its noise-scaled residuals and their
    Jacobian at its result (:func:`final_residuals`)."""
    r, J = final_residuals(prob, run, k)
    sim = prob.meas + r.reshape(prob.meas.shape) * prob.sigma
    return sim, r, J


# the label of identify's last step check, at its estimate (where a joint fit from it starts)
AT_ESTIMATE = "estimate"


def steps_warning(n_sub: int, err: float) -> str:
    """What a result says when doubling its ``n_sub`` RK4 steps still moves its signals by ``err``."""
    return (f"integration: doubling the {n_sub} RK4 steps per sample still changes the simulated "
            f"signals by {err:.3g} (½Σ(Δr)², noise units) at the estimate; "
            "the estimates may carry the integration's error")


def _estimated(prob, z, J: np.ndarray, r: np.ndarray, repeat: Callable[[], dict] | None) -> tuple[dict, dict]:
    """A result's estimates from the fit's minimum ``z`` (its residuals ``r``, Jacobian ``J``):
    the Gauss–Newton statistics, or with ``repeat`` (the simulated repeats at ``z``,
    :mod:`identification.repeats`) the estimate corrected for their bias and their σ; returns
    the result's fields ``estimated`` … ``singular_values`` and the statistics."""
    st = covariance(J, r)
    gn_std, z_fit = st["std"], z
    uncertainty = {"method": "gauss-newton"}
    if repeat is not None:
        t0 = time.perf_counter()
        rep = repeat()
        z, std = corrected(z_fit, st, rep)
        st = {**st, "std": std}
        with np.errstate(invalid="ignore", divide="ignore"):
            shift = np.abs(z - z_fit) / gn_std
            wider = std / gn_std
        fin = np.isfinite(gn_std) & (gn_std <= BIAS_DIRECTIONS_STD)
        uncertainty = {"method": "simulated repeats", "repeats": rep["n"],
                       "wall_s": time.perf_counter() - t0,
                       "max_bias_in_gauss_newton_sigma": _f(np.max(shift[fin], initial=0.0)),
                       "max_std_over_gauss_newton": _f(np.max(wider[fin], initial=0.0))}
        log(f"simulated repeats: {rep['n']} runs of the experiment at the estimate in "
            f"{uncertainty['wall_s']:.0f} s; bias removed (up to {uncertainty['max_bias_in_gauss_newton_sigma']:.2g} "
            f"Gauss–Newton σ), σ up to {uncertainty['max_std_over_gauss_newton']:.2g}× the Gauss–Newton σ")
    params, groups, ident, unid = _estimates(prob, z, z_fit, st, gn_std, repeated=repeat is not None)
    return {"estimated": prob.names, "parameters": params, "groups": groups, "uncertainty": uncertainty,
            "correlation": {"names": prob.names, "matrix": np.round(st["corr"], 6).tolist()},
            "identifiable": ident, "unidentifiable": unid,
            "singular_values": (st["s"] / st["s"][0] if st["s"][0] > 0 else st["s"]).tolist()}, st


def _estimates(prob, z, z_fit, st: dict, gn_std, *, repeated: bool) -> tuple[dict, dict, list, list]:
    """A result's ``parameters`` (every member of every group, its share of the group fixed at
    the initial split, and the preset-differing fixed ones) and ``groups`` at the log values
    ``z`` with the relative σ ``st["std"]``; with ``repeated``, each group's minimum ``z_fit``
    and Gauss–Newton σ beside them; and the identifiable groups and the unidentifiable
    directions (:func:`identification.statistics.identifiability`)."""
    ident, unid = identifiability(prob.names, prob.groups, st, p0=prob.p0)
    vals = prob.values(z)
    fitted = prob.values(z_fit)
    params: dict = {}
    groups: dict = {}
    for k, (g, name) in enumerate(zip(prob.groups, prob.names)):
        rel = float(st["std"][k])
        groups[name] = {"value": float(vals[k]), "std": _f(vals[k] * rel), "initial": float(prob.g0[k]),
                        "rel_std_pct": _f(100 * rel), "members": list(g)}
        if repeated:
            groups[name].update(fitted=float(fitted[k]), gauss_newton_rel_std_pct=_f(100 * float(gn_std[k])))
        for n in g:
            v0 = float(getattr(prob.p0, n))
            share = v0 / prob.g0[k]
            params[n] = {"value": float(vals[k] * share), "std": _f(vals[k] * share * rel),
                         "initial": v0, "group": name, "share": float(share)}
    default = preset("thesis_tables")
    fixed = {n: float(getattr(prob.p0, n)) for n in PARAM_NAMES
             if n not in params and float(getattr(prob.p0, n)) != float(getattr(default, n))}
    for n, v in fixed.items():
        params[n] = {"value": v, "std": None, "initial": v, "fixed": True}
    return params, groups, ident, unid


def finish(prob: Problem, run: dict, Z0: np.ndarray, *, optimizer: str, t_start: float,
           repeats: int = 0, seed: int = 0) -> dict:
    final = np.asarray(run["loss"], float)
    final = np.where(np.isfinite(final), final, np.inf)
    best = int(np.argmin(final))
    z = run["Z"][best]
    sim, r, J = best_fit(prob, run, best)
    ok = bool(np.all(np.isfinite(r)))
    estimates, st = _estimated(prob, z, J, r, (lambda: simulated_repeats(prob, z, J, n=repeats, seed=seed))
                               if repeats and prob.measured_feedback and ok else None)
    done_at = run["done_at"]
    per_signal = np.sqrt(np.mean(np.asarray(r).reshape(-1, len(prob.signals)) ** 2, axis=0))
    per_drive = drive_levels(prob.groups, list(prob.signals), np.asarray(r))
    warnings = fit_warnings(math.sqrt(st["sigma2"]), dict(zip(prob.signals, per_signal)), final, best,
                            per_drive)
    for w in warnings:
        log(f"warning: {w}")
    starts = [{"start": i, "initial_scale": [float(x) for x in np.exp(Z0[i])], "final_cost": _f(final[i]),
               "converged": bool(done_at[i] >= 0), "iterations": int(done_at[i]) if done_at[i] >= 0 else run["iterations"],
               "values": [float(x) for x in prob.values(run["Z"][i])]}
              for i in range(Z0.shape[0])]
    return {
        "recording": str(prob.rec.path), "recording_fingerprint": prob.rec.fingerprint(),
        "model": prob.model_name, "optimizer": optimizer, "highpass_hz": prob.highpass_hz,
        "controller_reads": "recorded encoders" if prob.measured_feedback else "model encoders",
        "signals": list(prob.signals), "n_residuals": prob.m,
        **estimates,
        "fit": {"rel_err_pct": relative_errors(sim, prob.meas, prob.signals),
                "cost": _f(0.5 * float(r @ r)), "sigma_hat": math.sqrt(st["sigma2"]),
                "sigma_hat_per_signal": {c: _f(v) for c, v in zip(prob.signals, per_signal)},
                "drives": {d: {"sigma_hat": _f(s), "excess_sd": _f(e)} for d, (s, e) in per_drive.items()},
                "simulation_ok": bool(ok),
                # where a fit continued from this one (identify_joint) starts its damping
                "lm_damping": _f(np.asarray(run["damping"]).reshape(-1)[best]) if optimizer == "lm" else None},
        "warnings": warnings,
        "converged": bool(done_at[best] >= 0),
        "iterations": int(done_at[best]) if done_at[best] >= 0 else int(run["iterations"]),
        "best_start": best,
        "starts": starts,
        "resumed_from_iteration": int(run["resumed_at"]) if run["resumed"] else None,
        "optimizer_wall_time_s": float(run["elapsed"]),
        "wall_time_s": float(time.perf_counter() - t_start),
    }


SIGMA_HAT_WARN = 1.5          # overall residual level, in units of the stated noise
SIGMA_HAT_SIGNAL_WARN = 2.0   # one signal's
WORSE_START = 2.0             # a start whose ½χ² ends this much above the best one's
# One drive's ½χ² this many standard deviations √(n/2) above its n/2 (noise alone: above 3 about once
# in 740): on a recording of tens of thousands of samples a σ̂ of 1.01 on one drive, far inside
# the levels above, is a wrong local minimum of that drive's chain. Another arrangement of a
# chain (the intermediate shaft's inertia moved to the motor, the first belt softened) that no
# window start left ends a few standard deviations above the noise on a 30 s recording, where the
# right minima sit within ±2 (benchmarks/experiment_design_truths_more.json: −1.0 to +2.0)
DRIVE_EXCESS_WARN = 3.0


def drive_levels(groups, signals, r: np.ndarray) -> dict:
    r"""Each drive's residual level, ``{drive: (σ̂, standard deviations above the noise)}``, from
    the noise-scaled residuals ``r`` (n·S, signals in the order ``signals``): over its own
    signals' n residuals, ``σ̂ = √(Σr²/n)`` and ``(½Σr² − n/2)/√(n/2)``, which noise alone
    leaves within a few of zero (½Σr² of n unit normals has mean n/2 and variance n/2)."""
    return {d: (math.sqrt(2 * c[0] / n), (c[0] - n / 2) / math.sqrt(n / 2))
            for d, (c, n) in drive_costs(groups, signals, np.asarray(r).reshape(1, -1)).items()}


def window_warning(above_noise: dict, levels: dict | None = None) -> str | None:
    """The warning for drives whose signals every window fit left ``above_noise``
    (``{drive: standard deviations above the noise}``): the whole recording is fitted from
    outside their basin. Given the whole recording's fit's ``levels`` (``fit.drives`` of a
    result), None where that fit ends within the noise (:data:`DRIVE_EXCESS_WARN`) on every
    such drive: the fit answered it."""
    if not above_noise:
        return None
    if levels is not None and all((levels.get(d) or {}).get("excess_sd") is not None
                                  and levels[d]["excess_sd"] <= DRIVE_EXCESS_WARN for d in above_noise):
        return None
    return ("window start: " + ", ".join(f"drive {d}'s signals {x:.0f}" for d, x in above_noise.items())
            + " standard deviations above their noise at the best of every window fit: the whole "
            "recording is fitted from outside that drive's basin and may end in another local "
            "minimum (more --starts, or an --init closer to the arm)")


def fit_warnings(sigma_hat: float, per_signal: dict, final_costs, best: int,
                 per_drive: dict | None = None) -> list[str]:
    """What the fit's residuals say against it: a residual level above the noise the sidecar
    states (the model, or the sidecar's description of the controller and sensors, does not
    explain the data: the σ reported are then too small and the estimates may be biased), one
    drive's signals significantly above it (``per_drive``: ``{drive: (σ̂, standard deviations
    above the noise)}``), and starts that stopped in a worse minimum."""
    out = []
    loud = {c: v for c, v in per_signal.items() if v > SIGMA_HAT_SIGNAL_WARN}
    if sigma_hat > SIGMA_HAT_WARN or loud:
        worst = ", ".join(f"{c} {v:.2g}" for c, v in sorted(per_signal.items(), key=lambda kv: -kv[1])[:3])
        out.append(f"sigma_hat = {sigma_hat:.3g}: the residuals are larger than the noise the sidecar "
                   f"states (per signal, worst: {worst}); the model or the sidecar's controller and "
                   "sensor description does not explain the data, so the standard deviations are "
                   "optimistic and the estimates may be biased")
    else:
        for d, (s, excess) in (per_drive or {}).items():
            if excess > DRIVE_EXCESS_WARN:
                out.append(f"drive {d}: its signals' sigma_hat = {s:.4g} is {excess:.1f} standard "
                           "deviations above the noise the sidecar states: the fit probably sits in "
                           "another local minimum of this drive's belts and inertias (try more "
                           "--starts), or the model misses something on this drive")
    for i, c in enumerate(np.asarray(final_costs, float)):
        if i != best and c > final_costs[best] + WORSE_START:
            out.append(f"start {i} stopped at cost {c:.6g}, {c - final_costs[best]:.3g} above the best "
                       f"(start {best}): a different local minimum")
    return out


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


def validate(rec_path, params_path, *, preset_name: str = "thesis_tables", model: str = "lagrange",
             plot=None) -> dict:
    """Simulate the recording's closed loop with ``params_path`` and compare with the measurements."""
    rec = load_recording(rec_path)
    p = load_params(params_path, base=preset_name)
    prob = Problem(rec, p, [("Jmb",)], model=model)
    sim, ok = prob.sim(jnp.zeros(1))
    if not bool(ok):
        raise RuntimeError(f"{rec_path}: the closed-loop simulation with {params_path} failed")
    sim = np.asarray(sim)[:, prob.idx]
    errs = relative_errors(sim, prob.meas, prob.signals)
    if plot is not None:
        plot_signals(plot, prob.rec.t, prob.signals, prob.meas, sim, title=f"validate {Path(rec_path).name} with {Path(params_path).name}")
    return {"recording": str(rec_path), "params": str(params_path), "model": model,
            "rel_err_pct": errs, "n_samples": rec.n}


__all__ = ["Problem", "drive_levels", "fit_warnings", "identify", "parse_estimate", "start_points", "validate"]
