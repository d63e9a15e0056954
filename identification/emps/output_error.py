r"""Output-error identification through the differentiable closed loop of
:mod:`robotau_jax.emps_axis` (DIDIM-like: the model is simulated in the loop, driven by the
reference ``qg`` and the recorded pulses, and its position and force are fitted to the
recording), with Gauss–Newton standard deviations and a separability analysis.

The fit is the project's Levenberg–Marquardt loop, :func:`identification.solve.run`, on
the exact forward-mode Jacobian of the ``lax.scan`` closed loop, with one start, no prior
and the loop's statistical stop rule at the tolerance :data:`FIT_FTOL`. It runs twice:
once with channel weights set from the starting model, once more with the weights
re-balanced at the first solution.

The parameters are optimised in the free coordinates of
:func:`identification.parametrization.to_free`: log for positive values, logit for the
fractions in :data:`robotau_jax.emps_axis.FRACTION`, identity for the signed ones in
:data:`robotau_jax.emps_axis.SIGNED`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from identification.progress import log

from .data import BORDER, EmpsData
from .simulation import loop_of, start_of


class OutputError:
    """Weighted output-error residuals of the closed loop on one recording, as a problem for
    :func:`identification.solve.run`.

    ``r(z) = [(q_sim − qm)/s_q, (F_sim − F)/s_F]`` over the samples past ``BORDER``. The
    scales ``s_q, s_F`` are the rms residuals of a reference model (:meth:`set_scales`), so
    that position and force carry equal weight whatever their units (one step of a
    maximum-likelihood estimate with unknown per-channel noise levels). The channel weights
    ``(1/s_q, 1/s_F)`` are an argument of :meth:`residual` (``args``), so that new scales do
    not recompile the solver.

    Problem interface: ``P`` parameters, ``m`` data residuals, ``residual(z, *, forward,
    scale, args)``, ``primal_residual(z, args=None)`` and the solver cache ``_compiled``.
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
        self.P = len(self.names)
        self.m = 2 * int(qm.shape[0])
        self._compiled: dict = {}
        names_, fixed_ = self.names, {k: jnp.asarray(v) for k, v in self.fixed.items()}

        def raw(z):
            p = {**fixed_, **from_free(names_, z, signed=ea.SIGNED, fraction=ea.FRACTION)}
            s = ea.simulate(p, qg, pulses, loop, axis, q0, v0, u0)
            return s["q"][BORDER:] - qm, s["force"][BORDER:] - F

        self._raw_fn = raw
        self._raw = jax.jit(raw)
        self._jac = jax.jit(jax.jacfwd(lambda z, w: self.residual(z, args=w)))

    @property
    def weights(self):
        """Channel weights ``(1/s_q, 1/s_F)`` of the current scales."""
        import jax.numpy as jnp

        if self.scales is None:
            raise ValueError("OutputError: no channel scales yet; call set_scales(z) first")
        return jnp.asarray([1.0 / self.scales[0], 1.0 / self.scales[1]])

    def set_scales(self, z):
        """Channel scales from the rms residuals of the model at ``z``."""
        eq, ef = self._raw(z)
        self.scales = (float(np.sqrt(np.mean(np.asarray(eq) ** 2))),
                       float(np.sqrt(np.mean(np.asarray(ef) ** 2))))
        return self.scales

    def residual(self, z, *, forward: bool = True, scale=1.0, args=None):
        """Weighted residuals times ``scale`` (traceable); ``args``: channel weights, default
        :attr:`weights`. The closed loop is a ``lax.scan``, differentiable in forward and
        reverse mode alike, so ``forward`` changes nothing here. A non-finite simulation
        gives :data:`identification.solve.BIG_RESIDUAL` everywhere (LM rejects the step)."""
        import jax.numpy as jnp

        from identification.solve import BIG_RESIDUAL

        w = self.weights if args is None else args
        eq, ef = self._raw_fn(z)
        r = jnp.concatenate([eq * w[0], ef * w[1]]) * scale
        return jnp.where(jnp.all(jnp.isfinite(r)), r, BIG_RESIDUAL)

    def primal_residual(self, z, args=None):
        """Weighted residuals (the jitted simulation of :meth:`set_scales`, weighted)."""
        import jax.numpy as jnp

        w = self.weights if args is None else args
        eq, ef = self._raw(jnp.asarray(z))
        return jnp.concatenate([eq * w[0], ef * w[1]])

    def residuals(self, z):
        """Weighted residuals at the current scales (numpy)."""
        return np.asarray(self.primal_residual(z))

    def jacobian(self, z):
        """∂r/∂z at the current scales, by forward mode (jitted, numpy)."""
        import jax.numpy as jnp

        return np.asarray(self._jac(jnp.asarray(z), self.weights))

    def physical(self, z) -> dict:
        from identification.parametrization import from_free
        from robotau_jax.emps_axis import FRACTION, SIGNED

        phys = from_free(self.names, np.asarray(z), signed=SIGNED, fraction=FRACTION)
        return {**self.fixed, **{k: float(v) for k, v in phys.items()}}


