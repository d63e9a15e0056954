"""The window multi-start: per-drive combination of starts, the window itself, and its errors."""

import math
from pathlib import Path

import numpy as np
import pytest

from identification.parametrization import BASE_GROUPS_UNKNOWN
from identification.recording import OUTPUTS, load_recording
from identification.window_starts import DRIVE_SIGNALS, combine, drive_of, head

ROOT = Path(__file__).resolve().parents[1]
REC = ROOT / "data" / "robotau_synthetic_01.csv"


def test_drive_of_follows_the_joint_suffix():
    assert drive_of(("Jmb", "Jp1b")) == "b"
    assert drive_of(("KT2v",)) == "v"
    assert drive_of(("c3h",)) == "h"
    assert drive_of(("m2",)) is None
    assert drive_of(("Izz1",)) is None
    assert drive_of(("Jmb", "Jmh")) is None        # members of two drives: no single drive


def test_each_drive_takes_the_start_that_fits_its_own_signals():
    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN] + [("m2",)]
    P, K, n, S = len(groups), 3, 50, len(OUTPUTS)
    Z = np.arange(K, dtype=float)[:, None] * np.ones((K, P))      # start k: every z = k
    r = np.ones((K, n, S))
    best = {"b": 2, "h": 0, "v": 1}
    for d, k in best.items():
        for c in DRIVE_SIGNALS[d]:
            r[k, :, OUTPUTS.index(c)] = 0.1                      # start k explains drive d best
    costs = np.array([10.0, 5.0, 20.0])                          # overall best: start 1
    z, chosen = combine(groups, list(OUTPUTS), Z, r.reshape(K, -1), costs)
    assert chosen == {"other": 1, **best}
    for i, g in enumerate(groups):
        d = drive_of(g)
        assert z[i] == (best[d] if d else 1), (g, z[i])


def test_a_drive_without_its_signals_keeps_the_overall_best_start():
    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    signals = ["theta_mh", "r", "u_h"]                           # only the radial drive measured
    K, P = 2, len(groups)
    Z = np.array([np.zeros(P), np.ones(P)])
    r = np.ones((K, 10, len(signals)))
    r[1] *= 0.5
    z, chosen = combine(groups, signals, Z, r.reshape(K, -1), np.array([1.0, 3.0]))
    assert chosen == {"other": 0, "h": 1}
    for i, g in enumerate(groups):
        assert z[i] == (1.0 if drive_of(g) == "h" else 0.0)


def test_a_drive_above_its_noise_is_flagged_and_only_its_groups_redrawn():
    from identification.window_starts import NOISE_SD_LIMIT, above_noise, drive_costs, drive_starts

    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN] + [("m2",)]
    rng = np.random.default_rng(0)
    n, S = 2000, len(OUTPUTS)
    r = rng.normal(size=(2, n, S))                              # noise alone: no drive flagged
    h = [OUTPUTS.index(c) for c in DRIVE_SIGNALS["h"]]
    r[1][:, h] *= 1.05                                          # drive h 5 % above its noise
    costs = drive_costs(groups, list(OUTPUTS), r.reshape(2, -1))
    assert set(costs) == {"b", "h", "v"} and all(m == 3 * n for _, m in costs.values())
    np.testing.assert_allclose(costs["h"][0], 0.5 * np.sum(r[:, :, h] ** 2, axis=(1, 2)))
    chosen = {"other": 0, "b": 0, "h": 0, "v": 0}
    assert above_noise(groups, list(OUTPUTS), r.reshape(2, -1), chosen) == {}
    loud = above_noise(groups, list(OUTPUTS), r.reshape(2, -1), dict(chosen, h=1))
    assert list(loud) == ["h"] and loud["h"] > NOISE_SD_LIMIT
    z = rng.normal(size=len(groups))
    C = drive_starts(groups, z, {"h"}, 3.0, 16, rng)
    moved = np.any(C != z, axis=0)
    assert C.shape == (16, len(groups))
    assert all(moved[i] == (drive_of(g) == "h") for i, g in enumerate(groups))
    assert np.all(np.abs(C - z) <= np.log(3.0))


