r"""Output-error identification through the differentiable closed loop of
:mod:`robotau_jax.emps_axis` (DIDIM-like: the model is simulated in the loop, driven by the
reference ``qg`` and the recorded pulses, and its position and force are fitted to the
recording), by Levenberg–Marquardt on the exact forward-mode Jacobian, with Gauss–Newton
standard deviations and a separability analysis.

The parameters are optimised in the free coordinates of
:func:`identification.parametrization.to_free`: log for positive values, logit for the
fractions in :data:`robotau_jax.emps_axis.FRACTION`, identity for the signed ones in
:data:`robotau_jax.emps_axis.SIGNED`.

The Levenberg–Marquardt here is its own single-start loop, not the shared optimistix one of
:mod:`identification.solve`: the EMPS numbers in docs/emps.md were measured with it.
"""

from __future__ import annotations

import math
import time

import numpy as np

from identification.progress import log

from .data import BORDER, EmpsData
from .simulation import loop_of, start_of


class OutputError:
    """Weighted output-error residuals of the closed loop on one recording.

    ``r(z) = [(q_sim − qm)/s_q, (F_sim − F)/s_F]`` over the samples past ``BORDER``. The
    scales ``s_q, s_F`` are the rms residuals of the starting model, so that position and
    force carry equal weight whatever their units (one step of a maximum-likelihood
    estimate with unknown per-channel noise levels).
    """

    def __init__(self, data: EmpsData, axis, names=None, fixed=None, scales=None):
        import jax
        import jax.numpy as jnp

        from identification.parametrization import from_free
        from robotau_jax import emps_axis as ea

        self.data, self.axis = data, axis
        self.names = tuple(names or axis.names)
        self.fixed = {k: float(v) for k, v in (fixed or {}).items()}
        loop = loop_of(data)
        q0, v0, u0 = start_of(data)
        qg = jnp.asarray(data.qg)
        pulses = jnp.asarray(data.pulses)
        qm = jnp.asarray(data.qm[BORDER:])
        F = jnp.asarray(data.force[BORDER:])
        self.scales = scales
        names_, fixed_ = self.names, {k: jnp.asarray(v) for k, v in self.fixed.items()}

        def raw(z):
            p = {**fixed_, **from_free(names_, z, signed=ea.SIGNED, fraction=ea.FRACTION)}
            s = ea.simulate(p, qg, pulses, loop, axis, q0, v0, u0)
            return s["q"][BORDER:] - qm, s["force"][BORDER:] - F

        self._raw = jax.jit(raw)

        def res(z, sq, sf):
            eq, ef = raw(z)
            return jnp.concatenate([eq / sq, ef / sf])

        self._res = jax.jit(res)
        self._jac = jax.jit(jax.jacfwd(res))

    def set_scales(self, z):
        eq, ef = self._raw(z)
        self.scales = (float(np.sqrt(np.mean(np.asarray(eq) ** 2))),
                       float(np.sqrt(np.mean(np.asarray(ef) ** 2))))
        return self.scales

    def residuals(self, z):
        return np.asarray(self._res(z, *self.scales))

    def jacobian(self, z):
        return np.asarray(self._jac(z, *self.scales))

    def physical(self, z) -> dict:
        from identification.parametrization import from_free
        from robotau_jax.emps_axis import FRACTION, SIGNED

        phys = from_free(self.names, np.asarray(z), signed=SIGNED, fraction=FRACTION)
        return {**self.fixed, **{k: float(v) for k, v in phys.items()}}


