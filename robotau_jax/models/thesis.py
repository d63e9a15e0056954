r"""The thesis's assembled equations, exactly as written (eqs. 77–79), and its reduced
vertical model (eqs. 86–95). Kept to reproduce Tabelas 7–9 and Figuras 22–26, and to
compare against :class:`~robotau_jax.models.Lagrange`.

Per joint j, with i = ij in *both* stages (the thesis uses the total base ratio 36 in each
stage: preset ``thesis_appendix_g``), and Kb = Kt:

    (Jmj+Jp1j)θ̈1j + (cmj + Kt²/Ra + c1j)θ̇1j + KT1j(θ1j/i² − θ2j/i) = (Kt/Ra)·Uj

    base:  (Jp2b+Jp3b)θ̈2b + c2b·θ̇2b + KT2b(θ2b/i² − θ/i) − KT1b(θ1b/i − θ2b) = 0
           (Jp4b + Izz1 + Izz2 + m2D² + m2r²)θ̈ + (c3b + 2m2·r·ṙ)θ̇ − KT2b(θ2b/i − θ) + m2D·r̈ = 0
    r, z:  (Jp2+Jp3)θ̈2 + c2·θ̇2 − KT2·x − KT1(θ1/i − θ2) = 0
           (Jp4/rp4² + m2)ẍ + (c3/rp4²)ẋ + KT2·x [+ m2D·θ̈ − m2·r·θ̇²  (r)] [+ m2·g  (z)] = 0

The −KT2·x / +KT2·x terms are where the belt coupling was lost (docs/model.md, erratum 5): the
carriage does not feel the motor. This model is wrong on purpose; use ``lagrange``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import motor
from ..params import Params
from ..layout import N_Q


class Thesis(eqx.Module):
    """Eqs. 77–79 as written: 18 states, same layout as :class:`Lagrange`."""

    voltage_limit: bool = eqx.field(static=True, default=False)

    @property
    def n_y(self) -> int:
        return 2 * N_Q

    def __call__(self, p: Params, y: Float[Array, "18"], u: Float[Array, "3"]) -> Float[Array, "18"]:
        q, qd = y[:N_Q], y[N_Q:]
        t1b, t2b, th, t1h, t2h, r, t1v, t2v, z = q
        w1b, w2b, thd, w1h, w2h, rd, w1v, w2v, zd = qd
        if self.voltage_limit:
            u = motor.saturate(u, p.stack("Umax"))
        ub, uh, uv = u

        def motor_row(Jm, Jp1, cm, c1, Kt, Ra, KT1, i, t1, t2, w1, U):
            f = (Kt / Ra) * U - (cm + Kt * Kt / Ra + c1) * w1 - KT1 * (t1 / i**2 - t2 / i)
            return f / (Jm + Jp1)

        a1b = motor_row(p.Jmb, p.Jp1b, p.cmb, p.c1b, p.Ktb, p.Rab, p.KT1b, p.ib, t1b, t2b, w1b, ub)
        a1h = motor_row(p.Jmh, p.Jp1h, p.cmh, p.c1h, p.Kth, p.Rah, p.KT1h, p.ih, t1h, t2h, w1h, uh)
        a1v = motor_row(p.Jmv, p.Jp1v, p.cmv, p.c1v, p.Ktv, p.Rav, p.KT1v, p.iv, t1v, t2v, w1v, uv)

        i = p.ib
        a2b = (-p.c2b * w2b - p.KT2b * (t2b / i**2 - th / i) + p.KT1b * (t1b / i - t2b)) / (p.Jp2b + p.Jp3b)
        a2h = (-p.c2h * w2h + p.KT2h * r + p.KT1h * (t1h / p.ih - t2h)) / (p.Jp2h + p.Jp3h)
        a2v = (-p.c2v * w2v + p.KT2v * z + p.KT1v * (t1v / p.iv - t2v)) / (p.Jp2v + p.Jp3v)

        # θ and r are coupled through m2·D (eqs. 77c, 78c): solve the 2×2 block
        m_th = p.Jp4b + p.Izz1 + p.Izz2 + p.m2 * p.D**2 + p.m2 * r**2
        m_r = p.Jp4h / p.rp4h**2 + p.m2
        mD = p.m2 * p.D
        f_th = -(p.c3b + 2 * p.m2 * r * rd) * thd + p.KT2b * (t2b / i - th)
        f_r = -(p.c3h / p.rp4h**2) * rd - p.KT2h * r + p.m2 * r * thd**2
        det = m_th * m_r - mD**2
        a_th = (m_r * f_th - mD * f_r) / det
        a_r = (m_th * f_r - mD * f_th) / det
        a_z = (-(p.c3v / p.rp4v**2) * zd - p.KT2v * z - p.m2 * p.g) / (p.Jp4v / p.rp4v**2 + p.m2)

        qdd = jnp.stack([a1b, a2b, a_th, a1h, a2h, a_r, a1v, a2v, a_z])
        return jnp.concatenate([qd, qdd])


def thesis_reduced_vertical(p: Params) -> tuple[Float[Array, "3 3"], Float[Array, "3 2"]]:
    r"""The reduced vertical model of eqs. 86–95: x = (θ1v, θ̇1v, θ2v), u = (Uv, g).

    With a = rp4v, b = Jp4v + rp4v²·m2, d = Jp2v + Jp3v (eq. 87):

        Mc1v = Jmv + Jp1v,  Cc1v = cmv + Kt²/Ra + c1v,  KcT1v = KT1v,
        Cc2v = c2v − a·d·c3v/b,  KcT2v = KT1v − rp4v·KT2v − a·d·rp4v·KT2v/b

    as Apêndice G computes them (the text of eq. 87 divides Cc2v's second term by rp4v as
    well; the program, which produced Tabela 8, does not). A as eq. 94; B keeps the two
    non-zero columns of eq. 95, with the Uv entry as eq. 89 and Apêndice G write it,
    Kt/(Mc1v·Ra) (eq. 95's −Kc2v/Cc2v is a misprint). The substitution
    z = rp4v·θ2v (eq. 83) behind it contradicts eq. 68 (docs/model.md, erratum 6), which is where
    the unstable pole +41.8 of Tabela 8 comes from.
    """
    a = p.rp4v
    b = p.Jp4v + p.rp4v**2 * p.m2
    d = p.Jp2v + p.Jp3v
    i = p.iv
    mc1 = p.Jmv + p.Jp1v
    cc1 = p.cmv + p.Ktv**2 / p.Rav + p.c1v
    kc1 = p.KT1v
    cc2 = p.c2v - a * d * p.c3v / b
    kc2 = p.KT1v - p.rp4v * p.KT2v - a * d * p.rp4v * p.KT2v / b
    zero = jnp.zeros_like(mc1)
    A = jnp.stack([
        jnp.stack([zero, zero + 1.0, zero]),
        jnp.stack([-kc1 / (mc1 * i**2), -cc1 / mc1, kc1 / (mc1 * i)]),
        jnp.stack([p.KT1v / (cc2 * i), zero, -kc2 / cc2]),
    ])
    B = jnp.stack([
        jnp.stack([zero, zero]),
        jnp.stack([p.Ktv / (mc1 * p.Rav), zero]),
        jnp.stack([zero, a * d * p.m2 / (cc2 * b)]),
    ])
    return A, B
