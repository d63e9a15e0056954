"""Identification from several recordings of the same arm at once."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from identification.identify import Problem
from identification.joint import Joint
from identification.recording import load_recording

ROOT = Path(__file__).resolve().parents[1]
TRUTH = ROOT / "data" / "robotau_synthetic_01_true_params.json"
GROUPS = "KT2v,KT1h,Jmv+Jp1v"
TRUE = {n: v["value"] for n, v in json.loads(TRUTH.read_text())["parameters"].items()}


@pytest.fixture(scope="module")
def two_recordings(tmp_path_factory):
    """Two 1 s, 1 kHz recordings of the same arm with a sampled PID on quantized encoders, each
    with its own excitation, and a guess off the truth."""
    from identification.experiment import Experiment
    from identification.recording import save_recording
    from identification.synthesis import FourierTrajectory, RecordOptions, synthesize
    from robotau_jax.params import load_params

    tmp = tmp_path_factory.mktemp("joint")
    p = load_params(TRUTH)
    paths = []
    for k in range(2):
        traj = FourierTrajectory.random(np.random.default_rng(10 + k), 1.0, 3, (0.3, 0.05, 0.05))
        ro = RecordOptions(duration=1.0, sample_rate=1000.0, controller_period=1e-3,
                           excitation=Experiment(traj), motor_counts_per_rev=1024)
        cols, meta = synthesize(p, seed=20 + k, opts=ro)
        paths.append(save_recording(tmp / f"rec{k + 1}.csv", cols, meta)[0])
    guess = {n: float(getattr(p, n)) * f for n, f in (("KT2v", 1.3), ("KT1h", 1 / 1.3), ("Jmv", 1.2))}
    (tmp / "guess.json").write_text(json.dumps({**TRUE, **guess}))
    return tmp, paths, p


def test_joint_residuals_are_the_recordings_residuals_one_after_the_other(two_recordings):
    tmp, paths, p = two_recordings
    groups = [("KT2v",), ("KT1h",), ("Jmv", "Jp1v")]
    probs = [Problem(load_recording(x), p, groups) for x in paths]
    joint = Joint(probs)
    z = np.array([0.1, -0.05, 0.02])
    r = np.asarray(joint.primal_residual(z))
    parts = [np.asarray(q.primal_residual(z)) for q in probs]
    assert joint.m == r.size == sum(x.size for x in parts)
    np.testing.assert_array_equal(r, np.concatenate(parts))
    for got, want in zip(joint.split(r), parts):
        np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="same groups"):
        Joint([probs[0], Problem(load_recording(paths[1]), p, groups[:2])])


def test_two_recordings_identified_together_determine_more_than_either(two_recordings, run_cli):
    """The joint fit lands within 3σ of the truth, with each group's σ below the smaller of the
    two recordings' own (their information adds), each recording's signals at their noise."""
    tmp, paths, p = two_recordings
    common = ["--estimate", GROUPS, "--init", str(tmp / "guess.json"), "--starts", "1",
              "--window", "0", "--repeats", "16", "--no-progress"]
    alone = []
    for k, x in enumerate(paths):
        rc, _ = run_cli("identify", str(x), *common, "--out", str(tmp / f"alone{k}.json"))
        assert rc == 0
        alone.append(json.loads((tmp / f"alone{k}.json").read_text()))
    rc, d = run_cli("identify", *map(str, paths), *common, "--out", str(tmp / "joint.json"),
                    "--plot", str(tmp / "joint.png"))
    assert rc == 0, d
    res = json.loads((tmp / "joint.json").read_text())
    assert [r["recording"] for r in res["recordings"]] == [str(x) for x in paths]
    assert res["uncertainty"]["method"] == "simulated repeats"
    assert (tmp / "joint-1.png").exists() and (tmp / "joint-2.png").exists() and (tmp / "joint.png").exists()
    # each recording's own share of the information, at the joint estimate: together at least
    # as tight as either alone
    for name, g in res["groups"].items():
        alone_gn = [r["rel_std_pct_alone"][name] for r in res["recordings"]]
        assert g["gauss_newton_rel_std_pct"] < 1.02 * min(alone_gn), (name, g, alone_gn)
    for name, g in res["groups"].items():
        true = sum(TRUE[n] for n in g["members"])
        assert abs(g["value"] / true - 1) < 3 * g["rel_std_pct"] / 100, (name, g, true)
        own = min(a["groups"][name]["rel_std_pct"] for a in alone)
        assert g["rel_std_pct"] < own, (name, g["rel_std_pct"], own)
    for r in res["recordings"]:
        assert 0.8 < r["fit"]["sigma_hat"] < 1.25, r["fit"]
    # the first recording's steps are its own identification's, checked at the joint fit's start
    own = res["first_recording"]["integration"]
    first = res["recordings"][0]["integration"]
    assert first["substeps_per_sample"] >= own["substeps_per_sample"]
    assert {**own["step_doubling"][-1], "at": "first recording's estimate"} == first["step_doubling"][0]
    assert not (tmp / "joint.json.ckpt.npz").exists() and not (tmp / "joint.json.first.ckpt.npz").exists()

    # from the first recording's own result (its repeats' bias correction aside, the same
    # minimum the joint identification reaches alone): the same joint estimate
    rc, d = run_cli("identify", *map(str, paths), *common[:4], "--repeats", "16", "--no-progress",
                    "--first", str(tmp / "alone0.json"), "--out", str(tmp / "joint_first.json"))
    assert rc == 0, d
    res2 = json.loads((tmp / "joint_first.json").read_text())
    assert res2["first_recording"]["result"] == str(tmp / "alone0.json")
    assert res["first_recording"]["result"] is None
    assert res2["first_recording"]["starts"] == alone[0]["starts"]
    for name, g in res["groups"].items():
        g2 = res2["groups"][name]
        assert abs(g2["value"] / g["value"] - 1) < 0.05 * g["rel_std_pct"] / 100, (name, g, g2)


def test_joint_identification_from_the_first_recordings_result_checks_it_is_that(two_recordings, run_cli,
                                                                                    tmp_path):
    """--first must be identify's result for the first recording, with the same groups; the
    options that only its own identification had are refused beside it."""
    tmp, paths, _ = two_recordings
    fp = load_recording(paths[0]).fingerprint()
    names = [g.replace(" ", "") for g in GROUPS.split(",")]
    res = {"recording": str(paths[0]), "recording_fingerprint": fp, "estimated": names,
           "groups": {n: {"value": 1.0, "fitted": 1.0} for n in names}, "model": "lagrange",
           "highpass_hz": None, "integration": {"substeps_per_sample": 4, "step_doubling": []},
           "fit": {"simulation_ok": True, "lm_damping": None}, "warnings": [], "converged": True,
           "iterations": 3, "identifiable": [], "starts": [], "window_start": None, "wall_time_s": 1.0}
    cases = {
        "other": ({**res, "recording": str(paths[1]), "recording_fingerprint": load_recording(paths[1]).fingerprint()},
                  [], f"not of {paths[0]}"),
        "groups": ({**res, "estimated": names[:2]}, [], "(--estimate)"),
        "highpass": ({**res, "highpass_hz": 5.0}, [], "(--highpass)"),
        "negative": ({**res, "groups": {**res["groups"], names[0]: {"value": -1.0}}}, [], "not a positive number"),
        "guess": ({"KT2v": 1.0}, [], "not the result of `robotau identify` of one recording"),
        "starts": (res, ["--starts", "2"], "--starts with --first"),
    }
    for case, (obj, extra, message) in cases.items():
        f = tmp_path / f"{case}.json"
        f.write_text(json.dumps(obj))
        rc, d = run_cli("identify", *map(str, paths), "--estimate", GROUPS, "--first", str(f), *extra,
                        "--out", str(tmp_path / "out.json"))
        assert rc == 2 and message in d["error"], (case, d)
        if not extra:
            assert str(f) in d["error"], (case, d)
        assert not (tmp_path / "out.json").exists()
    rc, d = run_cli("identify", str(paths[0]), "--estimate", GROUPS, "--first", str(tmp_path / "other.json"),
                    "--out", str(tmp_path / "out.json"))
    assert rc == 2 and "only with several recordings" in d["error"], d
    rc, d = run_cli("identify", *map(str, paths), "--estimate", GROUPS, "--first", str(tmp_path / "other.json"),
                    "--out", str(tmp_path / "other.json"))
    assert rc == 2 and json.loads((tmp_path / "other.json").read_text())["recording"] == str(paths[1]), d


def test_joint_identification_refuses_a_recording_given_twice(two_recordings, run_cli):
    tmp, paths, _ = two_recordings
    rc, d = run_cli("identify", str(paths[0]), str(paths[0]), "--estimate", GROUPS,
                    "--out", str(tmp / "twice.json"))
    assert rc == 2 and "given twice" in d["error"], d
    assert not (tmp / "twice.json").exists()
    copy = tmp / "copy" / "rec2.csv"
    copy.parent.mkdir()
    copy.write_bytes(paths[0].read_bytes())
    copy.with_suffix(".json").write_bytes(paths[0].with_suffix(".json").read_bytes())
    rc, d = run_cli("identify", str(paths[0]), str(copy), "--estimate", GROUPS,
                    "--out", str(tmp / "twice.json"))
    assert rc == 2 and "the same data as" in d["error"] and str(copy) in d["error"], d
    assert not (tmp / "twice.json").exists()


def test_integration_refined_at_the_estimate_where_a_recordings_check_fails(monkeypatch):
    """Only the recordings whose doubling check fails get finer steps, the fit is continued on
    the problem built from all of them, and where the rounds run out the last steps are checked
    once more; a recording replayed on the model's encoders is not checked."""
    from dataclasses import dataclass

    from identification import identify as I

    @dataclass(frozen=True)
    class Prob:
        n_sub: int
        measured_feedback: bool = True

    class Steps:
        def __init__(self, errors, measured=True):
            self.errors, self.checks, self.measured = list(errors), [], measured

        def check(self, n, z, where):
            e = self.errors.pop(0)
            self.checks.append({"substeps": n, "at": where, "doubling_error": e})
            return e <= I.STEP_CHECK_COST

        def __call__(self, n):
            return Prob(n, self.measured)

    polished = []

    def polish(built, run, **kw):
        polished.append(built)
        return {"Z": run["Z"] + 1.0}

    monkeypatch.setattr(I, "_polish", polish)
    run = {"Z": np.zeros((1, 2))}
    ok, bad, free = Steps([0.1, 0.1]), Steps([0.604, 0.14]), Steps([], measured=False)
    probs, out, built = I.refine_at_estimate([ok, bad, free], [Prob(6), Prob(5), Prob(4, False)], tuple, run,
                                             "joint estimate", max_iter=10, progress=False)
    assert [q.n_sub for q in probs] == [6, 6, 4] and built == tuple(probs) and polished == [built]
    assert [c["substeps"] for c in bad.checks] == [5, 6] and len(ok.checks) == 2 and not free.checks
    np.testing.assert_array_equal(out["Z"], run["Z"] + 1.0)

    polished.clear()
    stubborn = Steps([1e3] * (I.STEP_CHECK_ROUNDS + 1))
    probs, _, built = I.refine_at_estimate([stubborn], [Prob(5)], lambda ps: ps[0], run, "estimate",
                                           max_iter=10, progress=False)
    assert len(polished) == I.STEP_CHECK_ROUNDS and len(stubborn.checks) == I.STEP_CHECK_ROUNDS + 1
    assert built is probs[0] and probs[0].n_sub == 5 * 2 ** I.STEP_CHECK_ROUNDS

    polished.clear()
    probs, out, built = I.refine_at_estimate([Steps([0.1])], [Prob(5)], lambda ps: ps[0], run, "estimate",
                                             max_iter=10, progress=False)
    assert built is None and not polished and out is run