def levenberg_marquardt(fun, jac, z0, max_iter=40, tol=1e-10, progress=None):
    """Levenberg–Marquardt (Marquardt's diagonal scaling) on an exact Jacobian.

    Damping ``λ·diag(JᵀJ)`` from λ = 1e-3; a step is taken as soon as it lowers the cost
    (λ/5, down to 1e-12), else λ×10 and retry, up to 12 tries per iteration. Stops when no
    try lowers the cost, the relative cost decrease is below ``tol``, the largest step
    component is below 1e-9, or after ``max_iter`` iterations.

    Returns ``(z, r, J, info)`` at the solution, J being the Jacobian there (used for σ).
    """
    z = np.asarray(z0, dtype=float).copy()
    r = fun(z)
    cost = 0.5 * float(r @ r)
    lam = 1e-3
    n_fev, n_jev = 1, 0
    J = jac(z)
    n_jev += 1
    for it in range(max_iter):
        g = J.T @ r
        A = J.T @ J
        d = np.diag(A).copy()
        improved = False
        for _ in range(12):
            try:
                step = -np.linalg.solve(A + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            z_new = z + step
            r_new = fun(z_new)
            n_fev += 1
            cost_new = 0.5 * float(r_new @ r_new)
            if np.isfinite(cost_new) and cost_new < cost:
                rel = (cost - cost_new) / cost
                z, r, cost = z_new, r_new, cost_new
                lam = max(lam / 5, 1e-12)
                improved = True
                break
            lam *= 10
        if progress:
            progress(it, cost, lam)
        if not improved:
            break
        J = jac(z)
        n_jev += 1
        if rel < tol or np.max(np.abs(step)) < 1e-9:
            break
    return z, r, J, {"iterations": it + 1, "cost": cost, "n_fev": n_fev, "n_jev": n_jev}


def gauss_newton_cov(J, r):
    """Covariance of the free coordinates, ``s²·(JᵀJ)⁻¹`` with ``s² = ‖r‖²/(N − p)``
    (:func:`identification.statistics.covariance`)."""
    from identification.statistics import covariance

    return covariance(np.asarray(J), np.asarray(r))["cov"]


def separability(J, names, threshold=0.95) -> dict:
    """Which parameters the data cannot tell apart, from the Gauss–Newton geometry.

    Reports the condition number of the column-scaled Jacobian, the pairs whose estimates
    are correlated beyond ``threshold`` and the least-determined direction.
    """
    norms = np.linalg.norm(J, axis=0)
    dead = [names[i] for i in range(len(names)) if not norms[i] > 0]
    Js = J / np.where(norms > 0, norms, 1.0)
    u, s, vt = np.linalg.svd(Js, full_matrices=False)
    cov = np.linalg.pinv(Js.T @ Js)
    sd = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sd, sd)
    pairs = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(corr[i, j]) > threshold:
                pairs.append({"a": names[i], "b": names[j], "correlation": float(corr[i, j])})
    weak = vt[-1]
    return {
        "cond": float(s[0] / s[-1]) if s[-1] > 0 else float("inf"),
        "correlated": pairs,
        "no_influence": dead,
        "weakest_direction": {names[i]: float(weak[i]) for i in np.argsort(-np.abs(weak))[:3]},
    }


def identify(data: EmpsData, axis, start: dict, fixed=None, max_iter=40, tag=""):
    """Output-error identification of ``axis`` on ``data`` from physical ``start`` values."""
    from identification.parametrization import dphys_dfree, to_free
    from robotau_jax.emps_axis import FRACTION, SIGNED

    names = tuple(n for n in axis.names if n not in (fixed or {}))
    prob = OutputError(data, axis, names, fixed)
    z0 = np.asarray(to_free(names, start, signed=SIGNED, fraction=FRACTION))
    t0 = time.perf_counter()
    prob.set_scales(z0)

    def progress(it, cost, lam):
        log(f"{tag} LM iter {it + 1}: cost {cost:.6g}  λ {lam:.1e}  ({time.perf_counter() - t0:.1f} s)")

    z, r, J, info = levenberg_marquardt(prob.residuals, prob.jacobian, z0, max_iter, progress=progress)
    # re-balance the two channels at the solution and polish (the ML weights are the
    # residual levels of the fitted model, not of the start)
    prob.set_scales(z)
    z, r, J, info2 = levenberg_marquardt(prob.residuals, prob.jacobian, z, max_iter, progress=progress)
    info = {"iterations": info["iterations"] + info2["iterations"], "cost": info2["cost"],
            "n_fev": info["n_fev"] + info2["n_fev"], "n_jev": info["n_jev"] + info2["n_jev"],
            "wall_s": time.perf_counter() - t0, "scales": prob.scales}
    cov = gauss_newton_cov(J, r)
    dz = np.asarray(dphys_dfree(names, z, signed=SIGNED, fraction=FRACTION))
    phys = prob.physical(z)
    params = {}
    for i, n in enumerate(names):
        params[n] = {"value": phys[n], "std": float(abs(dz[i]) * math.sqrt(max(cov[i, i], 0.0)))}
    for n, v in (fixed or {}).items():
        params[n] = {"value": float(v), "std": 0.0, "fixed": True}
    return {"parameters": params, "info": info, "separability": separability(J, names),
            "z": z, "names": names, "problem": prob}


def scipy_comparison(prob: OutputError, z0, ours_wall_s: float, max_nfev=400) -> dict:
    """Wall time of scipy ``least_squares`` with 2-point finite differences, same problem.

    Same residual function (jitted, so both pay only for simulations), same start and
    weights; scipy's own Levenberg–Marquardt (MINPACK) with its default tolerances.
    """
    import scipy.optimize as so

    calls = {"n": 0}

    def fun(z):
        calls["n"] += 1
        return prob.residuals(z)

    t0 = time.perf_counter()
    sol = so.least_squares(fun, np.asarray(z0, float), jac="2-point", method="lm", max_nfev=max_nfev)
    wall = time.perf_counter() - t0
    return {
        "scipy_wall_s": wall,
        "ours_wall_s": ours_wall_s,
        "ratio": wall / ours_wall_s,
        "scipy_cost": 0.5 * float(sol.fun @ sol.fun),
        "scipy_nfev": calls["n"],
        "scipy_status": int(sol.status),
    }


__all__ = ["OutputError", "gauss_newton_cov", "identify", "levenberg_marquardt",
           "scipy_comparison", "separability"]
