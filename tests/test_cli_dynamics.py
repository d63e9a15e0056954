"""``robotau simulate`` / ``poles`` / ``figure22`` end to end (in-process)."""

import json

import numpy as np
import pytest

from identification.cli import main
from identification.io import read_table, write_table


def test_poles_reproduce_tabela7_as_json(run_cli):
    rc, obj = run_cli("poles", "--model", "thesis", "--preset", "thesis_appendix_g", "--joint", "vertical")
    assert rc == 0
    ev = [complex(a, b) for a, b in obj["poles"]]
    assert any(abs(e - (-20.6 + 21.2j)) < 0.5 for e in ev)
    assert any(abs(e - (-39.5 + 919j)) < 2 for e in ev)


def test_poles_reduced_tabela8(run_cli):
    rc, obj = run_cli("poles", "--reduced", "--preset", "thesis_appendix_g")
    re = sorted(a for a, _ in obj["poles"])
    np.testing.assert_allclose(re, [-19600, -270, 41.8], rtol=0.01)


def test_simulate_from_input_csv_writes_all_columns(tmp_path, run_cli):
    t = np.linspace(0, 0.2, 201)
    inp = tmp_path / "u.csv"
    write_table(inp, {"t": t, "u_b": 2 * np.sin(20 * t), "u_h": 0 * t, "u_v": 0 * t + 20})
    before = inp.read_bytes()
    out = tmp_path / "sim.csv"
    rc, obj = run_cli("simulate", "--input", str(inp), "--out", str(out), "--plot", str(tmp_path / "s.png"))
    assert rc == 0 and obj["samples"] == 201
    tab = read_table(out, required=("t", "u_b", "u_h", "u_v", "theta", "r", "z", "theta_mb",
                                    "theta_mh", "theta_mv", "dtheta", "dr", "dz", "dtheta_mb"))
    assert np.allclose(tab["u_v"], 20.0)
    assert (tmp_path / "s.png").stat().st_size > 1000
    assert inp.read_bytes() == before


@pytest.mark.parametrize("content, message", [
    ("t,u_b,u_h\n0,0,0\n", "missing column"),
    ("t,u_b,u_h,u_v\n0,0,0,0\n0.1,nan,0,0\n", "NaN"),
    ("t,u_b,u_h,u_v\n0,0,0,0\n0.2,0,0,0\n0.1,0,0,0\n", "not strictly increasing"),
])
def test_simulate_bad_input_is_one_clear_error(tmp_path, capsys, content, message):
    f = tmp_path / "bad.csv"
    f.write_text(content)
    rc = main(["simulate", "--input", str(f), "--out", str(tmp_path / "o.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and str(f) in err
    assert "Traceback" not in err
    assert not (tmp_path / "o.csv").exists()


def test_simulate_refuses_to_overwrite_its_input(tmp_path, capsys):
    f = tmp_path / "u.csv"
    write_table(f, {"t": np.array([0.0, 0.1]), "u_b": np.zeros(2), "u_h": np.zeros(2), "u_v": np.zeros(2)})
    rc = main(["simulate", "--input", str(f), "--out", str(f)])
    assert rc == 2 and "refusing to overwrite" in capsys.readouterr().err


def test_negative_mass_in_params_file_names_the_parameter(tmp_path, capsys):
    pf = tmp_path / "p.json"
    pf.write_text(json.dumps({"m2": -3}))
    rc = main(["simulate", "--step", "vertical=1", "--params", str(pf), "--out", str(tmp_path / "o.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and "m2" in err and str(pf) in err


def test_figure22(tmp_path, run_cli):
    rc, obj = run_cli("figure22", "--out", str(tmp_path / "f22.png"), "--duration", "0.5")
    assert rc == 0 and abs(obj["reduced_growth_rate_per_s"] - 41.8) < 1.0
