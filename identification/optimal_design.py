r"""Optimal experiments (``robotau design``): the excitation that makes the unknown groups
identifiable, chosen by gradient through the differentiable closed loop (the experiment's
format and the Cramér–Rao bound: :mod:`identification.experiment`).

The experiment is the reference a real drive replays: a finite Fourier series per joint
(:class:`~identification.synthesis.FourierTrajectory`, at rest at the start of every period,
starting at the workspace centre), tracked by the recording's PID (continuous, or sampled at
``controller_period`` with zero-order hold, as :func:`identification.replay.closed_loop_fixed`
replays it). Its information about the 24 base groups ``g = g₀·exp(z)`` is the Fisher matrix
of the noise-scaled outputs,

    F = JᵀJ,   J = ∂(y/σ)/∂z   (all 9 signals, σ from the sensors and the controller,
                                :func:`identification.recording.noise_sigmas`),

J as ``identify`` will compute it: with a controller sampled once per sample the replay's
controller reads the recorded encoders (:func:`identification.replay.reads_recorded_encoders`),
so J is taken with the controller's input held at the noise-free experiment's encoders (the
voltage the same whatever the parameters; the arm's response to it carries the information).
Its inverse is the Cramér–Rao bound: the smallest covariance any unbiased estimate from
that experiment can have; ``√(F⁻¹)ᵢᵢ`` is the relative standard deviation of group i.

Criterion: a D-optimal design regularised at the target precision,

    maximise  Σᵢ log(λᵢ(F) + 1/s²)        s = :data:`TARGET_REL_STD` (2 %)

(λᵢ the eigenvalues of F). A direction determined well within the target (λᵢ ≫ 1/s²)
contributes log λᵢ, as in plain D-optimality: every halving of its σ is worth the same,
whatever the group's scale. A direction far short of it (λᵢ ≪ 1/s²) contributes
log(1/s²) + s²·λᵢ, nearly nothing: in plain log det F, which goes to −∞ with its weakest
direction, a direction's gradient is dλᵢ/λᵢ, largest for the weakest (the intermediate
shafts' damping c2); the floor takes that weight away from directions far short of the
target. The worst Cramér–Rao bound
is not differentiable where the worst group changes.

With ``criterion="count"`` the design maximises instead how many groups it brings within the
target, softly, with the same D-criterion as the tie-break:

    maximise  Σᵢ σ((log s − log sᵢ)/w) + mean_i log(λᵢ(F) + 1/s²),   sᵢ² = [(F + I)⁻¹]ᵢᵢ

(σ the logistic function, w = :data:`COUNT_WIDTH`: a group's term goes from 0 to 1 as its
bound sᵢ crosses s, within about ±2w in log). Its gradient is the largest for the groups whose
bound lies near the target, and nearly nothing for the groups far inside it or far short of
it; the D term keeps those from being given up for nothing. Its iterates are ranked by the
groups within the target first. Where the regularised D-design spreads its information over
every direction (what a first experiment, at an arm known only roughly, needs), the count
trades the groups far from the target for those near it: it is for an experiment designed at
an identification's result, for the groups that result left just short.

With ``target`` (a group's name) the design is instead the best one for that group alone, the
other 23 unknown too (Dₛ-optimal for one parameter):

    minimise  ½ log [(F + I)⁻¹]ₜₜ

(t the target group; the identity, a prior of one unit of log value on every group, keeps the
inverse finite in directions the starting excitation leaves unexcited). Its bound for group t
is the smallest the design finds for it within the rig's limits (a local optimum): what any
experiment the design can find within those limits leaves of that group.

With ``given`` (the Fisher matrix of recordings already made, at ``p``:
:func:`recorded_information`) the criterion is that of their information and the experiment's
together, ``F_given + F``: the experiment for identifying all of them together
(``robotau identify A.csv B.csv``), which puts its information where the recordings made
leave the groups short instead of where any experiment alone would.

The closed loop is integrated by RK4 with the steps its fastest mode at the workspace centre
needs (:func:`identification.replay.substeps`) during the optimisation; the designed
experiment's bound is computed with steps checked by doubling (:meth:`_Design.check_steps`):
an experiment that drives the belts hard needs finer steps than its start, and steps too
coarse damp the belts numerically, so that the bound says the damping groups are less
determined than they are.

The design is computed at ``p``, the best estimate so far, and the bound holds there: the
belts' modes, and where the excitation must put its voltage, move with the arm's parameters.

Constraints a rig imposes, as quadratic penalties during the optimisation and checked on the
result: the reference inside the joint limits with a margin, its speed below ``max_speed``,
the simulated voltage inside ``voltage_fraction`` of the limit (so that saturation stays
rare). The design is computed on one period of the experiment; a periodic experiment of
``periods`` periods has ``periods`` times that information, and the bound is reported for
the whole experiment by one more simulation.

With a controller on quantized encoders once per sample, the quantization fed back widens the
estimates' scatter beyond the bound in some groups and narrows it in others; the design then
also reports the σ ``identify`` will report, from simulated repeats of the designed experiment
at the design point (:func:`predicted_spread`, :mod:`identification.repeats`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from robotau_jax.drive import motor_to_link_ratio, voltage_limits
from robotau_jax.equilibrium import hold_voltage
from robotau_jax.models import Lagrange
from robotau_jax.params import Params

from .experiment import TARGET_REL_STD, Experiment, Multisine, crb, multisine
from .io import DataError, restore_tree, resume_checkpoint, save_checkpoint, tree_arrays
from .parametrization import BASE_GROUPS_UNKNOWN, group_name, scale_groups
from .progress import log, progress_bar
from .recording import (OUTPUTS, Recording, controller_cycles, load_recording, noise_sigmas, refuse_copies,
                        save_recording)
from .repeats import N_REPEATS, corrected, simulated_repeats
from .replay import LoopSetup, closed_loop_fixed, oscillatory_modes_hz, substeps
from .statistics import highpass
from .synthesis import (WORKSPACE_CENTRE, FourierTrajectory, RecordOptions, _encoder_resolution,
                        fourier_series, saturated_fraction, synthesize)

PENALTY = 1e4
# The bound's integration check (_Design.check_steps): groups within this many times the target
# (the ones an experiment's integration could move across it), a relative change below this
# (a bound is a prediction of a scatter measured to a quarter by ten recordings: a few percent
# of integration error are nothing against that), at most this many doublings.
STEP_CHECK_REACH = 3.0
STEP_CHECK_RTOL = 0.05
STEP_CHECK_DOUBLINGS = 3
CRITERIA = ("D", "count")
# The soft count's width in log bound: a group counts 0.5 at the target, 0.88 at 2/3 of it,
# 0.12 at 1.5x; the groups far short of it (the intermediate shafts' damping, 3-20x the target)
# pull next to nothing away from the groups near it, and a group that slips a little past it
# is still pulled back (a narrower step leaves it there).
COUNT_WIDTH = 0.2


@dataclass
class DesignOptions:
    duration: float = 30.0
    sample_rate: float = 1000.0
    controller_period: float | None = 1e-3        # None: a continuous PID
    periods: int = 3
    n_harmonics: int = 10
    iterations: int = 120
    learning_rate: float = 0.08
    margin: float = 0.05                          # of each joint's range, kept clear of its limits
    max_speed: tuple = (1.5, 0.4, 0.4)            # [rad/s, m/s, m/s]
    voltage_fraction: float = 0.9
    voltage: bool = True                          # design a multisine voltage too (sampled-data PID)
    highpass_hz: float | None = None              # the information of residuals high-passed above this
    repeats: int = N_REPEATS                      # simulated repeats for the predicted spread (0: none)
    target: str | None = None                     # a group's name: the design best for it alone
    criterion: str = "D"                          # "D" or "count" (the most groups within 2 %)
    seed: int = 0
    record: RecordOptions = field(default_factory=RecordOptions)   # controller gains, sensors, noise


def _fourier(a, b, period, centre, t):
    """Traceable q, q̇ of :class:`FourierTrajectory` with the constraints projected in: Σa = 0,
    Σk·b = 0 (rest at t = 0), q(0) = centre; and the projected ``(a, b, centre)``."""
    K = a.shape[1]
    k = jnp.arange(1, K + 1, dtype=t.dtype)
    a = a - jnp.mean(a, axis=1, keepdims=True)
    b = b - jnp.outer(b @ k, k) / (k @ k)
    centre = centre + jnp.sum(b / (k * (2 * jnp.pi / period)), axis=1)
    q, qd = fourier_series(a, b, period, centre, t)
    return q, qd, (a, b, centre)


def information(F: jax.Array, target: int | None = None, criterion: str = "D") -> jax.Array:
    """The design's criterion of a ``(P, P)`` Fisher matrix in the log groups, to be maximised:
    mean_i log(λᵢ(F) + 1/s²) (s = 2 %); with ``criterion="count"`` that plus
    Σᵢ σ((log s − log sᵢ)/w), sᵢ² = [(F + I)⁻¹]ᵢᵢ; with ``target`` t, −½ log [(F + I)⁻¹]ₜₜ."""
    eye = jnp.eye(F.shape[0], dtype=F.dtype)
    if target is not None:
        return -0.5 * jnp.log(eye[target] @ jnp.linalg.solve(F + eye, eye[target]))
    lam = jnp.linalg.eigvalsh(F)
    d = jnp.mean(jnp.log(jnp.maximum(lam, 0.0) + 1.0 / TARGET_REL_STD ** 2))
    if criterion == "D":
        return d
    log_bound = 0.5 * jnp.log(jnp.diag(jnp.linalg.solve(F + eye, eye)))
    return jnp.sum(jax.nn.sigmoid((math.log(TARGET_REL_STD) - log_bound) / COUNT_WIDTH)) + d


class _Design:
    """The experiment's closed loop and its information, as functions of the coefficients."""

    def __init__(self, p: Params, opts: DesignOptions, t: np.ndarray, given: np.ndarray | None = None):
        self.p, self.opts, self.model = p, opts, Lagrange()
        # the information of the recordings already made, which the experiment adds to
        self.given = None if given is None else jnp.asarray(given)
        ro = opts.record
        self.umax = np.asarray(voltage_limits(p), float)
        res = _encoder_resolution(ro)
        self.cycles = 0
        if opts.controller_period is not None:
            try:
                self.cycles = controller_cycles(1.0 / opts.sample_rate, opts.controller_period)
            except ValueError as e:
                raise ValueError(f"design: --controller-period: {e}") from None
        meta = {"encoder_resolution": res, "voltage_noise_std": ro.voltage_noise_std,
                "motor_to_link_ratio": np.asarray(motor_to_link_ratio(p)).tolist()}
        if self.cycles:
            meta["controller"] = {"kp": list(ro.kp), "kd": list(ro.kd),
                                  "sample_period_s": opts.controller_period}
        # identify replays a controller that runs once per sample on the recorded encoders
        # (replay.loop_setup(measured_feedback=True)): the information is that replay's
        self.measured = self.cycles == 1
        self.sigma = jnp.asarray(noise_sigmas(meta, OUTPUTS, measured_feedback=self.measured))
        self.t = jnp.asarray(t)
        self.period = opts.duration / opts.periods
        self.centre = jnp.asarray(WORKSPACE_CENTRE)
        self.groups = tuple(tuple(g) for g in BASE_GROUPS_UNKNOWN)
        names = [group_name(g) for g in self.groups]
        if opts.target is not None and opts.target not in names:
            raise ValueError(f"design: --target {opts.target}: not a base group (one of "
                             f"{', '.join(names)})")
        self.target = None if opts.target is None else names.index(opts.target)
        if opts.criterion not in CRITERIA:
            raise ValueError(f"design: --criterion {opts.criterion}: one of {', '.join(CRITERIA)}")
        if opts.target is not None and opts.criterion != "D":
            raise ValueError(f"design: --target {opts.target} and --criterion {opts.criterion}: the "
                             "design for one group has its own criterion; give one of the two")
        self.lo = np.array([p.theta_min, p.r_min, p.z_min])
        self.hi = np.array([p.theta_max, p.r_max, p.z_max])
        self.freqs = jnp.asarray(Multisine.lines(self.period, opts.sample_rate))
        self.phases = jnp.asarray(Multisine.schroeder(np.asarray(self.freqs)))
        self.with_voltage = bool(opts.voltage and self.cycles)
        # the substeps depend on the closed loop at the start, the workspace centre at rest
        # (checked on the designed experiment: check_steps)
        still = jnp.zeros((3, opts.n_harmonics))
        self.n_sub = substeps(self.model, p, self.setup(still, still))
        self._fisher_at: dict = {}

    def _init_coeffs(self, rng):
        tr = FourierTrajectory.random(rng, self.period, self.opts.n_harmonics)
        # a start inside the speed limits: shrink each joint's excursion until it is
        _, qd = tr(np.linspace(0.0, self.period, 4001))
        shrink = np.minimum(1.0, 0.7 * np.asarray(self.opts.max_speed) / np.max(np.abs(qd), axis=0))
        return jnp.asarray(tr.a * shrink[:, None]), jnp.asarray(tr.b * shrink[:, None]), tr

    def voltage(self, v, t):
        return multisine(self.freqs, self.phases, jnp.exp(v), t)

    def setup(self, a, b, v=None, t=None, measured=None):
        t = self.t if t is None else t
        q, _, _ = _fourier(a, b, self.period, self.centre, t)
        ro = self.opts.record
        return LoopSetup(ts=t, ref_q=q, ref_qd=jnp.gradient(q, t, axis=0),
                         u_exc=None if v is None else self.voltage(v, t),
                         kp=jnp.asarray(ro.kp, float), ki=jnp.asarray(ro.ki, float),
                         kd=jnp.asarray(ro.kd, float), kaw=jnp.asarray(ro.kaw, float),
                         u_ff=hold_voltage(self.p, q[0]), umax=jnp.asarray(self.umax),
                         ratio=motor_to_link_ratio(self.p), cycles=self.cycles, measured=measured,
                         delay=int(ro.delay) if self.cycles else 0)

    def init_voltage(self):
        """Log line amplitudes: each joint's multisine at 5 % of its voltage limit (rms)."""
        F = self.freqs.shape[0]
        amp = 0.05 * self.umax / math.sqrt(F / 2.0)
        return jnp.log(jnp.broadcast_to(jnp.asarray(amp)[:, None], (3, F)))

    def outputs(self, z, a, b, v=None, t=None, measured=None):
        y, _ = closed_loop_fixed(self.model, scale_groups(self.p, self.groups, z),
                                 self.setup(a, b, v, t, measured), n_sub=self.n_sub)
        return y

    def sensitivities(self, a, b, v=None, t=None):
        """``J = ∂(y/σ)/∂z`` as identification sees it (``identify --highpass``), ``(n, 9, P)``,
        by forward mode, and the simulated outputs ``y`` ``(n, 9)``."""
        z = jnp.zeros(len(self.groups))
        # with the recorded encoders as the controller's input, the voltage is the one the
        # noise-free experiment computes, whatever the parameters
        measured = self.outputs(z, a, b, v, t)[:, :3] if self.measured else None

        def scaled(zz):
            y = self.outputs(zz, a, b, v, t, measured)
            return y / self.sigma, y

        (_, y), (J, _) = jax.vmap(lambda e: jax.jvp(scaled, (z,), (e,)),
                                  out_axes=((None, None), 2))(jnp.eye(z.shape[0]))
        if self.opts.highpass_hz:
            J = highpass(J, max(1, int(round(self.opts.sample_rate / self.opts.highpass_hz))))
        return J, y

    def check_steps(self, a, b, v=None, t=None) -> tuple[np.ndarray, np.ndarray, list[dict]]:
        """The experiment's Fisher matrix with integration steps it does not depend on: ``n_sub``
        doubled until doing so moves no group's Cramér–Rao bound within reach (below
        :data:`STEP_CHECK_REACH` × the target) by more than :data:`STEP_CHECK_RTOL`; ``n_sub`` is
        left at the steps accepted. Steps too coarse damp the belts numerically and hide how
        much the belts' own damping shows in the outputs: the bound then says a damping group
        is less determined than it is. Returns F and the simulated outputs at the accepted steps,
        and the checks made (``[{"substeps", "max_bound_change"}]``)."""
        F, y = self.whole_fisher(a, b, v, t)
        checks = []
        for _ in range(STEP_CHECK_DOUBLINGS):
            n = self.n_sub
            self.n_sub = 2 * n
            F2, y2 = self.whole_fisher(a, b, v, t)
            b1, b2 = crb(np.asarray(F)), crb(np.asarray(F2))
            near = np.isfinite(b2) & (b2 <= STEP_CHECK_REACH * TARGET_REL_STD)
            change = float(np.max(np.abs(b1[near] / b2[near] - 1.0), initial=0.0))
            checks.append({"substeps": n, "max_bound_change": change})
            if change <= STEP_CHECK_RTOL:
                self.n_sub = n
                break
            F, y = F2, y2
        else:
            log(f"design: the bound still moves by {100 * checks[-1]['max_bound_change']:.3g} % from "
                f"{checks[-1]['substeps']} to {self.n_sub} RK4 steps per sample; it is given with {self.n_sub}")
        return np.asarray(F), np.asarray(y), checks

    def whole_fisher(self, a, b, v=None, t=None):
        """:meth:`fisher`, compiled once for each number of steps (the trace reads ``n_sub``; a
        function of its own for each, as jit keys its traces by the function, which would reuse
        another count's)."""
        if self.n_sub not in self._fisher_at:
            self._fisher_at[self.n_sub] = jax.jit(lambda a, b, v, t: self.fisher(a, b, v, t))
        return self._fisher_at[self.n_sub](a, b, v, t)

    def fisher(self, a, b, v=None, t=None):
        """F = JᵀJ of the noise-scaled outputs over ``t``, and the simulated outputs."""
        J, y = self.sensitivities(a, b, v, t)
        return jnp.einsum("nsi,nsj->ij", J, J), y

    def fisher_blocks(self, a, b, v=None, t=None):
        """The Fisher matrix split by signal, ``(9, P, P)`` in the order of ``OUTPUTS``: another
        noise level of signal s scales its block by (σ_s/σ_s')²."""
        J, _ = self.sensitivities(a, b, v, t)
        return jnp.einsum("nsi,nsj->sij", J, J)

    def penalty(self, a, b, y):
        q, qd, _ = _fourier(a, b, self.period, self.centre, self.t)
        rng_ = jnp.asarray(self.hi - self.lo)
        lo = jnp.asarray(self.lo) + self.opts.margin * rng_
        hi = jnp.asarray(self.hi) - self.opts.margin * rng_
        pos = jnp.mean((jax.nn.relu(q - hi) ** 2 + jax.nn.relu(lo - q) ** 2) / rng_ ** 2)
        vmax = jnp.asarray(self.opts.max_speed)
        spd = jnp.mean(jax.nn.relu(jnp.abs(qd) - vmax) ** 2 / vmax ** 2)
        ulim = self.opts.voltage_fraction * jnp.asarray(self.umax)
        volt = jnp.mean(jax.nn.relu(jnp.abs(y[:, 6:9]) - ulim) ** 2 / ulim ** 2)
        return PENALTY * (pos + spd + volt)

    def objective(self, a, b, v=None):
        F, y = self.fisher(a, b, v)
        F = F * self.opts.periods
        if self.given is not None:
            F = F + self.given
        info = information(F, self.target, self.opts.criterion)
        return -info + self.penalty(a, b, y), (info, y, F)

    def feasibility(self, a, b, y) -> dict:
        q, qd, _ = _fourier(a, b, self.period, self.centre, self.t)
        q, qd, y = np.asarray(q), np.asarray(qd), np.asarray(y)
        rng_ = self.hi - self.lo
        return {"inside_limits": bool(np.all(q >= self.lo + self.opts.margin * rng_ - 1e-12)
                                      and np.all(q <= self.hi - self.opts.margin * rng_ + 1e-12)),
                "max_speed": np.max(np.abs(qd), axis=0).tolist(),
                "saturated_fraction": saturated_fraction(y[:, 6:9], self.umax),
                "peak_voltage_fraction": (np.max(np.abs(y[:, 6:9]), axis=0) / self.umax).tolist()}