def test_an_arrangement_as_good_on_the_window_is_carried_to_the_longer_fit():
    from identification.window_starts import ALT_COST, ALT_LOG, alternatives, chain_groups

    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    names = ["+".join(g) for g in groups]
    kt1 = names.index(chain_groups("v")[2])
    n, S = 100, len(OUTPUTS)
    v = [OUTPUTS.index(c) for c in DRIVE_SIGNALS["v"]]
    # start 0: the chosen fit; 1: the first belt ×0.4, as good; 2: as good but the same
    # arrangement; 3: another arrangement, clearly worse; 4: another, only just too much worse
    shift = [0.0, math.log(0.4), 0.5 * ALT_LOG, math.log(3.0), math.log(2.0)]
    above = [0.0, 0.3, 0.1, 40.0, 1.01 * ALT_COST]
    Z = np.zeros((len(shift), len(groups)))
    Z[:, kt1] = shift
    r = np.ones((len(shift), n, S))
    for k, a in enumerate(above):
        r[k][:, v] = math.sqrt(1.0 + 2.0 * a / (n * len(v)))
    chosen = {"other": 0, "b": 0, "h": 0, "v": 0}
    alt = alternatives(names, groups, list(OUTPUTS), Z, r.reshape(len(shift), -1), chosen)
    assert list(alt) == ["v"] and alt["v"][0] == 1
    assert math.isclose(alt["v"][1], 0.3, rel_tol=1e-9)
    Z[1, kt1] = 0.0                                             # no other arrangement left within reach
    assert alternatives(names, groups, list(OUTPUTS), Z, r.reshape(len(shift), -1), chosen) == {}


def test_a_drive_far_above_its_noise_is_warned_about():
    from identification.identify import DRIVE_EXCESS_WARN, fit_warnings

    quiet = fit_warnings(1.01, {"r": 1.0}, [10.0], 0, {"b": (1.0, 0.5), "h": (1.001, 2.5)})
    assert quiet == []
    w = fit_warnings(1.02, {"r": 1.05}, [10.0], 0, {"b": (1.0, 0.5), "h": (1.054, 2 * DRIVE_EXCESS_WARN)})
    assert len(w) == 1 and "drive h" in w[0] and "local minimum" in w[0]


def test_a_drive_level_is_noise_alone_within_the_threshold_and_a_missed_oscillation_above_it():
    """drive_levels on noise-scaled residuals of a 30 s recording at 1 kHz: pure noise stays below
    the warning's threshold, in every one of 20 draws; a mirror arrangement of the z drive's
    chain, which leaves a small oscillation it does not explain on that drive's signals (½Σr²
    3 % above the noise's), is warned about, and only that drive."""
    from identification.identify import DRIVE_EXCESS_WARN, drive_levels, fit_warnings

    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    signals = list(OUTPUTS)
    n = 30001
    t = np.arange(n) / 1000.0
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(20):
        levels = drive_levels(groups, signals, rng.normal(size=(n, len(signals))))
        assert set(levels) == {"b", "h", "v"}
        worst = max(worst, max(abs(e) for _, e in levels.values()))
    assert worst < DRIVE_EXCESS_WARN
    r = rng.normal(size=(n, len(signals)))
    # amplitude a on one of the drive's 3 signals adds n·a²/4 to its ½Σr² of 3n/2
    r[:, OUTPUTS.index("theta_mv")] += math.sqrt(4 * 0.03 * 1.5) * np.sin(2 * np.pi * 177.0 * t)
    levels = drive_levels(groups, signals, r)
    assert levels["v"][1] > DRIVE_EXCESS_WARN > max(levels["b"][1], levels["h"][1])
    w = fit_warnings(1.003, {c: 1.0 for c in signals}, [10.0], 0, levels)
    assert len(w) == 1 and w[0].startswith("drive v")


def test_head_keeps_the_first_seconds_and_a_consistent_sidecar():
    rec = load_recording(REC)
    w = head(rec, 0.5)
    assert w.n == int(round(0.5 * rec.sample_rate)) + 1
    assert w.meta["n_samples"] == w.n
    for c, v in rec.columns.items():
        np.testing.assert_array_equal(w.columns[c], v[:w.n])
    assert head(rec, 1e6).n == rec.n and head(rec, 0.0).n == 2


def test_window_needs_several_starts(run_cli, tmp_path):
    rc, obj = run_cli("identify", str(REC), "--estimate", "unknown", "--starts", "1", "--window", "0.5",
                      "--out", str(tmp_path / "R.json"))
    assert rc != 0 and "window" in obj["error"] and "--starts" in obj["error"], obj
    assert not (tmp_path / "R.json").exists()


