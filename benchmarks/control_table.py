"""The README's control table: thesis design vs tuned PID vs tuned state feedback vs CTC,
same plant (``lagrange``), same vertical step (z 0.5 → 0.501 m from the hold equilibrium,
0–2 s), for the default parameters and for the Apêndice G numbers the thesis designed with.

    /tmp/venv/bin/python benchmarks/control_table.py [--steps 40] [--out docs/control.md]

Every number in docs/control.md is written by this script; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import robotau_jax  # noqa: E402,F401
from identification import tune as T  # noqa: E402
from robotau_jax._io import atomic_write_text  # noqa: E402

COLS = ("ise", "overshoot_pct", "settling_time_s", "steady_state_error", "peak_voltage")


def fmt(v, k):
    if v is None:
        return "not settled" if k == "settling_time_s" else "—"
    if k == "ise":
        return f"{v:.3e}"
    if k == "steady_state_error":
        return f"{v * 1e3:.4f}"
    return f"{v:.2f}" if k != "settling_time_s" else f"{v:.3f}"


def run_preset(preset_name, steps, lr):
    prob = T.make_problem("lagrange", "vertical", preset_name)
    rows = []
    t0 = time.time()
    thesis = T.thesis_gains(prob.p)
    stable = T.is_stable_design("state", thesis, prob)
    rows.append(("thesis design (K1 row 2 + K2 = 100)" + ("" if stable else " — UNSTABLE"),
                 T.evaluate("state", thesis, prob)["vertical"], None))
    rows.append(("classical PID (untuned)", T.evaluate("pid", T.classical_pid_gains(prob.p), prob)["vertical"], None))
    for kind, label in (("pid", "tuned PID"), ("state", "tuned state feedback"), ("ctc", "tuned CTC")):
        T.log(f"[{preset_name}] tuning {kind} ({time.time() - t0:.0f} s)")
        g, hist = T.tune(kind, prob, steps=steps, lr=lr)
        rows.append((label, T.evaluate(kind, g, prob)["vertical"], {"gains": T.gains_json(g),
                                                                    "loss_initial": hist[0],
                                                                    "loss_best": min(hist)}))
    return prob, rows


def table(rows, ref_ise):
    head = ("| controller | ISE [m²·s] | ISE ratio thesis/this | overshoot [%] | 2 % settling [s] "
            "| steady-state error [mm] | peak voltage [V] |")
    lines = [head, "|" + "---|" * 7]
    for label, m, _ in rows:
        ratio = ref_ise / m["ise"] if m.get("ise") else None
        lines.append(f"| {label} | " + " | ".join(
            [fmt(m["ise"], "ise"), f"{ratio:.1f}" if ratio else "—"]
            + [fmt(m[k], k) for k in COLS[1:]]) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--out", default="docs/control.md")
    ap.add_argument("--json", default="docs/control_table.json")
    args = ap.parse_args(argv)
    t0 = time.time()
    sections, raw = [], {}
    for preset_name in ("thesis_tables", "thesis_appendix_g"):
        prob, rows = run_preset(preset_name, args.steps, args.lr)
        raw[preset_name] = [{"controller": r[0], "metrics": r[1], **(r[2] or {})} for r in rows]
        sections.append(f"\n### Plant `lagrange`, preset `{preset_name}`\n\n" + table(rows, rows[0][1]["ise"]))
    cmd = f"/tmp/venv/bin/python benchmarks/control_table.py --steps {args.steps} --lr {args.lr}"
    text = f"""# Control: the thesis's design vs controllers tuned by gradient descent

Measured by `{cmd}` ({time.time() - t0:.0f} s on a 2-core CPU, float64).

Step: vertical link, z reference 0.500 → 0.501 m at t = 0, from the static equilibrium of the
plant whose motor encoder reads 0.500 m (hold voltage 14.6 V), window 0–2 s, 2001 samples.
The response is the carriage displacement z(t) − z(0) (the belts sag ≈ 10 mm under gravity;
the sag is constant, so it is not an error). Voltage limit ±Umaxv = Ra·Imax = 51.94 V inside
the loop. Metrics (``robotau_jax/metrics.py``): ISE of the link position error, overshoot, 2 %
settling time, steady-state error (mean of the last 10 % of the window), peak |U|.
Tuning: {args.steps} Adam steps (lr {args.lr}) on log-gains, loss = normalised ISE + 1000 ·
overshoot-beyond-1 % penalty + 1e-3 · ∫((U − U_hold)/Umax)² dt, gradient by `jax.grad` through
`diffrax` (RecursiveCheckpointAdjoint), best iterate kept.

Thesis design: K1 row 2 of eq. 98 by `place_poles` on the reduced model of the same preset
(the g-row acts on gravity, which no amplifier drives) plus K2 = 100 V per metre of reference.
It is stable on `lagrange` (closed-loop poles ≈ −3.1, −31, −20.7 ± 21.1i, −15.6 ± 791i) but its
DC gain is not one: it stops well short of the reference.

{chr(10).join(sections)}
"""
    atomic_write_text(args.out, text)
    atomic_write_text(args.json, json.dumps(raw, indent=2) + "\n")
    print(text)


if __name__ == "__main__":
    main()