def quantization_drift(p: Params, opts: DesignOptions) -> np.ndarray:
    r"""The reference's drift (3,) [rad/s, m/s]: one motor-encoder count over the experiment,

        d_j = (2π / counts_per_rev) / N_j / duration        N_j = motor_to_link_ratio.

    Where the closed loop's motion repeats from one period to the next, a periodic reference
    makes every period read each encoder at the same place within its count: the quantization
    errors repeat instead of averaging out over the periods, and the estimates scatter up to
    √periods times the bound. Drifting by one count over the
    experiment starts period k a k/periods of a count further along, so the periods' errors
    cover the count evenly; the motion itself changes by at most one count.
    """
    res = _encoder_resolution(opts.record)["theta_mb"]
    return np.asarray(res / np.asarray(motor_to_link_ratio(p), float) / opts.duration, float)


def recording_options(opts: DesignOptions, experiment: Experiment) -> RecordOptions:
    """The recorder's options for ``experiment`` as designed under ``opts``: its duration, sample
    rate and controller period, the sensors and gains of ``opts.record``."""
    return dataclasses.replace(opts.record, duration=opts.duration, sample_rate=opts.sample_rate,
                               controller_period=opts.controller_period, excitation=experiment)


def predicted_spread(p: Params, opts: DesignOptions, experiment: Experiment) -> np.ndarray | None:
    """The relative σ of every group that ``identify`` will report for ``experiment`` recorded
    at ``p``: for a controller that runs once per sample, whose encoders' quantization inside
    the loop moves the scatter away from the Cramér–Rao bound, the spread of ``opts.repeats``
    simulated repeats (:mod:`identification.repeats`) of one recording of it made by the
    recorder at ``p`` (noise seed ``opts.seed``), linearised at ``p``, exactly as ``identify``
    computes σ at its estimate. None for other controllers (the bound is then the prediction)
    or ``opts.repeats = 0``."""
    from .identify import Problem
    from .parametrization import parse_estimate
    from .statistics import covariance

    if not opts.repeats or opts.controller_period is None or controller_cycles(
            1.0 / opts.sample_rate, opts.controller_period) != 1:
        return None
    ro = recording_options(opts, experiment)
    with tempfile.TemporaryDirectory(prefix="robotau-design-") as tmp:
        path = Path(tmp) / "predicted.csv"
        save_recording(path, *synthesize(p, seed=opts.seed, opts=ro))
        prob = Problem(load_recording(path), p, parse_estimate("unknown"), highpass_hz=opts.highpass_hz)
    z = np.zeros(prob.P)
    J = prob.jacobian(z)
    r = np.asarray(prob.primal_residual(z))
    rep = simulated_repeats(prob, z, J, n=opts.repeats, seed=opts.seed)
    return corrected(z, covariance(J, r), rep)[1]