def test_redistributed_starts_keep_each_chains_inertia_and_move_its_split():
    from identification.parametrization import group_name
    from identification.window_starts import KT1_FACTORS, SHARES, redistributions

    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    names = [group_name(g) for g in groups]
    rng = np.random.default_rng(3)
    g0 = np.exp(rng.normal(size=len(names)))
    z = rng.normal(scale=0.3, size=len(names))
    C = redistributions(names, g0, z)
    assert C.shape == (3 * len(SHARES) * len(KT1_FACTORS), len(names))
    k = 0
    for d in "bhv":
        i1, i2, ik = (names.index(n) for n in (f"Jm{d}+Jp1{d}", f"Jp2{d}+Jp3{d}", f"KT1{d}"))
        total = g0[i1] * np.exp(z[i1]) + g0[i2] * np.exp(z[i2])
        for share in SHARES:
            for kf in KT1_FACTORS:
                c = C[k]
                j1, j2 = g0[i1] * np.exp(c[i1]), g0[i2] * np.exp(c[i2])
                assert np.isclose(j1 + j2, total) and np.isclose(j1 / total, share)
                assert np.isclose(c[ik] - z[ik], np.log(kf))
                others = [i for i in range(len(names)) if i not in (i1, i2, ik)]
                np.testing.assert_array_equal(c[others], z[others])
                k += 1
    assert redistributions(["KT2v", "c3v"], np.ones(2), np.zeros(2)).shape == (0, 2)


def test_window_start_is_the_default_where_the_recording_resolves_the_belt_modes():
    from types import SimpleNamespace

    from identification.identify import _start_defaults
    from identification.replay import loop_setup, oscillatory_modes_hz
    from identification.window_starts import WINDOW_S, WINDOW_SPREAD, WINDOW_STARTS, resolves_belt_modes
    from robotau_jax.models import Lagrange
    from robotau_jax.params import preset

    rec = load_recording(REC)                                  # 200 Hz
    p = preset("thesis_tables")
    modes = oscillatory_modes_hz(Lagrange(), p, loop_setup(rec, p))
    assert 100.0 < max(modes) < 500.0, modes                   # the belts: between the two Nyquists
    assert not resolves_belt_modes(rec, modes)
    fast = SimpleNamespace(sample_rate=1000.0, duration=6.0)
    assert resolves_belt_modes(fast, modes)
    assert not resolves_belt_modes(SimpleNamespace(sample_rate=1000.0, duration=1.0), modes)

    prob = SimpleNamespace(model=Lagrange())
    assert _start_defaults(rec, prob, p, "auto", None, None, "lm") == (None, 4, 1.5)
    assert _start_defaults(rec, prob, p, 0.5, None, None, "lm") == (0.5, WINDOW_STARTS, WINDOW_SPREAD)
    assert _start_defaults(rec, prob, p, 0.5, 3, 2.0, "lm") == (0.5, 3, 2.0)
    assert _start_defaults(rec, prob, p, None, None, 2.0, "lm") == (None, 4, 2.0)
    with pytest.raises(ValueError, match="window_s"):
        _start_defaults(rec, prob, p, -1.0, None, None, "lm")
    assert WINDOW_S > 0


