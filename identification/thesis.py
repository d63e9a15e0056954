r"""The thesis's own figures, recomputed: Figura 22 (the vertical link in open loop) and
Apêndice G's closed-loop step (Figuras 24 and 26).

Figura 22, two parts. (a) eqs. 80–82 (the ``thesis`` model with the Apêndice G numbers)
after a 1 V step on Uv: the motor and the intermediate shaft drift without bound (the free
pole at 0) while the carriage z only sags under gravity, because eq. 82 does not see the
motor (``docs/model.md``, erratum 5). (b) the reduced model of eqs. 88–95 driven as Apêndice G
drives it (``lsim`` with u = [0; 0; 1]): the output z = rp4v·θ2v grows like e^{41.8 t}.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

from robotau_jax.inputs import step_input
from robotau_jax.models import Thesis, initial_state, thesis_reduced_vertical
from robotau_jax.params import preset
from robotau_jax.simulate import run_checked, simulate


def figure22(duration: float) -> dict:
    """Both parts of Figura 22 over ``duration`` seconds (the reduced model over at most
    0.25 s, where it has grown by e^10): arrays and the summary numbers."""
    p = preset("thesis_appendix_g")
    m = Thesis()
    ts = jnp.linspace(0.0, duration, 1001)
    y0 = initial_state(m, p, (0.0, 0.5, 0.0))
    tr = run_checked(jax.jit(lambda: simulate(m, p, y0, ts, input=step_input("v", 1.0))))
    A, B = thesis_reduced_vertical(p)
    t_red = np.linspace(0.0, min(duration, 0.25), 501)
    C = np.array([[0.0, 0.0, 1.0]])
    _, y_red, _ = scipy.signal.lsim((np.asarray(A), np.asarray(B), C, np.zeros((1, 2))),
                                    np.column_stack([0 * t_red, np.ones_like(t_red)]), t_red)
    ys = np.asarray(tr.ys)
    ts = np.asarray(ts)
    half = len(t_red) // 2
    growth = float(np.log(abs(y_red[-1]) / abs(y_red[half])) / (t_red[-1] - t_red[half]))
    return {"ts": ts, "ys": ys, "t_red": t_red, "z_red": np.abs(y_red) * float(p.rp4v),
            "iv": float(p.iv), "rp3v": float(p.rp3v),
            "motor_drift_rad_per_s": float((ys[-1, 6] - ys[-101, 6]) / (ts[-1] - ts[-101])),
            "z_final_m": float(ys[-1, 8]), "reduced_growth_rate_per_s": growth}


def appendix_g_step(p, K):
    """Apêndice G's lsim: u = [0; 0; 1] (the unit reference enters the g column of B), output
    θ2v, plotted as z = rp4v·θ2v; sysc1 = ss(A − BK, B), sysc2 = ss(A − BK, 100·B)."""
    A, B = (np.asarray(m, float) for m in thesis_reduced_vertical(p))
    t = np.arange(0.0, 2.0 + 5e-4, 1e-3)
    u = np.stack([np.zeros_like(t), np.ones_like(t)], axis=1)
    C = np.array([[0.0, 0.0, 1.0]])
    res = {"t": t}
    K_thesis = np.array([[-10264.11, -8.10, 30817.61], [5223.00, 0.0, -14923.96]])  # eq. 98
    for tag, KK in (("placed", K), ("printed_eq98", K_thesis)):
        for name, scale in (("fig24", 1.0), ("fig26", 100.0)):
            sys_ = scipy.signal.StateSpace(A - B @ KK, B * scale, C, np.zeros((1, 2)))
            _, y, _ = scipy.signal.lsim(sys_, u, t)
            res[f"{name}_{tag}"] = y * float(p.rp4v)
    return {k: (float(v[-1]) if k != "t" else None) for k, v in res.items() if k != "t"} | {
        "_arrays": res}
