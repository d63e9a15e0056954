"""``robotau fk | ik | workspace | trajectory | demo`` through ``identification.cli.main``."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from identification.cli import main
from robotau_jax import preset, save_params


def test_fk(run_cli):
    rc, d = run_cli("fk", str(math.pi / 2), "0.5", "0.3")
    assert rc == 0 and set(d) == {"x", "y", "z"}
    assert d["x"] == pytest.approx(-0.135) and d["y"] == pytest.approx(0.5) and d["z"] == 0.3
    rc, d = run_cli("fk", "0", "0.5", "0.3", "--offset", "0")
    assert (d["x"], d["y"]) == (pytest.approx(0.5), pytest.approx(0.0))


def test_ik_appendix_b_and_round_trip(run_cli):
    rc, d = run_cli("ik", "0.5", "0.5", "0.3", "--offset", "0.1355")
    assert rc == 0 and d["reachable"] is True and d["within_limits"] is True
    assert d["theta_deg"] == pytest.approx(33.95, abs=0.01)
    assert d["r"] == pytest.approx(math.sqrt(0.5 - 0.1355**2))
    _, p = run_cli("fk", str(d["theta"]), str(d["r"]), str(d["z"]), "--offset", "0.1355")
    assert (p["x"], p["y"], p["z"]) == (pytest.approx(0.5), pytest.approx(0.5), pytest.approx(0.3))


def test_ik_outside_limits_and_unreachable(run_cli):
    rc, d = run_cli("ik", "-0.5", "-0.5", "0.3")
    assert rc == 0 and d["reachable"] is True and d["within_limits"] is False
    rc, d = run_cli("ik", "0.05", "-0.1", "0.3")
    assert rc == 0
    assert d["reachable"] is False and d["within_limits"] is False
    assert d["theta"] is None and d["r"] is None and d["z"] is None
    rc, d = run_cli("ik", "0.4", "0.2", "0.1")   # z below z_min = 0.175
    assert d["reachable"] is True and d["within_limits"] is False
    rc, d = run_cli("ik", "0.4", "0.2", "0.3", "--branch", "-1")
    assert d["r"] < 0 and d["within_limits"] is False


def test_ik_uses_params_file(run_cli, tmp_path):
    f = tmp_path / "p.json"
    save_params(preset(z_min=0.05), f)
    _, d = run_cli("ik", "0.4", "0.2", "0.1", "--params", str(f))
    assert d["within_limits"] is True


def test_trajectory_line_default_is_appendix_e(run_cli, tmp_path):
    out, fig = tmp_path / "line.csv", tmp_path / "line.png"
    rc, d = run_cli("trajectory", "line", "--out", str(out), "--plot", str(fig), "--dt", "0.05")
    assert rc == 0 and d["samples"] == 321 and d["duration"] == 16.0
    assert d["reachable"] is True and d["within_limits"] is True
    assert d["start"] == pytest.approx([0.5, 0.135, 0.175])
    assert d["end"] == pytest.approx([-0.135, 0.5, 0.175])
    assert d["max_joint_speed"]["z"] == 0.0 and d["max_joint_speed"]["theta"] > 0.1
    header = out.read_text().splitlines()[0].split(",")
    assert header[:7] == ["t", "x", "y", "z", "theta", "r", "z_joint"]
    assert {"dx", "dtheta", "dz_joint", "ddx", "ddr", "ddz_joint"} <= set(header)
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    row = data[np.argmin(np.abs(data[:, 0] - 8.0))]
    assert row[1] * 1000 == pytest.approx(182.5, abs=1e-6)
    assert fig.read_bytes()[:4] == b"\x89PNG"


def test_trajectory_arc_default_is_appendix_f(run_cli, tmp_path):
    out = tmp_path / "arc.csv"
    rc, d = run_cli("trajectory", "arc", "--out", str(out), "--dt", "0.05")
    assert rc == 0 and d["within_limits"] is True
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    np.testing.assert_allclose(np.hypot(data[:, 1], data[:, 2]), math.hypot(0.4, 0.135), rtol=1e-10)
    np.testing.assert_allclose(data[:, 5], 0.4, rtol=1e-10)     # r column


def test_trajectory_general_line_and_arc(run_cli, tmp_path):
    rc, d = run_cli("trajectory", "line", "--start", "0.4", "0.3", "0.2", "--end", "-0.3",
                "0.4", "0.6", "--duration", "5", "--blend", "1", "--dt", "0.05",
                "--out", str(tmp_path / "l.csv"))
    assert rc == 0 and d["samples"] == 101 and d["max_joint_speed"]["z"] == pytest.approx(0.1)
    rc, d = run_cli("trajectory", "arc", "--start", "0.4", "0.3", "0.2", "--end", "-0.3",
                "0.4", "0.2", "--param", "angle", "--duration", "5", "--dt", "0.05",
                "--out", str(tmp_path / "a.csv"))
    assert rc == 0 and d["max_joint_speed"]["r"] < 1e-12     # a circle about the base: r fixed


@pytest.mark.parametrize("argv, message", [
    (["--start", "0.05", "0", "0.2"], "unreachable"),
    (["--duration", "0"], "--duration"),
    (["--duration", "-3"], "--duration"),
    (["--speed", "0.01"], "constraint (26)"),
    (["--dt", "20"], "--dt"),
    (["--centre", "0", "0"], "apply to 'trajectory arc' only"),
])
def test_trajectory_errors(capsys, tmp_path, argv, message):
    out = tmp_path / "x.csv"
    rc = main(["trajectory", "line", "--out", str(out), *argv, "--json"])
    captured = capsys.readouterr()
    assert rc == 2
    assert message in json.loads(captured.out.strip())["error"]
    assert message in captured.err
    assert not out.exists()


def test_trajectory_never_overwrites_an_input(capsys, tmp_path):
    f = tmp_path / "p.json"
    save_params(preset(), f)
    before = f.read_text()
    rc = main(["trajectory", "line", "--params", str(f), "--out", str(f), "--json"])
    assert rc == 2 and "overwrite" in json.loads(capsys.readouterr().out)["error"]
    assert f.read_text() == before
    rc = main(["trajectory", "line", "--out", str(tmp_path / "a"), "--plot", str(tmp_path / "a")])
    assert rc == 2 and "differ" in capsys.readouterr().err


def test_workspace(run_cli, tmp_path):
    out = tmp_path / "ws.png"
    rc, d = run_cli("workspace", "--out", str(out))
    assert rc == 0 and d["points"] == 23 * 23 * 35
    assert d["z_range"] == pytest.approx([0.175, 0.855])
    # θ = 0, r = 0.71 gives x = 0.71; θ = π gives y = −D
    assert d["x_range"][1] == pytest.approx(0.71) and d["y_range"][0] == pytest.approx(-0.135)
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_demo(run_cli, tmp_path):
    # the identification step is exercised by tests/test_identification.py
    rc, d = run_cli("demo", "--out", str(tmp_path / "demo"), "--only", "workspace,line,arc")
    assert rc == 0 and list(d["steps"]) == ["workspace", "line", "arc"]
    for f in ("workspace.png", "line.csv", "line.png", "arc.csv", "arc.png"):
        assert (tmp_path / "demo" / f).stat().st_size > 0
    assert d["steps"]["line"]["within_limits"] is True


def test_console_prints_one_json_object():
    proc = subprocess.run([sys.executable, "-m", "identification.cli", "ik", "0.5", "0.5", "0.3",
                           "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["reachable"] is True
    assert len(proc.stdout.strip().splitlines()) == 1