def test_window_start_redraws_the_drive_every_start_missed(monkeypatch):
    """window_start's rounds, with the fits replaced by a landscape whose drive-h basin no
    start or redistribution reaches: the redrawn starts find it, and the other drives keep
    their choice; a basin that nothing reaches is reported after the last round."""
    from types import SimpleNamespace

    from identification import window_starts as W
    from identification.parametrization import group_name

    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    names = [group_name(g) for g in groups]
    h = [i for i, g in enumerate(groups) if drive_of(g) == "h"]
    signals = list(OUTPUTS)
    rec = load_recording(REC)

    def landscape(target):
        def run(prob, Z, **kw):
            Z = np.asarray(Z, float)
            n = prob.rec.n
            noise = np.random.default_rng(Z.shape[0]).normal(size=(Z.shape[0], n, len(signals)))
            off = np.abs(Z[:, h[0]] - target) > 0.3         # the motor's inertia outside its basin
            missed = 3.0 * np.sin(2 * np.pi * 60.0 * prob.rec.t)    # the mode it then misses
            for c in DRIVE_SIGNALS["h"]:
                noise[off, :, OUTPUTS.index(c)] *= 1.5
            noise[off, :, OUTPUTS.index("theta_mh")] += missed
            return {"Z": Z, "final": {"r": noise.reshape(Z.shape[0], -1)}, "scale": np.ones(Z.shape[0]),
                    "iterations": 1, "damping": np.array([1e-3])}
        return run

    problem_at = lambda r: SimpleNamespace(rec=r, groups=groups, names=names, signals=signals,
                                           g0=np.ones(len(groups)), m=r.n * len(signals))
    Z0 = np.zeros((4, len(groups)))
    target = np.log(2.0)          # drive h's basin: the motor side ×2, beyond every redistribution

    class NoMode:                 # a model whose modes none of the drive's groups move
        def __init__(self, win):
            pass

        def own_modes(self, z, idx):
            return np.zeros(0)
    monkeypatch.setattr(W, "ModePlacer", NoMode)
    monkeypatch.setattr(W.solve, "run", landscape(target))
    # this landscape is flat in every group but drive h's motor side, so any two fits would
    # count as arrangements the window cannot tell apart, and the round that searches every
    # drive would choose the other drives among ties (both tested on their own below)
    monkeypatch.setattr(W, "ALT_COST", -1.0)
    monkeypatch.setattr(W, "SEARCH_EVERY_DRIVE", False)
    # the refinement's problem is built for the first √(window·duration) seconds, given the
    # combination it starts from (identify chooses its integration steps there)
    seen = []
    refine_at = lambda r, zc: seen.append((r.duration, np.array(zc))) or problem_at(r)
    z, rep = W.window_start(problem_at, rec, Z0, 0.5, max_iter=5, progress=False, spread=3.0, seed=1,
                            refine_at=refine_at)
    assert len(seen) == 1 and abs(seen[0][0] - np.sqrt(0.5 * rec.duration)) <= 1.0 / rec.sample_rate
    assert np.array_equal(seen[0][1], z) and rep["refined_s"] == seen[0][0]
    assert [list(x["drives"]) for x in rep["redrawn"]][:1] == [["h"]] and rep["above_noise"] == {}
    assert abs(z[h[0]] - target) <= 0.3
    others = [i for i in range(len(groups)) if i not in h]
    assert np.all(z[others] == 0.0)
    assert len(rep["costs"]) == 4 + len(rep["redrawn"]) * W.EXTRA_STARTS + 18
    assert rep["redrawn"][0]["placed"] == 0 and abs(rep["redrawn"][0]["residual_peak_hz"]["h"] - 60.0) < 1.0

    # a mode moved to the residual's peak finds the basin at once: one round, and those starts
    placed, split = [], []

    class Placer(NoMode):
        def own_modes(self, z, idx):
            return np.array([90.0, 140.0])

        def place_split(self, z, i1, i2, g0, f, to):
            split.append((names[i1], names[i2], to))
            return None                                        # no split reaches it

        def place(self, z, idx, f, to):
            placed.append((f, to, list(idx)))
            out = np.array(z, float)
            out[idx] = 0.0
            out[h[0]] = basin if f == 90.0 else basin + 5.0
            return out
    basin = target + 1.0                                        # beyond the redrawn starts (×1.1)
    monkeypatch.setattr(W, "ModePlacer", Placer)
    monkeypatch.setattr(W.solve, "run", landscape(basin))
    z, rep = W.window_start(problem_at, rec, Z0, 0.5, max_iter=5, progress=False, spread=1.1, seed=1)
    assert len(rep["redrawn"]) == 1 and rep["above_noise"] == {}
    assert rep["redrawn"][0]["placed"] == W.PLACED_STARTS and abs(z[h[0]] - basin) <= 0.3
    assert len(placed) == 2 * W.PLACE_FITS and all(abs(to - 60.0) < 1.0 and i == h for _, to, i in placed)
    assert {(a, b) for a, b, _ in split} == {("Jmh+Jp1h", "Jp2h+Jp3h")}
    np.testing.assert_allclose(sorted({round(np.log(to / rep["redrawn"][0]["residual_peak_hz"]["h"]), 6)
                                       for _, _, to in split}), sorted(W.SPLIT_TARGETS), atol=1e-6)
    assert np.all(z[others] == 0.0)

    monkeypatch.setattr(W.solve, "run", landscape(target + 50.0))     # out of every start's reach
    z, rep = W.window_start(problem_at, rec, Z0, 0.5, max_iter=5, progress=False, spread=3.0, seed=1)
    assert len(rep["redrawn"]) == W.EXTRA_ROUNDS and list(rep["above_noise"]) == ["h"]


