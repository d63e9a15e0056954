r"""Output-error identification through the differentiable closed loop of
:mod:`robotau_jax.emps_axis` (DIDIM-like: the model is simulated in the loop, driven by the
reference ``qg`` and the recorded pulses, and its position and force are fitted to the
recording), with Gauss–Newton standard deviations and a separability analysis.

The fit is the project's Levenberg–Marquardt loop, :func:`identification.solve.run`
(optimistix Levenberg–Marquardt on the exact forward-mode Jacobian of the ``lax.scan``
closed loop, the loop's statistical stop rule), one start and no prior. It runs twice:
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

        @jax.custom_jvp
        def raw_dense(z):
            return raw(z)

        @raw_dense.defjvp
        def raw_dense_jvp(primals, tangents):
            # the whole Jacobian by forward mode, P tangents in one pass of the scan; the
            # tangent map is then J·dz, so that a linearisation costs one Jacobian
            (z,), (dz,) = primals, tangents

            def both(zz):
                out = raw(zz)
                return out, out

            (Jq, Jf), out = jax.jacfwd(both, has_aux=True)(z)
            return out, (Jq @ dz, Jf @ dz)

        self._raw_fn, self._raw_dense = raw, raw_dense
        self._raw = jax.jit(raw)
        self._primal = jax.jit(lambda z, w: self.residual(z, forward=False, args=w))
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
        :attr:`weights`. The closed loop is a ``lax.scan``, differentiable in both modes.
        ``forward=True``: the residual's JVP is the dense forward-mode Jacobian (all P
        tangents in one pass of the scan) applied to the tangent, so that
        ``jax.linearize`` (what Levenberg–Marquardt calls) costs one Jacobian and every
        product with J after it a matrix product; ``forward=False``: the plain scan (for
        reverse mode). A non-finite simulation gives
        :data:`identification.solve.BIG_RESIDUAL` everywhere (LM rejects the step)."""
        import jax.numpy as jnp

        from identification.solve import BIG_RESIDUAL

        w = self.weights if args is None else args
        eq, ef = (self._raw_dense if forward else self._raw_fn)(z)
        r = jnp.concatenate([eq * w[0], ef * w[1]]) * scale
        return jnp.where(jnp.all(jnp.isfinite(r)), r, BIG_RESIDUAL)

    def primal_residual(self, z, args=None):
        """Weighted residuals (jitted)."""
        import jax.numpy as jnp

        return self._primal(jnp.asarray(z), self.weights if args is None else args)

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


def fit(prob: OutputError, z0, max_iter: int = 40, ftol: float | None = None, tag: str = "",
        progress: bool = False, t0: float | None = None) -> tuple[np.ndarray, dict]:
    """One fit of ``prob`` at its current channel scales from ``z0``, by
    :func:`identification.solve.run` (one start, no prior).

    Returns ``(z, info)``; ``info``: ``iterations`` (loop steps, rejected ones included),
    ``cost`` (½‖r‖² at ``z``), ``converged``, ``n_jev`` (the loop's evaluations of the
    residual and its Jacobian together, one per step) and ``n_fev`` (those plus the residual
    evaluation that sets the loop's scaling).
    """
    from identification import solve

    t0 = time.perf_counter() if t0 is None else t0

    def callback(it, Z, loss):
        log(f"{tag} LM step {it}: cost {float(loss[0]):.6g}  ({time.perf_counter() - t0:.1f} s)")

    run = solve.run(prob, np.asarray(z0, float)[None, :], optimizer="lm", max_iter=max_iter,
                    rtol=1e-6, atol=1e-8, lr=0.0, checkpoint=None, resume=False,
                    progress=progress, callback=callback, fingerprint="emps", prior_sigma=0,
                    residual_args=prob.weights, ftol=ftol)
    it = int(run["iterations"])
    return run["Z"][0], {"iterations": it, "cost": float(run["loss"][0]),
                         "converged": bool(run["done_at"][0] >= 0), "n_fev": it + 1, "n_jev": it}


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
             ftol: float | None = None):
    """Output-error identification of ``axis`` on ``data`` from physical ``start`` values.

    Two fits by :func:`fit` (``max_iter`` loop steps each): channel scales from the start,
    then re-balanced at the first solution (the maximum-likelihood weights are the residual
    levels of the fitted model, not of the start) and fitted again. σ: Gauss–Newton
    (:func:`gauss_newton_cov`) on the Jacobian at the solution.

    Returns ``parameters`` (``value``, ``std``; fixed ones with ``fixed``), ``info``
    (``iterations``, ``n_fev``, ``n_jev`` summed over both fits as :func:`fit` counts
    them, ``cost`` and ``converged`` of the second, ``wall_s``, ``scales``),
    ``separability``, ``z``, ``names`` and ``problem``.
    """
    from identification.parametrization import dphys_dfree, to_free
    from robotau_jax.emps_axis import FRACTION, SIGNED

    names = tuple(n for n in axis.names if n not in (fixed or {}))
    prob = OutputError(data, axis, names, fixed)
    z0 = np.asarray(to_free(names, start, signed=SIGNED, fraction=FRACTION))
    t0 = time.perf_counter()
    prob.set_scales(z0)
    z, info1 = fit(prob, z0, max_iter, ftol=ftol, tag=tag, t0=t0)
    prob.set_scales(z)
    z, info2 = fit(prob, z, max_iter, ftol=ftol, tag=tag, t0=t0)
    r = prob.residuals(z)
    J = prob.jacobian(z)
    info = {"iterations": info1["iterations"] + info2["iterations"], "cost": 0.5 * float(r @ r),
            "converged": info2["converged"],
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


__all__ = ["OutputError", "fit", "gauss_newton_cov", "identify", "scipy_comparison",
           "separability"]
