"""Parameter presets, validation and JSON round trips (robotau_jax.params)."""

import json
import math

import pytest

from robotau_jax import PARAM_NAMES, load_params, preset, save_params
from robotau_jax.params import UNKNOWN_NAMES, from_dict


def test_thesis_tables_values():
    p = preset()
    # Tabela 1 in SI: Jm from kg·cm², La from mH; cm = 0.5 (notes, erratum 2)
    assert (p.Jmb, p.Jmh, p.Jmv) == pytest.approx((2.60e-4, 1.50e-4, 0.39e-4))
    assert (p.Ktb, p.Kth, p.Ktv) == pytest.approx((0.80, 0.56, 0.53))
    assert (p.Rab, p.Rah, p.Rav) == pytest.approx((1.5, 2.7, 4.9))
    assert (p.Lab, p.Lah, p.Lav) == pytest.approx((4.6e-3, 5.8e-3, 8.5e-3))
    assert p.cmv == 0.5
    assert (p.ib, p.ih, p.iv) == (6.0, 3.0, 3.0)
    assert (p.KT2b, p.KT2h, p.KT2v) == (1e4, 2e4, 2e4)
    assert (p.m2, p.Izz1, p.Izz2, p.D, p.g) == (21.0, 0.1916, 3.0436, 0.135, 9.81)
    assert (p.theta_min, p.theta_max) == (0.0, math.pi)
    assert (p.r_min, p.r_max, p.z_min, p.z_max) == (0.270, 0.710, 0.175, 0.860)
    assert p.Umaxv == pytest.approx(4.9 * 10.6)  # Ra·Imax
    assert set(UNKNOWN_NAMES) <= set(PARAM_NAMES)


def test_appendix_g_differs_only_in_motor_inertia_and_base_ratio():
    a, g = preset("thesis_tables"), preset("thesis_appendix_g")
    diff = {n for n in PARAM_NAMES if getattr(a, n) != getattr(g, n)}
    assert diff == {"Jmb", "Jmh", "Jmv", "ib"}
    assert g.Jmv == pytest.approx(0.0039)      # Apêndice G
    assert g.Jmv == pytest.approx(100 * a.Jmv)  # erratum 1
    assert g.ib == 36.0 and a.ib == 6.0          # erratum 4


def test_unknown_preset_lists_valid_names():
    with pytest.raises(ValueError, match="thesis_tables.*thesis_appendix_g"):
        preset("nope")


def test_unknown_parameter_name_lists_valid_names():
    with pytest.raises(ValueError, match=r"\['Jmq'\].*Valid names:.*Jmb.*z_max"):
        preset(Jmq=1.0)
    with pytest.raises(ValueError, match="Valid names"):
        preset().replace(foo=1.0)


def test_negative_mass_is_named():
    with pytest.raises(ValueError, match=r"\bm2\b.*must be > 0"):
        preset(m2=-1.0)
    with pytest.raises(ValueError, match=r"\bD\b.*>= 0"):
        from_dict({"D": -0.1})
    with pytest.raises(ValueError, match="r_min must be below r_max"):
        preset(r_min=0.8)


def test_save_load_round_trip(tmp_path):
    p = preset("thesis_appendix_g", m2=22.5, c3v=0.125)
    path = tmp_path / "sub" / "p.json"
    save_params(p, path)
    assert json.loads(path.read_text())["m2"] == 22.5
    q = load_params(path)
    assert q.to_dict() == p.to_dict()


def test_load_partial_and_identification_result(tmp_path):
    f = tmp_path / "partial.json"
    f.write_text(json.dumps({"KT2v": 15000.0}))
    p = load_params(f)
    assert p.KT2v == 15000.0 and p.KT2h == preset().KT2h
    f.write_text(json.dumps({"parameters": {"cmv": {"value": 0.25, "std": 0.01}}}))
    assert load_params(f).cmv == 0.25
    # a result's other keys are not read; a parameter among them would be lost, so it is refused
    f.write_text(json.dumps({"parameters": {"cmv": 0.25}, "fit": {"sigma_hat": 1.0}}))
    assert load_params(f).cmv == 0.25
    f.write_text(json.dumps({"parameters": {"cmv": 0.25}, "m2": 3.0}))
    with pytest.raises(ValueError, match="partial.json: m2 beside 'parameters' would not be read"):
        load_params(f)
    f.write_text('{"KT2v": 2e4, "KT2v": 3e4}')
    with pytest.raises(ValueError, match="partial.json: key 'KT2v' appears twice"):
        load_params(f)
    from identification.io import DataError, read_json

    with pytest.raises(DataError, match="partial.json: key 'KT2v' appears twice"):
        read_json(f)
    f.write_text(json.dumps({"parameters": [0.25]}))
    with pytest.raises(ValueError, match="partial.json: 'parameters' must be an object"):
        load_params(f)


def test_load_errors(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        load_params(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_params(bad)
    bad.write_text(json.dumps({"m2": "heavy"}))
    with pytest.raises(ValueError, match="must be numbers"):
        load_params(bad)
