r"""Multi-start on a short window with the start chosen per drive.

Output error on a fast sampled recording is sharply multimodal in the stiffnesses and inertias
of a drive's belts: a mode a few tens of percent off in frequency puts the fit in the basin of
another arrangement of the two-mass chain (shaft inertia moved to the motor, the belt softened
to keep a resonance), and from there no local method returns. The three drives of the arm are
nearly independent in the data (each has its own encoder, link position and voltage), so
starts that go wrong on different drives can be combined:

1. every start is fitted to the first ``window_s`` seconds of the recording (cheap: a fraction
   of the samples, all starts vmapped);
2. for each drive, the start whose window fit explains that drive's own signals best (the sum
   of squares of its motor encoder, link position and voltage residuals) gives that drive's
   groups; groups of no drive (e.g. ``m2``) come from the start with the lowest total cost;
3. the inertia of each drive's motor side and intermediate shaft is redistributed in the
   combination (motor share :data:`SHARES` of their sum, first belt × :data:`KT1_FACTORS`) and
   these candidates are fitted to the window too: a two-mass chain has a mirror minimum (the
   shaft's inertia moved to the motor and the first belt softened to keep the resonance) that
   every start near it falls into, and which the redistributed starts leave;
4. each drive's groups are chosen again among all window fits;
5. every drive is searched once more, the combination fitted again from :data:`EXTRA_STARTS`
   starts with each drive's groups drawn within the spread around its chosen fit's (a chain's
   wrong arrangement can fit the window within its noise, and the tests below then flag
   nothing); a drive whose best window fit still leaves its signals above their noise (its half sum of
   squares more than :data:`NOISE_SD_LIMIT` standard deviations above the ``n/2`` that noise
   alone gives, n the drive's residuals) misses a belt mode, or sits in another arrangement
   of its chain, which the starts and redistributions all missed: the combination is fitted
   again (:data:`EXTRA_STARTS` starts, up to :data:`EXTRA_ROUNDS` rounds counting the one
   for every drive) from that drive's
   best fits with a mode moved near the peak of the drive's residual spectrum, by its groups
   or by the split of its inertia (:mod:`identification.mode_placement`, up to
   :data:`PLACED_STARTS`) and with the drive's
   groups drawn within the spread around its current values (the rest), and each drive
   chosen again (the choice only improves); so is a drive whose window fits hold another
   arrangement of its chain nearly as good as its best (:func:`alternatives`), with drawn
   starts only: half a second can leave two arrangements of a chain within a few tenths of
   each other, both near the noise, which only a longer part of the recording tells apart;
6. on a recording much longer than the window that combination is fitted to its first
   √(window·duration) seconds (a few seconds, at a fraction of the whole recording's cost per
   iteration, where the window left each drive's groups tens of their final σ away), beside
   the combination with each such drive's other arrangement if one is still left, each drive
   chosen again from those fits; the whole recording is then fitted from there, as one start.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import parallel, solve
from .mode_placement import MIN_CYCLES, ModePlacer, residual_peak_hz

SHARES = (0.35, 0.5, 0.65)     # motor side's share of motor + intermediate-shaft inertia
KT1_FACTORS = (0.5, 2.0)       # first belt's stiffness, relative to the combination's
# The window fits only have to reach their basins' floors for the per-drive choice; the
# vmapped batch runs until its slowest member stops, and a start stuck in a poor basin creeps
# on for the whole iteration cap (on a 30 s, 1 kHz recording from ×3 starts the best window
# costs settle by iteration ~40, the stragglers ran to 150).
WINDOW_MAX_ITER = 40
# The default for a recording that resolves the belt modes (:func:`resolves_belt_modes`): the
# starts spread over the ×[1/3, 3] a stiffness or inertia guessed from a datasheet can be off
WINDOW_S = 0.5
WINDOW_STARTS = 8
WINDOW_SPREAD = 3.0
# A chain's local minima lie along the motor/shaft inertia ratio, some tens of percent apart,
# so starts drawn around the drive's current (wrong) values straddle the right one (truth 101
# of benchmarks/experiment_design_truths.json: all 26 window fits missed the radial drive's
# basin, one round of these starts found it)
EXTRA_STARTS = 16
EXTRA_ROUNDS = 2
# ... and the first of those rounds runs for every drive: a chain's wrong arrangement can fit the
# window within its noise (truth seed 110 of benchmarks/experiment_design_truths_more.json: the
# z drive flagged by neither test, the round lowers its best window fit by 20 in ½Σr², a basin
# none of the 8 starts and 18 redistributions had reached; the whole recording's fit from the
# other one took 56 iterations, benchmarks/step_extension.json)
SEARCH_EVERY_DRIVE = True
# Of those, the most that come from moving a mode near the residual's peak (each of the drive's
# best PLACE_FITS distinct fits, each of its modes); the rest are drawn
PLACED_STARTS = 8
PLACE_FITS = 4
DISTINCT_LOG = 0.05            # fits closer than this in every log group are one minimum
# The residual's peak is the excitation line the missed mode amplifies most: near the mode,
# not at it, and a start whose mode sits a little below the true one finds its basin more
# often than one above it; so the split of the inertia places the mode at these offsets (log)
# from the peak, leaning downwards
SPLIT_TARGETS = (-0.25, -0.2, -0.15, -0.1, -0.05, 0.0, 0.05)
# A window fit in the right basin leaves each drive's ½Σr² within a few standard deviations
# √(n/2) of n/2 (the coarse integration adds to them); a mirror minimum sits further above
# (`redrawn` in the result says by how much)
NOISE_SD_LIMIT = 4.0
# Half a second of a recording can leave two arrangements of a chain (the shaft's inertia moved
# to the motor, the first belt softened) with costs within a few tenths of each other (truth seed
# 113 of benchmarks/experiment_design_truths_more.json: 0.26), which a longer part of the
# recording tells apart: a drive with a distinct window fit (its chain groups this far apart in
# log) within this much of its best ½Σr² is searched again, and if such a pair is still left,
# both go to the first seconds' fit and the drive is chosen there
ALT_COST = 5.0
ALT_LOG = 0.25
DRIVE_SIGNALS = {"b": ("theta_mb", "theta", "u_b"),
                 "h": ("theta_mh", "r", "u_h"),
                 "v": ("theta_mv", "z", "u_v")}


def resolves_belt_modes(rec, modes_hz) -> bool:
    """Whether ``rec`` sees every oscillatory mode ``modes_hz`` of the closed loop, the belts'
    among them (its Nyquist frequency above the highest), and lasts long enough (8 windows of
    :data:`WINDOW_S`) for the window to be a small part of it: the recordings whose fit is
    multimodal in the belts, and for which :func:`window_start` is the default."""
    return bool(modes_hz) and max(modes_hz) < 0.5 * rec.sample_rate and rec.duration >= 8 * WINDOW_S


def head(rec, seconds: float):
    """The recording's first ``seconds`` (at least two samples)."""
    n = int(np.searchsorted(rec.t, rec.t[0] + seconds, side="right"))
    n = max(2, min(n, rec.n))
    return dataclasses.replace(rec, columns={k: np.asarray(v)[:n] for k, v in rec.columns.items()},
                               meta=dict(rec.meta, n_samples=n))


