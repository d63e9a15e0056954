"""Recording format: round trip, and a clear error for every kind of bad input (input untouched)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from identification.io import DataError
from identification.recording import load_recording, save_recording, sidecar_path
from identification.synthesis import RecordOptions, synthesize
from identification.identify import parse_estimate
from robotau_jax.params import preset

TINY = RecordOptions(duration=1.0, sample_rate=100.0, candidates=0, periods=1, n_harmonics=2,
                     amplitude=(0.02, 0.008, 0.008))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    cols, meta = synthesize(preset(), seed=3, opts=TINY)
    path = d / "tiny.csv"
    save_recording(path, cols, meta)
    return path, cols, meta


def _digest(*paths):
    return [hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths]


def _copy(tiny, tmp_path, name="rec.csv"):
    src = tiny[0]
    dst = tmp_path / name
    shutil.copy(src, dst)
    shutil.copy(sidecar_path(src), sidecar_path(dst))
    return dst


def test_round_trip(tiny):
    path, cols, meta = tiny
    rec = load_recording(path)
    assert rec.n == 101 and abs(rec.duration - 1.0) < 1e-12
    assert rec.measured == ("theta_mb", "theta_mh", "theta_mv", "theta", "r", "z")
    for c, v in cols.items():
        np.testing.assert_allclose(rec.columns[c], v, rtol=1e-9, atol=1e-12)
    side = json.loads(sidecar_path(path).read_text())
    assert side["synthetic"] is True and side["controller"]["type"] == "PID"
    assert side["n_samples"] == 101 and side["sample_rate_hz"] == 100.0
    # quantization: encoder columns are integer multiples of their resolution
    for c, q in side["encoder_resolution"].items():
        k = rec.columns[c] / q
        np.testing.assert_allclose(k, np.round(k), atol=1e-3)
    # the run starts at rest, holding z with the gravity feedforward
    assert abs(rec.columns["u_v"][0] - side["controller"]["u_ff"][2]) < 6 * side["voltage_noise_std"]


def _edit_csv(path: Path, fn):
    lines = path.read_text().splitlines()
    path.write_text("\n".join(fn(lines)) + "\n")


def _edit_side(path: Path, fn):
    s = sidecar_path(path)
    d = json.loads(s.read_text())
    fn(d)
    s.write_text(json.dumps(d))


def _drop_column(lines, name):
    h = lines[0].split(",")
    k = h.index(name)
    return [",".join(x for i, x in enumerate(l.split(",")) if i != k) for l in lines]


def _rename_column(lines, old, new):
    return [lines[0].replace(old, new)] + lines[1:]


def _set_cell(lines, row, col_name, value):
    h = lines[0].split(",")
    k = h.index(col_name)
    f = lines[row].split(",")
    f[k] = value
    lines[row] = ",".join(f)
    return lines


def _drop_from_side_columns(d, name):
    d["columns"].remove(name)


CASES = {
    "missing column": (lambda p: (_edit_csv(p, lambda L: _drop_column(L, "u_h")),
                                  _edit_side(p, lambda d: _drop_from_side_columns(d, "u_h"))),
                       "missing column(s) ['u_h']"),
    "misnamed column": (lambda p: _edit_csv(p, lambda L: _rename_column(L, "u_v", "u_z")),
                        "unknown column(s) ['u_z']"),
    "NaN": (lambda p: _edit_csv(p, lambda L: _set_cell(L, 10, "z", "nan")), "column 'z' has NaN"),
    "non-monotonic time": (lambda p: _edit_csv(p, lambda L: _set_cell(L, 20, "t", "0.1")),
                           "not strictly increasing"),
    "irregular time": (lambda p: _edit_csv(p, lambda L: _set_cell(L, 20, "t", "0.1915")),
                       "irregular time step"),
    "sidecar sample rate": (lambda p: _edit_side(p, lambda d: d.update(sample_rate_hz=500.0)),
                            "sidecar says 500 Hz"),
    "sidecar n_samples": (lambda p: _edit_side(p, lambda d: d.update(n_samples=99)),
                          "sidecar says n_samples = 99"),
    "sidecar voltage limit": (lambda p: _edit_side(p, lambda d: d.update(voltage_limit=[1.0, 1.0, 1.0])),
                              "disagrees with the CSV"),
    "sidecar without refs": (lambda p: (_edit_csv(p, lambda L: _drop_column(_drop_column(_drop_column(
        L, "theta_ref"), "r_ref"), "z_ref")), _edit_side(p, lambda d: d.pop("columns"))),
        "lacks the reference column(s)"),
    "sidecar bad resolution key": (lambda p: _edit_side(p, lambda d: d["encoder_resolution"].update(x=1.0)),
                                   "encoder_resolution names 'x'"),
    "no sidecar": (lambda p: sidecar_path(p).unlink(), "sidecar rec.json not found"),
    "too short": (lambda p: (_edit_csv(p, lambda L: L[:30]), _edit_side(p, lambda d: d.pop("n_samples"))),
                  "recording too short to identify anything"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_a_clear_error_and_untouched(tiny, tmp_path, case):
    path = _copy(tiny, tmp_path)
    make_bad, expected = CASES[case]
    make_bad(path)
    files = [f for f in (path, sidecar_path(path)) if f.exists()]
    before = _digest(*files)
    with pytest.raises(DataError) as e:
        load_recording(path)
    msg = str(e.value)
    assert expected in msg, msg
    assert str(path.name) in msg or str(sidecar_path(path).name) in msg, msg   # names the file
    assert _digest(*files) == before


def test_unknown_parameter_names():
    with pytest.raises(ValueError, match=r"unknown parameter name\(s\) \['KT9v'\]"):
        parse_estimate("KT1v,KT9v")
    # structural sums named separately are merged; 'unknown' is 24 base parameters
    assert parse_estimate("Jmv,Jp1v,KT2v") == [("Jmv", "Jp1v"), ("KT2v",)]
    assert len(parse_estimate("unknown")) == 24


def test_cli_errors_name_the_file(tiny, tmp_path, capsys):
    from identification.cli import main

    path = _copy(tiny, tmp_path)
    _edit_csv(path, lambda L: _set_cell(L, 5, "theta", "nan"))
    before = _digest(path, sidecar_path(path))
    rc = main(["identify", str(path), "--out", str(tmp_path / "res.json"), "--json"])
    out = capsys.readouterr()
    assert rc == 2
    err = json.loads(out.out)["error"]
    assert "rec.csv" in err and "NaN" in err
    assert _digest(path, sidecar_path(path)) == before
    assert not (tmp_path / "res.json").exists()
    rc = main(["identify", str(tiny[0]), "--estimate", "KT2v,Foo", "--out", str(tmp_path / "r.json")])
    assert rc == 2 and "Foo" in capsys.readouterr().err
    # --out onto an input is refused
    rc = main(["identify", str(path), "--out", str(path)])
    assert rc == 2 and "refusing to overwrite" in capsys.readouterr().err
    assert _digest(path, sidecar_path(path)) == before


def test_a_recording_counts_once_whatever_its_name_or_sidecar(tiny, tmp_path):
    from identification.recording import refuse_copies

    a = _copy(tiny, tmp_path, "a.csv")
    (tmp_path / "sub").mkdir()
    b = _copy(tiny, tmp_path, "b.csv")
    # the same samples under another sidecar (a note added) are still the same noise
    side = json.loads(sidecar_path(b).read_text())
    sidecar_path(b).write_text(json.dumps({**side, "note": "re-described"}))
    recs = [load_recording(p) for p in (a, tmp_path / "sub" / ".." / "a.csv", b)]
    with pytest.raises(DataError, match=r"a\.csv: given twice"):
        refuse_copies(recs[:2])
    with pytest.raises(DataError, match=r"b\.csv: the same data as .*a\.csv \(a copy\)"):
        refuse_copies([recs[0], recs[2]])
