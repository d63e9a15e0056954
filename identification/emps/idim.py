r"""IDIM-LS, the benchmark's reference method: the inverse model

    gτ·vir = M·q̈ + Fv·q̇ + Fc·sign(q̇) + offset

solved by least squares on the Butterworth-filtered central-difference derivatives
(:func:`identification.emps.data.measured_derivatives`), with both sides decimated by 10.
"""

from __future__ import annotations

import math

import numpy as np

from .data import BORDER, DECIMATE, EmpsData, measured_derivatives

IDIM_COLUMNS = {
    "rigid": ("M", "Fv", "Fc", "offset"),
    # all asymmetric terms, offset included: rank-deficient on purpose (separability check)
    "asym_full": ("M", "Fv_pos", "Fv_neg", "Fc_pos", "Fc_neg", "offset"),
    "asym": ("M", "Fv_pos", "Fv_neg", "Fc_pos", "Fc_neg"),
}


def _regressor(model, ddq, dq):
    pos = (dq > 0).astype(float)
    neg = (dq < 0).astype(float)
    cols = {
        "M": ddq, "Fv": dq, "Fc": np.sign(dq), "offset": np.ones_like(dq),
        "Fv_pos": dq * pos, "Fv_neg": dq * neg, "Fc_pos": pos, "Fc_neg": -neg,
    }
    return np.stack([cols[c] for c in IDIM_COLUMNS[model]], axis=1)


def _idim_system(data: EmpsData, model: str):
    import scipy.signal as ss

    _, dq, ddq = measured_derivatives(data)
    sl = slice(BORDER, data.n - BORDER)
    W = _regressor(model, ddq, dq)[sl]
    Y = data.force[sl]
    # parallel decimation: the same low-pass on both sides keeps the equation exact
    return ss.decimate(W, DECIMATE, axis=0), ss.decimate(Y, DECIMATE)


def idim_ls(data: EmpsData, model: str = "rigid", validate: EmpsData | None = None) -> dict:
    """IDIM-LS estimates, their σ, the condition number and the inverse-model force errors."""
    W, Y = _idim_system(data, model)
    theta, *_ = np.linalg.lstsq(W, Y, rcond=None)
    r = Y - W @ theta
    n, p = W.shape
    sv = np.linalg.svd(W, compute_uv=False)
    s2 = float(r @ r) / (n - p)
    cov = s2 * np.linalg.pinv(W.T @ W)
    names = IDIM_COLUMNS[model]
    out = {
        "parameters": {k: {"value": float(theta[i]), "std": float(math.sqrt(max(cov[i, i], 0.0)))}
                       for i, k in enumerate(names)},
        "cond": float(sv[0] / sv[-1]),
        "force_error": {"estimation": float(100 * np.linalg.norm(r) / np.linalg.norm(Y))},
    }
    if validate is not None:
        Wv, Yv = _idim_system(validate, model)
        out["force_error"]["validation"] = float(100 * np.linalg.norm(Yv - Wv @ theta) / np.linalg.norm(Yv))
    return out


__all__ = ["IDIM_COLUMNS", "idim_ls"]