def drive_of(group) -> str | None:
    """The drive (``b``, ``h``, ``v``) a group of parameters belongs to, by the thesis's joint
    suffix of its members; None for a parameter of no drive."""
    ends = {n[-1] for n in group}
    return ends.pop() if len(ends) == 1 and ends <= set(DRIVE_SIGNALS) else None


def drive_groups(names_groups, drives) -> list[int]:
    """The indices of the groups that belong to any of ``drives`` (a drive's letter, or a
    collection of them; :func:`drive_of`)."""
    drives = set(drives)
    return [i for i, g in enumerate(names_groups) if drive_of(g) in drives]


def drive_costs(names_groups, signals, r: np.ndarray) -> dict:
    """Each drive's ½Σr² over its own signals, ``{drive: ((K,) costs, n residuals)}``, from
    noise-scaled residuals ``r`` (K, n·S, signals in the order ``signals``); drives with no
    estimated group or no signal are left out."""
    R = r.reshape(r.shape[0], -1, len(signals))
    out = {}
    for d, cols in DRIVE_SIGNALS.items():
        present = [signals.index(c) for c in cols if c in signals]
        if present and any(drive_of(g) == d for g in names_groups):
            out[d] = (0.5 * np.sum(R[:, :, present] ** 2, axis=(1, 2)), R.shape[1] * len(present))
    return out