def _same_noise_landscape(scale_rows):
    """The 24 base groups and the pieces of a window_start landscape in which every fit ends
    where it starts with the same noise, each fit's residual columns scaled by
    ``scale_rows(prob, Z, R)`` (in place): ``(groups, names, kt1, v, signals, rec, problem_at,
    run)``, ``kt1`` drive v's first belt, ``v`` its signals' columns."""
    from types import SimpleNamespace

    from identification import window_starts as W
    from identification.parametrization import group_name

    groups = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
    names = [group_name(g) for g in groups]
    kt1 = names.index(W.chain_groups("v")[2])
    v = [OUTPUTS.index(c) for c in DRIVE_SIGNALS["v"]]
    signals = list(OUTPUTS)
    rec = load_recording(REC)

    def run(prob, Z, **kw):
        Z = np.asarray(Z, float)
        noise = np.random.default_rng(0).normal(size=(prob.rec.n, len(signals)))
        R = np.repeat(noise[None], Z.shape[0], axis=0)
        scale_rows(prob, Z, R)
        return {"Z": Z, "final": {"r": R.reshape(Z.shape[0], -1)}, "scale": np.ones(Z.shape[0]),
                "iterations": 1, "damping": np.full(Z.shape[0], 1e-3)}

    problem_at = lambda r: SimpleNamespace(rec=r, groups=groups, names=names, signals=signals,
                                           g0=np.ones(len(groups)), m=r.n * len(signals))
    return groups, names, kt1, v, signals, rec, problem_at, run


def test_the_window_searches_every_drive_once_and_finds_a_basin_no_start_reached(monkeypatch):
    """A landscape in which every start and redistribution ends with drive v's first belt
    outside the truth's basin (at ×0.37), its signals only 1 % above the noise, which neither
    test flags: the round that searches every drive reaches it; the flat drives b and h keep
    their choice. Without that round the drive stays where the starts left it."""
    from identification import window_starts as W

    target = -1.0

    def outside(prob, Z, R):
        for k in range(Z.shape[0]):
            if abs(Z[k, kt1] - target) > 0.3:
                R[k][:, v] *= 1.01
    groups, names, kt1, v, signals, rec, problem_at, run = _same_noise_landscape(outside)
    Z0 = np.zeros((4, len(groups)))
    monkeypatch.setattr(W.solve, "run", run)
    monkeypatch.setattr(W, "ALT_COST", -1.0)      # flat but in KT1v: every pair of fits would count
    z, rep = W.window_start(problem_at, rec, Z0, 0.5, max_iter=5, progress=False, spread=3.0, seed=1)
    first = rep["redrawn"][0]
    assert first["searched"] == ["b", "h", "v"] and first["drives"] == {} and first["unsettled"] == {}
    assert len(rep["redrawn"]) == 1 and rep["above_noise"] == {}
    assert abs(z[kt1] - target) <= 0.3 and list(first["improved"]) == ["v"] and first["improved"]["v"] > 0
    others = [i for i, g in enumerate(groups) if drive_of(g) != "v"]
    assert np.all(z[others] == 0.0)

    monkeypatch.setattr(W, "SEARCH_EVERY_DRIVE", False)
    z, rep = W.window_start(problem_at, rec, Z0, 0.5, max_iter=5, progress=False, spread=3.0, seed=1)
    assert rep["redrawn"] == [] and abs(z[kt1] - target) > 0.3


