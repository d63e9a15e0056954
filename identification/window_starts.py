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
3. the whole recording is then fitted from that combination, as one start.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import solve

DRIVE_SIGNALS = {"b": ("theta_mb", "theta", "u_b"),
                 "h": ("theta_mh", "r", "u_h"),
                 "v": ("theta_mv", "z", "u_v")}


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


def combine(names_groups, signals, Z: np.ndarray, r: np.ndarray, costs: np.ndarray) -> tuple[np.ndarray, dict]:
    """The combined start from window fits ``Z`` (K, P) with noise-scaled residuals ``r``
    (K, n·S, signals in the order ``signals``) and total costs ``costs`` (K,): ``(z, chosen)``
    with ``chosen[drive]`` the start each drive's groups come from."""
    K = Z.shape[0]
    R = r.reshape(K, -1, len(signals))
    overall = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    z = np.array(Z[overall], float)
    chosen = {"other": overall}
    for d, cols in DRIVE_SIGNALS.items():
        idx = [i for i, g in enumerate(names_groups) if drive_of(g) == d]
        present = [signals.index(c) for c in cols if c in signals]
        if not idx or not present:
            continue
        cost_d = np.sum(R[:, :, present] ** 2, axis=(1, 2))
        k = int(np.argmin(np.where(np.isfinite(cost_d), cost_d, np.inf)))
        z[idx] = Z[k][idx]
        chosen[d] = k
    return z, chosen


def window_start(problem_at, rec, Z0: np.ndarray, window_s: float, *, max_iter: int,
                 progress: bool) -> tuple[np.ndarray, dict]:
    """Fit the starts ``Z0`` to ``rec``'s first ``window_s`` seconds (``problem_at(rec)`` builds
    the problem, each start's prior centred on itself) and combine them per drive:
    ``(z, report)``."""
    win = problem_at(head(rec, window_s))
    run = solve.run(win, Z0, optimizer="lm", max_iter=max_iter, lr=0.0, checkpoint=None,
                    resume=False, progress=progress, callback=None, fingerprint="",
                    prior_center=Z0)
    r = run["final"]["r"][:, :win.m] / run["scale"][:, None]
    costs = 0.5 * np.sum(r ** 2, axis=1)
    z, chosen = combine(win.groups, list(win.signals), run["Z"], r, costs)
    return z, {"seconds": float(win.rec.duration), "samples": int(win.rec.n),
               "costs": [float(c) for c in costs], "chosen": chosen}


__all__ = ["DRIVE_SIGNALS", "combine", "drive_of", "head", "window_start"]