def recorded_information(paths, p: Params, *, highpass_hz: float | None = None) -> np.ndarray:
    """The Fisher matrix ``(P, P)`` at ``p`` of the recordings ``paths`` (or loaded recordings) in the design's log
    groups: ΣJᵀJ of each recording's noise-scaled residuals as ``identify`` replays it (the
    controller on the recorded encoders where it runs once per sample), with the RK4 steps
    a doubling check accepts at ``p``. What identifying them together with the designed
    experiment's recording adds its information to."""
    from .identify import Problem, _Steps

    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    recs = [r if isinstance(r, Recording) else load_recording(r) for r in paths]
    refuse_copies(recs)
    F = 0.0
    for rec in recs:
        prob = Problem(rec, p, groups, highpass_hz=highpass_hz)
        if prob.measured_feedback:
            steps = _Steps(rec, p, groups, model="lagrange", highpass_hz=highpass_hz, have=prob)
            prob = steps(steps.fine(np.zeros(prob.P), "design point"))
        J = prob.jacobian(np.zeros(prob.P))
        if not np.all(np.isfinite(J)):
            raise DataError(f"{rec.path}: its closed-loop simulation fails at the parameters designed for "
                            "(non-finite sensitivities); is it a recording of this arm?")
        F = F + J.T @ J
    return np.asarray(F)