def combine(names_groups, signals, Z: np.ndarray, r: np.ndarray, costs: np.ndarray) -> tuple[np.ndarray, dict]:
    """The combined start from window fits ``Z`` (K, P) with noise-scaled residuals ``r``
    (K, n·S, signals in the order ``signals``) and total costs ``costs`` (K,): ``(z, chosen)``
    with ``chosen[drive]`` the start each drive's groups come from."""
    overall = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    z = np.array(Z[overall], float)
    chosen = {"other": overall}
    for d, (cost_d, _) in drive_costs(names_groups, signals, r).items():
        idx = drive_groups(names_groups, d)
        k = int(np.argmin(np.where(np.isfinite(cost_d), cost_d, np.inf)))
        z[idx] = Z[k][idx]
        chosen[d] = k
    return z, chosen


def above_noise(names_groups, signals, r: np.ndarray, chosen: dict) -> dict:
    """The drives whose chosen window fit leaves their signals above the noise: ``{drive:
    standard deviations above n/2}`` for those more than :data:`NOISE_SD_LIMIT` above."""
    out = {}
    for d, (cost_d, n) in drive_costs(names_groups, signals, r).items():
        excess = (cost_d[chosen[d]] - n / 2) / math.sqrt(n / 2)
        if not excess <= NOISE_SD_LIMIT:
            out[d] = float(excess)
    return out


def drive_starts(names_groups, z: np.ndarray, drives, spread: float, n: int, rng) -> np.ndarray:
    """``n`` starts from ``z`` with the groups of each of ``drives`` drawn log-uniformly
    within ×[1/spread, spread] of their values in ``z``, the other groups kept."""
    idx = drive_groups(names_groups, drives)
    C = np.tile(np.asarray(z, float), (n, 1))
    C[:, idx] += rng.uniform(-math.log(spread), math.log(spread), size=(n, len(idx)))
    return C


def chain_groups(d: str) -> tuple[str, str, str]:
    """Drive ``d``'s two-mass chain as base groups: motor side, intermediate shaft, first belt."""
    return f"Jm{d}+Jp1{d}", f"Jp2{d}+Jp3{d}", f"KT1{d}"


def placed_starts(placer: ModePlacer, win, Z: np.ndarray, r: np.ndarray, z: np.ndarray, chosen: dict,
                  drives, n: int) -> tuple[np.ndarray, dict]:
    """Up to ``n`` starts from ``z`` in which each of ``drives`` takes the groups of one of its
    best distinct window fits (``Z``, residuals ``r``; at most :data:`PLACE_FITS`) with one of
    its modes moved near the peak f* of its residual spectrum at the chosen fit
    (:mod:`identification.mode_placement`): to f* along the shortest path in the drive's groups,
    and to f*·exp(each of :data:`SPLIT_TARGETS`) by the split of its motor-side and
    intermediate-shaft inertia alone. The drives' starts are combined row by row (the drives
    are fitted independently). Returns ``(starts, {drive: peak Hz})``."""
    signals = list(win.signals)
    R = r.reshape(r.shape[0], -1, len(signals))
    costs = drive_costs(win.groups, signals, r)
    g0 = np.asarray(win.g0)
    rows, peaks = [], {}
    min_hz = MIN_CYCLES / win.rec.duration
    for d in drives:
        cols = [signals.index(c) for c in DRIVE_SIGNALS[d] if c in signals]
        peak = residual_peak_hz(R[chosen[d]][:, cols], win.rec.sample_rate, min_hz)
        if peak is None:
            continue
        peaks[d] = peak
        idx = np.array(drive_groups(win.groups, d))
        split = [win.names.index(k) for k in chain_groups(d)[:2] if k in win.names]
        cost_d = np.where(np.isfinite(costs[d][0]), costs[d][0], np.inf)
        seen: list = []
        placed = []
        for k in np.argsort(cost_d):
            if len(seen) == PLACE_FITS or len(placed) >= n or not np.isfinite(cost_d[k]):
                break
            if any(np.max(np.abs(Z[k][idx] - s)) < DISTINCT_LOG for s in seen):
                continue
            seen.append(Z[k][idx])
            c = np.array(z, float)
            c[idx] = Z[k][idx]
            for f in placer.own_modes(c, idx):
                if f < min_hz:
                    continue
                tries = [placer.place(c, idx, float(f), peak)]
                if len(split) == 2:
                    tries += [placer.place_split(c, *split, g0, float(f), peak * math.exp(t))
                              for t in SPLIT_TARGETS]
                placed += [p[idx] for p in tries if p is not None]
        for i, zd in enumerate(placed[:n]):
            if i == len(rows):
                rows.append(np.array(z, float))
            rows[i][idx] = zd
    return np.array(rows).reshape(-1, len(z)), peaks