# Stop tolerance of the loop for these fits: the stop rule's window test at FIT_FTOL·σ̂²
# (identification.solve.converged; the loop's default is 0.5·σ̂²). The results are reported
# to 4 significant digits, finer than the default resolves where the cost is flat: k and
# tau_c of the compliant model carry σ ≈ 2 % of their values, and with the offset free
# (the separability fit) Fc⁺, Fc⁻ and the offset lie in a valley (column-scaled condition
# number ≈ 540) along which the cost falls by less than 0.5·σ̂² per window well before the
# minimum.
FIT_FTOL = 1e-3


def fit(prob: OutputError, z0, max_iter: int = 40, *, ftol: float = FIT_FTOL, tag: str = "",
        progress: bool = False, t0: float | None = None):
    """One fit of ``prob`` at its current channel scales from ``z0`` by
    :func:`identification.solve.run`: one start, no prior, at most ``max_iter`` iterations.

    Returns ``(z, r, J, info)``: the solution, the weighted residuals and their Jacobian there
    (as the loop evaluated them at its result), and ``iterations`` (the loop's iterations,
    rejected steps included), ``cost`` (½‖r‖² at ``z``), ``converged`` (by the loop's stop
    rule), ``n_jev`` (evaluations of the residuals with their Jacobian: one per iteration and
    one at the result) and ``n_fev`` (of the residuals alone, at trial points, as the loop
    counts them).
    """
    from identification import solve

    t0 = time.perf_counter() if t0 is None else t0

    def callback(it, Z, loss):
        log(f"{tag} LM iter {it}: cost {float(loss[0]):.6g}  ({time.perf_counter() - t0:.1f} s)")

    run = solve.run(prob, np.asarray(z0, float)[None, :], optimizer="lm", max_iter=max_iter,
                    lr=0.0, checkpoint=None, resume=False,
                    progress=progress, callback=callback, fingerprint="emps", prior_sigma=0,
                    residual_args=prob.weights, ftol=ftol)
    z = run["Z"][0]
    if run.get("final") is not None:
        r = run["final"]["r"][0] / run["scale"][0]
        J = run["final"]["J"][0] / run["scale"][0]
    else:
        r, J = prob.residuals(z), prob.jacobian(z)
    it = int(run["iterations"])
    n = it + (run.get("final") is not None)
    return z, np.asarray(r), np.asarray(J), {
        "iterations": it, "cost": 0.5 * float(r @ r), "converged": bool(run["done_at"][0] >= 0),
        "n_fev": int(run["residual_evaluations"][0]), "n_jev": n}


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


def identify(data: EmpsData, axis, start: dict, fixed=None, max_iter=40, tag="",
             ftol: float = FIT_FTOL):
    """Output-error identification of ``axis`` on ``data`` from physical ``start`` values.

    Two fits by :func:`fit` (at most ``max_iter`` iterations each): channel scales from the
    start, then re-balanced at the first solution (the maximum-likelihood weights are the
    residual levels of the fitted model, not of the start) and fitted again. σ:
    Gauss–Newton (:func:`gauss_newton_cov`) on the Jacobian at the solution.

    Returns ``parameters`` (``value``, ``std``; fixed ones with ``fixed``), ``info``
    (``iterations``, ``n_fev``, ``n_jev`` summed over both fits as :func:`fit` counts them;
    ``cost`` of the second; ``converged``: both met the stop rule within ``max_iter``;
    ``wall_s``; ``scales``), ``separability``, ``z``, ``names`` and ``problem``.
    """
    from identification.parametrization import dphys_dfree, to_free
    from robotau_jax.emps_axis import FRACTION, SIGNED

    names = tuple(n for n in axis.names if n not in (fixed or {}))
    prob = OutputError(data, axis, names, fixed)
    z0 = np.asarray(to_free(names, start, signed=SIGNED, fraction=FRACTION))
    t0 = time.perf_counter()
    prob.set_scales(z0)
    z, _, _, info1 = fit(prob, z0, max_iter, ftol=ftol, tag=tag, t0=t0)
    prob.set_scales(z)
    z, r, J, info2 = fit(prob, z, max_iter, ftol=ftol, tag=tag, t0=t0)
    info = {"iterations": info1["iterations"] + info2["iterations"], "cost": info2["cost"],
            "converged": info1["converged"] and info2["converged"],
            "n_fev": info1["n_fev"] + info2["n_fev"], "n_jev": info1["n_jev"] + info2["n_jev"],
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


__all__ = ["FIT_FTOL", "OutputError", "fit", "gauss_newton_cov", "identify",
           "scipy_comparison", "separability"]