CHECKPOINT_KEYS = ("fingerprint", "iteration", "n_x", "n_state", "has_best", "best_rank", "history",
                   "elapsed")


def fingerprint(p: Params, opts: DesignOptions, given: np.ndarray | None) -> str:
    """What a design's checkpoint must have been made from: the parameters, every option and
    the information of the recordings given."""
    h = hashlib.sha256()
    h.update(json.dumps({k: float(v) for k, v in p.to_dict().items()}, sort_keys=True).encode())
    h.update(json.dumps(dataclasses.asdict(opts), sort_keys=True, default=str).encode())
    h.update(b"" if given is None else np.ascontiguousarray(given, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def _read_checkpoint(path: Path, fp: str) -> dict | None:
    """The arrays of a design's checkpoint made with fingerprint ``fp``, checked before any work
    (None, said so, where there is none); one that cannot be read, is incomplete or belongs to
    another design is refused, naming it and how to go on."""
    ck = resume_checkpoint(path, fp, CHECKPOINT_KEYS,
                           "design (parameters, options or recordings given differ)")
    if ck is None:
        return None
    n_x, n_state = int(ck["n_x"]), int(ck["n_state"])
    keys = ([f"x{k}" for k in range(n_x)] + [f"s{k}" for k in range(n_state)]
            + ([f"b{k}" for k in range(n_x)] if bool(ck["has_best"]) else []))
    if any(k not in ck for k in keys):
        raise DataError(f"{path}: the checkpoint is incomplete (design state); delete it to start "
                        "over, or run without --resume")
    try:
        ck["history"] = json.loads(str(ck["history"]))
    except ValueError:
        raise DataError(f"{path}: the checkpoint is unreadable (its history); delete it to start "
                        "over, or run without --resume") from None
    return ck


def _adam(d: _Design, x: dict, scale, opts: DesignOptions, bar, hist: list, t0: float, *,
          checkpoint: Path | None = None, fp: str = "",
          resume_from: dict | None = None) -> tuple[tuple | None, dict, int | None, float]:
    """``opts.iterations`` of Adam on the design's criterion from ``x``: the best feasible
    iterate ``(rank, x)`` (None if none was feasible), the last iterate's feasibility, and the
    iteration a resumed run continued from (else None) with the seconds spent before it.
    The rank is the criterion's value or, for the count, the groups within the target first
    (the soft count's value can rise while a group slips past the target). With
    ``checkpoint`` the whole loop state is saved after every iteration (with fingerprint
    ``fp``); ``resume_from``, such a checkpoint's arrays (:func:`_read_checkpoint`), continues
    from it exactly."""
    import optax

    def loss(x):
        return d.objective(x["a"] * scale, x["b"] * scale, x.get("v"))

    step_fn = jax.jit(jax.value_and_grad(loss, has_aux=True))
    opt = optax.adam(opts.learning_rate)
    state = opt.init(x)
    best, feas, it0, elapsed0, resumed_at = None, {}, 0, 0.0, None
    if resume_from is not None:
        ck, path = resume_from, checkpoint
        fresh = x
        x = restore_tree(fresh, [ck[f"x{k}"] for k in range(int(ck["n_x"]))], path)
        state = restore_tree(state, [ck[f"s{k}"] for k in range(int(ck["n_state"]))], path)
        if bool(ck["has_best"]):
            best = (tuple(ck["best_rank"].tolist()),
                    restore_tree(fresh, [ck[f"b{k}"] for k in range(int(ck["n_x"]))], path))
        hist[:] = ck["history"]
        it0, elapsed0 = int(ck["iteration"]), float(ck["elapsed"])
        resumed_at = it0
        bar.update(it0)
    t_base = t0 - elapsed0                      # elapsed times count the interrupted run's too
    for it in range(it0, opts.iterations):
        (val, (info, y, F)), g = step_fn(x)
        val, info = float(val), float(info)
        feas = d.feasibility(x["a"] * scale, x["b"] * scale, y)
        ok = feas["inside_limits"] and feas["saturated_fraction"] < 0.05 and all(
            s <= v * (1 + 1e-6) for s, v in zip(feas["max_speed"], opts.max_speed))
        within = int(np.sum(crb(np.asarray(F)) <= TARGET_REL_STD))
        hist.append({"iteration": it, "objective": val, "information": info,
                     "within_target": within, "feasible": ok, "elapsed_s": time.perf_counter() - t_base})
        rank = (within, info) if opts.criterion == "count" else (info,)
        if ok and (best is None or rank > best[0]):
            best = (rank, x)
        if not all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree_util.tree_leaves(g)):
            log(f"design: non-finite gradient at iteration {it}; stopping with the best so far")
            break
        upd, state = opt.update(g, state, x)
        x = optax.apply_updates(x, upd)
        if checkpoint is not None:
            xs, ss = tree_arrays(x), tree_arrays(state)
            bs = tree_arrays(best[1]) if best is not None else []
            save_checkpoint(checkpoint, fingerprint=fp, iteration=it + 1, n_x=len(xs), n_state=len(ss),
                            has_best=best is not None,
                            best_rank=np.asarray(best[0] if best is not None else (), dtype=np.float64),
                            history=json.dumps(hist), elapsed=time.perf_counter() - t_base,
                            **{f"x{k}": a for k, a in enumerate(xs)}, **{f"s{k}": a for k, a in enumerate(ss)},
                            **{f"b{k}": a for k, a in enumerate(bs)})
        bar.update(1)
        bar.set_postfix_str(f"information {info:.4g}  within 2 % {within}  feasible {ok}")
    return best, feas, resumed_at, elapsed0


def design(p: Params, opts: DesignOptions | None = None, *, given: np.ndarray | None = None,
           progress: bool = True, checkpoint: str | os.PathLike | None = None,
           resume: bool = False) -> dict:
    """The experiment maximising the design's criterion (``opts.criterion``, or the bound of
    ``opts.target``): ``{"trajectory", "before",
    "after", "after_repeats", "history", "feasibility", "wall_s", "resumed_from_iteration"}``
    (before/after: the Cramér–Rao relative σ of every group for the whole experiment, at the
    starting and the designed excitation; after_repeats: :func:`predicted_spread` of the
    designed one, or None).

    ``given``: the Fisher matrix ``(P, P)`` at ``p`` of the recordings already made
    (:func:`recorded_information`), which the experiment's is added to: the criterion is that
    of their sum, ``F_given + F``, the information of identifying all of them together
    (``robotau identify A.csv B.csv``); ``after_together`` is its bound.

    ``checkpoint``: a ``.npz`` file the optimisation's state is saved to after every iteration
    (atomically); with ``resume`` the optimisation continues from it exactly, the same design
    as an uninterrupted run. It must have been made with the same ``p``, ``opts`` and
    ``given``."""
    opts = opts or DesignOptions()
    t0 = time.perf_counter()
    fp = fingerprint(p, opts, given)
    checkpoint = None if checkpoint is None else Path(checkpoint)
    resume_from = _read_checkpoint(checkpoint, fp) if resume and checkpoint is not None else None
    period_n = int(round(opts.duration / opts.periods * opts.sample_rate)) + 1
    t_period = np.arange(period_n) / opts.sample_rate
    d = _Design(p, opts, t_period, given)
    a0, b0, _ = d._init_coeffs(np.random.default_rng(opts.seed))
    scale = jnp.maximum(jnp.sqrt(jnp.mean(a0 ** 2 + b0 ** 2, axis=1, keepdims=True)), 1e-9)
    x = {"a": a0 / scale, "b": b0 / scale}
    if d.with_voltage:
        x["v"] = d.init_voltage()
    v0 = x.get("v")

    hist: list[dict] = []
    bar = progress_bar(opts.iterations, "design", enabled=progress)
    try:
        best, feas, resumed_at, elapsed0 = _adam(d, x, scale, opts, bar, hist, t0, checkpoint=checkpoint,
                                                 fp=fp, resume_from=resume_from)
    finally:
        bar.close()
    if best is None:
        raise RuntimeError("design: no excitation met the limits (joint margin, speed, voltage "
                           f"saturated < 5 % of the time); the last one tried: {feas}; try a longer "
                           "period (fewer --periods), a larger --max-speed or fewer --harmonics")
    a_opt, b_opt = best[1]["a"] * scale, best[1]["b"] * scale
    v_opt = best[1].get("v")
    # the bound of the whole experiment, at the start and at the design
    n_all = int(round(opts.duration * opts.sample_rate)) + 1
    t_all = jnp.asarray(np.arange(n_all) / opts.sample_rate)
    F0, _ = d.whole_fisher(a0, b0, v0, t_all)
    n_opt = d.n_sub
    F1, y1, checks = d.check_steps(a_opt, b_opt, v_opt, t_all)
    if d.n_sub != n_opt:
        log(f"design: optimised with {n_opt} RK4 steps per sample; its bound needs {d.n_sub} "
            f"(doubling {n_opt} moved it by {100 * checks[0]['max_bound_change']:.3g} %)")
    _, _, (a_p, b_p, centre) = _fourier(a_opt, b_opt, d.period, d.centre, d.t)
    traj = FourierTrajectory(np.asarray(a_p), np.asarray(b_p), d.period, np.asarray(centre),
                             quantization_drift(p, opts))
    volt = None if v_opt is None else Multisine(np.asarray(d.freqs), np.asarray(d.phases),
                                                np.exp(np.asarray(v_opt)))
    names = [group_name(g) for g in d.groups]
    modes = oscillatory_modes_hz(d.model, p, d.setup(a_opt, b_opt))
    experiment = Experiment(traj, volt)
    t_rep = time.perf_counter()
    spread = predicted_spread(p, opts, experiment)
    t_rep = time.perf_counter() - t_rep
    if spread is not None:
        log(f"design: predicted spread from {opts.repeats} simulated repeats of the experiment in "
            f"{t_rep:.0f} s")
    return {"trajectory": traj, "experiment": experiment, "names": names,
            "modes_hz": modes,
            "before": crb(np.asarray(F0)), "after": crb(np.asarray(F1)), "after_repeats": spread,
            "after_together": None if given is None else crb(np.asarray(F1) + np.asarray(given)),
            "before_together": None if given is None else crb(np.asarray(F0) + np.asarray(given)),
            "repeats_wall_s": None if spread is None else t_rep,
            "fisher": np.asarray(F1), "history": hist,
            "feasibility": d.feasibility(a_opt, b_opt, y1[:period_n]) | {
                "saturated_fraction_all": saturated_fraction(np.asarray(y1)[:, 6:9], d.umax)},
            "outputs": np.asarray(y1), "t": np.asarray(t_all), "sigma": np.asarray(d.sigma),
            "n_sub": d.n_sub, "integration": {"optimised_substeps_per_sample": n_opt,
                                              "substeps_per_sample": d.n_sub, "step_doubling": checks},
            "wall_s": elapsed0 + time.perf_counter() - t0, "resumed_from_iteration": resumed_at,
            "options": opts}


__all__ = ["CRITERIA", "COUNT_WIDTH", "DesignOptions", "design", "information", "predicted_spread", "quantization_drift",
           "recorded_information", "recording_options"]