def redistributions(names, g0: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Starts from ``z`` with one drive's motor-side and intermediate-shaft inertia
    redistributed (their sum kept, the motor's share each of :data:`SHARES`) and its first
    belt's stiffness × each of :data:`KT1_FACTORS`; none for a drive whose groups are not
    estimated as ``Jm+Jp1``, ``Jp2+Jp3``, ``KT1``."""
    out = []
    for d in DRIVE_SIGNALS:
        keys = chain_groups(d)
        if not all(k in names for k in keys):
            continue
        i1, i2, ik = (names.index(k) for k in keys)
        total = g0[i1] * np.exp(z[i1]) + g0[i2] * np.exp(z[i2])
        for share in SHARES:
            for kf in KT1_FACTORS:
                c = np.array(z, float)
                c[i1] = np.log(share * total / g0[i1])
                c[i2] = np.log((1.0 - share) * total / g0[i2])
                c[ik] = z[ik] + np.log(kf)
                out.append(c)
    return np.array(out).reshape(-1, len(z))


def alternatives(names, names_groups, signals, Z: np.ndarray, r: np.ndarray, chosen: dict) -> dict:
    """For each drive, the window fit of another arrangement of its chain as good as its chosen
    one: ``{drive: (start, ½Σr² above the chosen fit's)}`` for the lowest-cost fit whose chain
    groups (:func:`chain_groups`) differ from the chosen fit's by more than :data:`ALT_LOG` in
    log and whose drive cost is within :data:`ALT_COST` of it (window fits ``Z`` (K, P),
    noise-scaled residuals ``r``, ``chosen`` as :func:`combine` returns it; ``names`` the
    groups' names)."""
    out = {}
    for d, (cost_d, _) in drive_costs(names_groups, signals, r).items():
        ch = [names.index(k) for k in chain_groups(d) if k in names]
        if not ch:
            continue
        best = chosen[d]
        far = np.max(np.abs(Z[:, ch] - Z[best, ch]), axis=1) > ALT_LOG
        gap = np.where(far & np.isfinite(cost_d), cost_d - cost_d[best], np.inf)
        k = int(np.argmin(gap))
        if gap[k] <= ALT_COST:
            out[d] = (k, float(gap[k]))
    return out


def window_start(problem_at, rec, Z0: np.ndarray, window_s: float, *, max_iter: int,
                 progress: bool, spread: float = WINDOW_SPREAD, seed: int = 0,
                 refine_at=None) -> tuple[np.ndarray, dict]:
    """Fit the starts ``Z0`` to ``rec``'s first ``window_s`` seconds (``problem_at(rec)`` builds
    the problem, each start's prior centred on itself), combine them per drive, fit the
    redistributed combinations too and combine all, then redraw (within ``spread``) every drive
    once, and again the drives still above their noise or left with two arrangements as good
    (:func:`alternatives`); then
    fit the result to the first √(window_s·duration) seconds, beside the other arrangement of
    any drive still so left, and choose each drive there (``refine_at(rec, z)`` builds that
    problem, given the combination ``z``; default ``problem_at``): ``(z, report)``."""
    win = problem_at(head(rec, window_s))
    part = parallel.parts(Z0.shape[0])[1]       # both batches through one compiled function

    def fit(Z):
        run = solve.run(win, Z, optimizer="lm", max_iter=min(max_iter, WINDOW_MAX_ITER), lr=0.0, checkpoint=None,
                        resume=False, progress=progress, callback=None, fingerprint="",
                        prior_center=Z, part=part)
        r = run["final"]["r"][:, :win.m] / run["scale"][:, None]
        return run["Z"], r, 0.5 * np.sum(r ** 2, axis=1)

    Z, r, costs = fit(Z0)
    z, _ = combine(win.groups, list(win.signals), Z, r, costs)
    C = redistributions(win.names, np.asarray(win.g0), z)
    if len(C):
        Zc, rc, cc = fit(C)
        Z, r, costs = np.concatenate([Z, Zc]), np.concatenate([r, rc]), np.concatenate([costs, cc])
    z, chosen = combine(win.groups, list(win.signals), Z, r, costs)
    rng = np.random.default_rng(seed + 1)
    rounds = []
    placer = None
    every = [d for d in DRIVE_SIGNALS if drive_groups(win.groups, d)]
    for k in range(EXTRA_ROUNDS):
        loud = above_noise(win.groups, list(win.signals), r, chosen)
        unsure = {d: gap for d, (_, gap) in alternatives(win.names, win.groups, list(win.signals), Z, r,
                                                        chosen).items() if d not in loud}
        # the first round searches every drive: a chain's wrong arrangement can fit the window
        # within its noise, below anything the two tests can flag (SEARCH_EVERY_DRIVE)
        searched = [d for d in every if d in loud or d in unsure or (k == 0 and SEARCH_EVERY_DRIVE)]
        if not searched:
            break
        P, peaks = np.zeros((0, Z.shape[1])), {}
        if loud:
            placer = placer or ModePlacer(win)
            P, peaks = placed_starts(placer, win, Z, r, z, chosen, loud, PLACED_STARTS)
        X = np.concatenate([P, drive_starts(win.groups, z, searched, spread, EXTRA_STARTS - len(P), rng)])
        before = {d: c[chosen[d]] for d, (c, _) in drive_costs(win.groups, list(win.signals), r).items()}
        Zx, rx, cx = fit(X)
        Z, r, costs = np.concatenate([Z, Zx]), np.concatenate([r, rx]), np.concatenate([costs, cx])
        z, chosen = combine(win.groups, list(win.signals), Z, r, costs)
        after = {d: c[chosen[d]] for d, (c, _) in drive_costs(win.groups, list(win.signals), r).items()}
        rounds.append({"drives": loud, "unsettled": unsure, "searched": searched, "starts": EXTRA_STARTS,
                       "placed": int(len(P)), "residual_peak_hz": peaks,
                       "improved": {d: float(before[d] - after[d]) for d in searched
                                    if d in after and after[d] < before[d]}})
    loud = above_noise(win.groups, list(win.signals), r, chosen)
    refined, its, damping, alt, kept = None, 0, None, {}, {}
    mid_s = math.sqrt(window_s * rec.duration)
    if mid_s <= rec.duration / 2:
        mid = (problem_at(head(rec, mid_s)) if refine_at is None
               else refine_at(head(rec, mid_s), z))
        alt = alternatives(win.names, win.groups, list(win.signals), Z, r, chosen)
        Zm = np.array([z] * (2 if alt else 1))
        for d, (k, _) in alt.items():
            idx = drive_groups(win.groups, d)
            Zm[1, idx] = Z[k][idx]
        run = solve.run(mid, Zm, optimizer="lm", max_iter=max_iter, lr=0.0, checkpoint=None,
                        resume=False, progress=progress, callback=None, fingerprint="")
        refined, its = float(mid.rec.duration), int(run["iterations"])
        rm = run["final"]["r"][:, :mid.m] / run["scale"][:, None]
        z, kept = combine(mid.groups, list(mid.signals), np.asarray(run["Z"]), rm, 0.5 * np.sum(rm ** 2, axis=1))
        damping = float(np.min(np.asarray(run["damping"]).reshape(-1)))
    return z, {"seconds": float(win.rec.duration), "samples": int(win.rec.n),
               "starts": int(Z0.shape[0]), "redistributed": int(len(C)),
               "costs": [float(c) for c in costs], "chosen": chosen,
               "redrawn": rounds, "above_noise": loud,
               "refined_s": refined, "refine_iterations": its, "damping": damping,
               "alternatives": {d: {"start": k, "window_cost_above": gap,
                                    "chosen": "alternative" if kept.get(d) == 1 else "window's best"}
                                for d, (k, gap) in alt.items()}}


__all__ = ["ALT_COST", "ALT_LOG", "DRIVE_SIGNALS", "EXTRA_ROUNDS", "EXTRA_STARTS", "KT1_FACTORS", "NOISE_SD_LIMIT", "PLACED_STARTS",
           "PLACE_FITS", "SEARCH_EVERY_DRIVE", "SHARES", "SPLIT_TARGETS", "WINDOW_MAX_ITER", "WINDOW_S", "WINDOW_SPREAD", "WINDOW_STARTS",
           "above_noise", "alternatives", "chain_groups", "combine", "drive_costs", "drive_groups", "drive_of", "drive_starts", "head", "placed_starts",
           "redistributions", "resolves_belt_modes", "window_start"]