def test_window_start_lets_the_longer_fit_choose_between_arrangements_the_window_cannot_tell_apart(monkeypatch):
    """A landscape in which drive v's first belt at ×0.4 (its inertias kept) fits the window a
    little better than the right arrangement and the first seconds far worse: both go to the longer fit, which keeps the
    right one; the other drives are unchanged."""
    from identification import window_starts as W

    wrong, mids, chain = math.log(0.4), [], {}

    def arrangements(prob, Z, R):
        longer = prob.rec.duration > 1.0
        if longer:
            mids.append(Z)
        for k in range(Z.shape[0]):
            x = Z[k, chain["v"]] - np.eye(3)[2] * wrong
            if np.max(np.abs(x)) < 0.1:
                R[k][:, v] *= 1.5 if longer else 0.999
            elif np.max(np.abs(Z[k, chain["v"]])) > 0.1:
                R[k][:, v] *= 2.0
            for d in "bh":                          # one basin each, at the start
                if np.max(np.abs(Z[k, chain[d]])) > 0.1:
                    R[k][:, [OUTPUTS.index(c) for c in DRIVE_SIGNALS[d]]] *= 2.0
    groups, names, kt1, v, signals, rec, problem_at, run = _same_noise_landscape(arrangements)
    chain.update({d: [names.index(k) for k in W.chain_groups(d)] for d in "bhv"})
    Z0 = np.zeros((4, len(groups)))
    Z0[1:3, kt1] = wrong
    monkeypatch.setattr(W.solve, "run", run)
    z, rep = W.window_start(problem_at, rec, Z0, 0.5, max_iter=5, progress=False, spread=3.0, seed=1)
    # the window keeps the wrong one, looks again for that drive, and passes both on
    assert abs(mids[0][0][kt1] - wrong) < 0.1
    assert [(x["drives"], list(x["unsettled"])) for x in rep["redrawn"]] == [({}, ["v"])] * W.EXTRA_ROUNDS
    assert list(rep["alternatives"]) == ["v"] and rep["alternatives"]["v"]["chosen"] == "alternative"
    assert len(mids) == 1 and mids[0].shape[0] == 2
    assert abs(z[kt1]) < 0.1
    others = [i for i, g in enumerate(groups) if drive_of(g) != "v"]
    np.testing.assert_array_equal(z[others], mids[0][0][others])


def test_identify_warns_at_once_when_the_window_leaves_a_drive_above_its_noise(monkeypatch):
    from identification import identify as I

    def window_start(problem_at, rec, Z0, window_s, **kw):
        return Z0[0], {"samples": 101, "chosen": {"other": 0}, "redrawn": [], "refined_s": None,
                       "above_noise": {"h": 37.4}, "damping": None}
    monkeypatch.setattr(I, "window_start", window_start)
    out = I.identify(REC, estimate="KT2h", window_s=0.5, n_starts=2, max_iter=2, progress=False, repeats=0)
    assert "drive h's signals 37 standard deviations above their noise" in out["warnings"][0]
    assert out["window_start"]["above_noise"] == {"h": 37.4}


def test_an_identification_interrupted_after_its_window_resumes_without_its_fits(tmp_path, monkeypatch):
    """Ctrl-C in the whole recording's fit, after the window's fits: ``--resume`` starts that
    fit from the window's start kept in R.json.ckpt.window.npz, without fitting the window
    again, to the result of the run not interrupted (which leaves no checkpoint behind); a
    window checkpoint of another run, or one that cannot be read, is refused, naming it."""
    from identification import io
    from identification import identify as I

    calls = []

    def window_start(problem_at, rec, Z0, window_s, **kw):
        calls.append(window_s)
        return Z0[0] + 0.01, {"samples": 101, "chosen": {"other": 0}, "redrawn": [], "refined_s": None,
                              "above_noise": {}, "damping": 1e-3}
    monkeypatch.setattr(I, "window_start", window_start)
    kw = dict(estimate="KT2h", window_s=0.5, n_starts=2, max_iter=2, progress=False, repeats=0)
    whole = I.identify(REC, out=tmp_path / "W.json", **kw)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["W.json"]

    real_run = I.solve.run

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(I.solve, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        I.identify(REC, out=tmp_path / "R.json", **kw)
    wck = tmp_path / "R.json.ckpt.window.npz"
    assert wck.is_file() and not (tmp_path / "R.json").exists()
    monkeypatch.setattr(I.solve, "run", real_run)
    kept = wck.read_bytes()

    with pytest.raises(ValueError, match="R.json.ckpt.window.npz: checkpoint belongs to a different run"):
        I.identify(REC, out=tmp_path / "R.json", resume=True, **{**kw, "max_iter": 3})
    wck.write_bytes(b"not a checkpoint")
    with pytest.raises(io.DataError, match="R.json.ckpt.window.npz: the checkpoint is unreadable"):
        I.identify(REC, out=tmp_path / "R.json", resume=True, **kw)

    wck.write_bytes(kept)
    calls.clear()
    again = I.identify(REC, out=tmp_path / "R.json", resume=True, **kw)
    assert calls == [] and not wck.exists()
    assert again["groups"] == whole["groups"] and again["window_start"] == whole["window_start"]
    assert again["integration"] == whole["integration"]
