r"""The shipped recording fitted in CasADi, the way its own examples do it, and by ``identify``.

    python benchmarks/casadi_fit.py [--substeps N] [--codegen] [--json-out benchmarks/casadi_fit.json]

``--substeps`` defaults to what ``identify`` picks at the start (``replay.substeps``: 9 with
``H_LAMBDA = 1``); another value makes the CasADi side solve a different discretization
(a warning says so). ``--codegen`` also times CasADi's generated C (gcc -O1, about a minute of
compiling on 2 cores). Results: ``--json-out``, and the tables of
``docs/identification_speed.md`` on stdout (``--from-json`` prints them again).

The problem (the same on both sides, in one process):

* data: ``data/robotau_synthetic_01.csv`` and its sidecar; the closed-loop replay of
  :func:`identification.replay.closed_loop_fixed`: the sidecar's PID on the motor encoders
  (link units through ``drive.motor_to_link_ratio``), integrators starting at the hold voltage
  minus ``u_ff``, the reference linear between samples (velocity reference: central
  differences), classical RK4 with ``n_sub`` substeps per 5 ms sample, from the static
  equilibrium whose encoders read the first reference sample (four Newton steps, as
  :func:`robotau_jax.equilibrium.static_equilibrium`); outputs the motor encoders, the link
  positions and the PID voltages;
* model: the 18-state ``lagrange`` model, the right-hand side of
  ``benchmarks/numpy_model.py`` (:func:`numpy_model_rhs`) written again on CasADi symbols;
* parameters: the 24 base groups in log coordinates, g = g0·exp(z) (members scaled together),
  started where ``robotau demo`` starts (truth × exp(U(−ln 2, ln 2)), numpy seed 0);
* residuals: the noise-scaled output errors of all 9 signals and the prior w·(z − 0), w = 1
  (``solve.PRIOR_SIGMA``).

CasADi side, as ``docs/examples/python/sysid.py`` does it: an RK4 ``Function`` of one substep,
``n_sub`` of them called in one sample ``Function``, ``expand()``-ed to SX, ``mapaccum`` over the
samples (an MX graph of the SX virtual machine), the exact Jacobian by ``jacobian``; then a plain
Levenberg–Marquardt loop in NumPy on CasADi's residual and Jacobian: the same iteration as
:mod:`identification.lm` (Levenberg damping relative to max diag JᵀJ, Nielsen's update,
geodesic acceleration from the velocity's trial, up to ``TRIES`` damped steps per
Jacobian, the extension of a step the model underestimated) and the same stop rule (:func:`identification.solve.converged`), so the two sides take
the same steps and only the residual/Jacobian machinery differs.

Our side: ``identify(csv, estimate="unknown", init=<that start>, n_starts=1, max_iter=150)``,
first call in the process (compilation included), iteration times from its callback.

Checks (after the timings): the CasADi right-hand side against ``Lagrange()`` on random states
(op by op ~1e-15 relative; the jitted model differs by ~2e-10 where belt forces cancel), the whole CasADi simulation against ``closed_loop_fixed`` with the same
``n_sub`` (≤ 1e-8 relative to each signal's range), and CasADi's Jacobian at the start against
JAX's forward-mode one (``Problem.jacobian``).
"""

from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
jax.config.update("jax_enable_x64", True)

try:
    import casadi as ca  # noqa: E402
except ImportError:                                   # pragma: no cover
    sys.exit("benchmarks/casadi_fit.py needs CasADi: pip install -e '.[bench]' (or pip install casadi)")

from benchmarks.numpy_model import numpy_params  # noqa: E402
from identification import solve  # noqa: E402
from identification.lm import (ACCEL_MAX, EXTEND_MAX, LAMBDA0, LAMBDA_RANGE, RHO_EXTEND, RHO_GOOD,  # noqa: E402
                               RHO_MIN, TRIES)
from identification.identify import Problem, identify  # noqa: E402
from identification.parametrization import (BASE_GROUPS_UNKNOWN, group_initial_values,  # noqa: E402
                                            group_name)
from identification.recording import OUTPUTS, load_recording, noise_sigmas  # noqa: E402
from identification.replay import closed_loop_fixed, loop_setup, substeps  # noqa: E402
from robotau_jax.drive import motor_to_link_ratio  # noqa: E402
from robotau_jax.equilibrium import hold_voltage  # noqa: E402
from robotau_jax.layout import drive_coordinates  # noqa: E402
from robotau_jax.models import Lagrange  # noqa: E402
from robotau_jax.params import Params, load_params  # noqa: E402

CSV = ROOT / "data" / "robotau_synthetic_01.csv"
TRUTH = ROOT / "data" / "robotau_synthetic_01_true_params.json"
SIX = ("Jp4h", "c3h", "KT2h", "Jp4v", "c3v", "KT2v")
GROUPS = [tuple(g) for g in BASE_GROUPS_UNKNOWN]
NAMES = [group_name(g) for g in GROUPS]
# the 8 groups of each drive, in BASE_GROUPS_UNKNOWN's order, as the model's coefficients
SLOTS = ("J1", "J2", "J3", "c1", "c2", "c3", "KT1", "KT2")
W_PRIOR = 1.0 / solve.PRIOR_SIGMA


# --- the start of `robotau demo` -------------------------------------------------------------
def demo_start(truth: Params) -> Params:
    rng = np.random.default_rng(0)
    f = np.exp(rng.uniform(-math.log(2.0), math.log(2.0), len(BASE_GROUPS_UNKNOWN)))
    return truth.replace(**{n: getattr(truth, n) * fk for g, fk in zip(BASE_GROUPS_UNKNOWN, f)
                            for n in g})


# --- the model on CasADi symbols ---------------------------------------------------------------
def casadi_model_rhs(C: dict, G, y, u):
    r"""dy/dt of the 18-state Lagrange model, :func:`numpy_model_rhs` on CasADi symbols.

    ``C``: the constants of :func:`numpy_params` (NumPy); ``G``: the 24 base-group values in
    ``BASE_GROUPS_UNKNOWN`` order (symbols: J1 = Jm+Jp1, J2 = Jp2+Jp3, Jp4, c1 = cm+c1, c2, c3,
    KT1, KT2 per drive); ``y`` (18), ``u`` (3) symbols. Only +, −, ×, ÷.
    """
    s4 = [1.0, 1.0 / C["rp4"][1] ** 2, 1.0 / C["rp4"][2] ** 2]
    par = {name: [G[8 * j + k] for j in range(3)] for k, name in enumerate(SLOTS)}
    par["J3"] = [par["J3"][j] * s4[j] for j in range(3)]
    par["c3"] = [par["c3"][j] * s4[j] for j in range(3)]
    i, rp3, Kt, Ra = C["i"], C["rp3"], C["Kt"], C["Ra"]
    th1 = [y[3 * j] for j in range(3)]
    th2 = [y[3 * j + 1] for j in range(3)]
    x = [y[3 * j + 2] for j in range(3)]
    d1 = [y[9 + 3 * j] for j in range(3)]
    d2 = [y[9 + 3 * j + 1] for j in range(3)]
    dx = [y[9 + 3 * j + 2] for j in range(3)]
    f = [[None] * 3 for _ in range(3)]
    for j in range(3):
        k1 = par["KT1"][j] * (th2[j] - th1[j] / i[j])
        f[j][0] = k1 / i[j] + Kt[j] * (u[j] - Kt[j] * d1[j]) / Ra[j] - par["c1"][j] * d1[j]
        if j == 0:
            e2 = x[0] - th2[0] / i[0]
            f[0][1] = -k1 + par["KT2"][0] * e2 / i[0]
            f[0][2] = -par["KT2"][0] * e2
        else:
            k2 = par["KT2"][j] * (rp3[j] * th2[j] - x[j])
            f[j][1] = -k1 - rp3[j] * k2
            f[j][2] = k2
        f[j][1] = f[j][1] - par["c2"][j] * d2[j]
        f[j][2] = f[j][2] - par["c3"][j] * dx[j]
    m2, D = C["m2"], C["D"]
    r, thd, rd = x[1], dx[0], dx[1]
    f[0][2] = f[0][2] - 2.0 * m2 * r * rd * thd
    f[1][2] = f[1][2] + m2 * r * thd * thd
    f[2][2] = f[2][2] - m2 * C["g"]
    M = [[par["J1"][j], par["J2"][j], par["J3"][j]] for j in range(3)]
    M[0][2] = M[0][2] + C["Izz"] + m2 * (D * D + r * r)
    M[1][2] = M[1][2] + m2
    M[2][2] = M[2][2] + m2
    qdd = [[f[j][c] / M[j][c] for c in range(3)] for j in range(3)]
    a, b, mD = M[0][2], M[1][2], m2 * D
    det = a * b - mD * mD
    qdd[0][2] = (b * f[0][2] - mD * f[1][2]) / det
    qdd[1][2] = (a * f[1][2] - mD * f[0][2]) / det
    return ca.vertcat(y[9:], *[qdd[j][c] for j in range(3) for c in range(3)])


class CasadiFit:
    """The residuals r(z) (data, then prior) and their Jacobian as CasADi Functions."""

    def __init__(self, rec, p0: Params, n_sub: int, *, codegen: bool = False):
        t0 = time.perf_counter()
        self.n_sub = n_sub
        setup = loop_setup(rec, p0)
        ts = np.asarray(setup.ts)
        ref_q, ref_qd = np.asarray(setup.ref_q), np.asarray(setup.ref_qd)
        n = ts.size
        C = numpy_params(p0)
        C["rp4"] = np.array([float(getattr(p0, "rp4" + j)) for j in "bhv"])
        N = np.asarray(motor_to_link_ratio(p0))
        kp, ki, kd = (np.asarray(v) for v in (setup.kp, setup.ki, setup.kd))
        kaw, u_ff, umax = (np.asarray(v) for v in (setup.kaw, setup.u_ff, setup.umax))
        self.g0 = group_initial_values(p0, GROUPS)
        self.signals = tuple(c for c in OUTPUTS if c in rec.columns)
        assert self.signals == OUTPUTS, self.signals
        self.sigma = noise_sigmas(rec.meta, self.signals)
        meas = np.column_stack([rec.columns[c] for c in self.signals])
        self.m = meas.size
        P = len(GROUPS)

        # the model and the PID, SX
        G = ca.SX.sym("G", P)
        y = ca.SX.sym("y", 18)
        u = ca.SX.sym("u", 3)
        self.rhs = ca.Function("rhs", [y, u, G], [casadi_model_rhs(C, G, y, u)])

        def pid(s, qr, vr):
            yy, xi = s[:18], s[18:]
            out_u, out_dx = [], []
            for j in range(3):
                e = qr[j] - yy[3 * j] / N[j]
                ed = vr[j] - yy[9 + 3 * j] / N[j]
                raw = kp[j] * e + xi[j] + kd[j] * ed + u_ff[j]
                uj = ca.fmin(ca.fmax(raw, -umax[j]), umax[j])
                out_u.append(uj)
                out_dx.append(ki[j] * e + kaw[j] * (uj - raw))
            return ca.vertcat(*out_u), ca.vertcat(*out_dx)

        # one RK4 substep inside a sample: s (21), a = (t − t_k)/h at its start, the sample's
        # reference (q_k, q_k+1, v_k, v_k+1) and h, the group values
        s = ca.MX.sym("s", 21)
        a = ca.MX.sym("a")
        seg = ca.MX.sym("seg", 13)
        Gm = ca.MX.sym("G", P)
        ss = ca.SX.sym("s", 21)
        aa = ca.SX.sym("a")
        sg = ca.SX.sym("seg", 13)

        def field_sx(sv, av, segv, Gv):
            q0, q1, v0, v1 = segv[0:3], segv[3:6], segv[6:9], segv[9:12]
            qr = q0 + av * (q1 - q0)
            vr = v0 + av * (v1 - v0)
            uu, dxi = pid(sv, qr, vr)
            return ca.vertcat(self.rhs(sv[:18], uu, Gv), dxi)

        field = ca.Function("field", [ss, aa, sg, G], [field_sx(ss, aa, sg, G)])
        h = seg[12]
        dt = h / n_sub
        da = 1.0 / n_sub
        k1 = field(s, a, seg, Gm)
        k2 = field(s + dt / 2 * k1, a + da / 2, seg, Gm)
        k3 = field(s + dt / 2 * k2, a + da / 2, seg, Gm)
        k4 = field(s + dt * k3, a + da, seg, Gm)
        one_step = ca.Function("one_step", [s, a, seg, Gm], [s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
        X = s
        for jj in range(n_sub):
            X = one_step(X, jj * da, seg, Gm)
        one_sample = ca.Function("one_sample", [s, seg, Gm], [X]).expand()
        all_samples = one_sample.mapaccum("all_samples", n - 1)

        # outputs at a sample: motor encoders, links, PID voltage at the sample's own reference
        qr_s, vr_s = ca.SX.sym("qr", 3), ca.SX.sym("vr", 3)
        u_s, _ = pid(ss, qr_s, vr_s)
        output = ca.Function("output", [ss, qr_s, vr_s],
                             [ca.vertcat(ss[0], ss[3], ss[6], ss[2], ss[5], ss[8], u_s)])

        # the static equilibrium: Newton from the unstretched guess, 4 steps as in JAX
        link0 = ref_q[0]
        w0 = np.concatenate([np.asarray(drive_coordinates(p0, jnp.asarray(link0))),
                             np.asarray(hold_voltage(p0, link0))])
        theta1 = N * link0
        w = ca.SX(w0)
        wsym = ca.SX.sym("w", 12)
        acc = self.rhs(ca.vertcat(wsym[:9], ca.SX.zeros(9)), wsym[9:], G)[9:]
        res = ca.Function("eq_res", [wsym, G], [ca.vertcat(acc, wsym[0] - theta1[0], wsym[3] - theta1[1],
                                                          wsym[6] - theta1[2])])
        jres = ca.Function("eq_jac", [wsym, G], [ca.jacobian(res(wsym, G), wsym)])
        for _ in range(4):
            w = w - ca.solve(jres(w, G), res(w, G))
        s0 = ca.vertcat(w[:9], ca.SX.zeros(9), w[9:] - u_ff)
        start = ca.Function("start", [G], [s0])
        self.start = start

        # the whole residual, MX: z → G → s0 → mapaccum → outputs → weighted errors, prior
        z = ca.MX.sym("z", P)
        Gz = ca.DM(self.g0) * ca.exp(z)
        S0 = start(Gz)
        segs = np.vstack([ref_q[:-1].T, ref_q[1:].T, ref_qd[:-1].T, ref_qd[1:].T, np.diff(ts)[None]])
        Xs = all_samples(S0, ca.DM(segs), ca.repmat(Gz, 1, n - 1))
        S = ca.horzcat(S0, Xs)
        Y = output.map(n)(S, ca.DM(ref_q.T), ca.DM(ref_qd.T))
        Wt = ca.DM(np.repeat((1.0 / self.sigma)[:, None], n, axis=1))
        E = (Y - ca.DM(meas.T)) * Wt
        r = ca.vertcat(ca.vec(E), W_PRIOR * z)
        J = ca.jacobian(r, z)
        self.f_sim = ca.Function("sim", [z], [Y.T])
        self.f_r = ca.Function("r", [z], [r])
        self.f_rJ = ca.Function("rJ", [z], [r, J])
        self.setup_s = time.perf_counter() - t0
        self.n_instructions = {"one_sample (SX)": int(one_sample.n_instructions()),
                               "rhs (SX)": int(self.rhs.n_instructions())}
        self.codegen = None
        if codegen:
            self._codegen()

    def _codegen(self):
        """C code of r and (r, J), compiled with the system compiler and loaded back."""
        cc = shutil.which("gcc") or shutil.which("cc")
        if cc is None:
            self.codegen = {"skipped": "no C compiler"}
            return
        t0 = time.perf_counter()
        d = Path(tempfile.mkdtemp(prefix="casadi_fit_"))
        cg = ca.CodeGenerator("casadi_fit.c")
        cg.add(self.f_r)
        cg.add(self.f_rJ)
        cg.generate(str(d) + os.sep)
        t1 = time.perf_counter()
        so = d / "casadi_fit.so"
        flags = ["-O1", "-shared", "-fPIC"]   # -O1: ~75 s for the 25 MB of C
        subprocess.run([cc, *flags, str(d / "casadi_fit.c"), "-o", str(so), "-lm"], check=True)
        t2 = time.perf_counter()
        self.f_r_c = ca.external("r", str(so))
        self.f_rJ_c = ca.external("rJ", str(so))
        self.codegen = {"generate_s": t1 - t0, "compile_s": t2 - t1, "compiler": f"{cc} {' '.join(flags)}",
                        "c_bytes": (d / "casadi_fit.c").stat().st_size, "dir": str(d)}
        atexit.register(shutil.rmtree, d, True)      # the temporary C and .so, at exit

    def residual(self, z, compiled=False):
        f = self.f_r_c if compiled else self.f_r
        return np.asarray(f(z)).ravel()

    def residual_jacobian(self, z, compiled=False):
        f = self.f_rJ_c if compiled else self.f_rJ
        r, J = f(z)
        return np.asarray(r).ravel(), np.asarray(J)


def lm_numpy(fit: CasadiFit, z0: np.ndarray, max_iter: int, compiled: bool = False) -> dict:
    """identification.lm.step in NumPy (one start), stopped by identification.solve.converged:
    an iteration is one Jacobian and up to TRIES damped steps, each a trial of the velocity v
    and, where the model did not hold well along it, of the accelerated step v + ½a; a taken
    step with ρ ≥ RHO_EXTEND doubled while that lowers the cost."""
    m = fit.m
    z = np.asarray(z0, float).copy()
    lam, nu, rejections, step = LAMBDA0, 2.0, 0, math.inf
    hist_loss: list[np.ndarray] = []
    hist_z = [z[None].copy()]
    it_times, n_jac, n_res = [], 0, 0
    t_start = time.perf_counter()
    it = 0
    done_at = -1
    while it < max_iter and done_at < 0:
        t_it = time.perf_counter()
        r, J = fit.residual_jacobian(z, compiled)
        n_jac += 1
        if not hist_loss:
            hist_loss.append(np.array([0.5 * float(r[:m] @ r[:m])]))
        g = J.T @ r
        H = J.T @ J
        w, V = np.linalg.eigh(H)
        keep = w > np.finfo(float).eps * z.size * max(w.max(), 0.0)
        dec = 0.5 * float(np.sum((V.T @ g)[keep] ** 2 / w[keep]))
        cost = 0.5 * r @ r
        ok = False
        for _ in range(TRIES):
            A = H + lam * np.max(np.diag(H)) * np.eye(z.size)
            v = np.linalg.solve(A, -g)
            predicted = -(g @ v + 0.5 * v @ H @ v)

            def ratio(r_x):
                c_x = 0.5 * r_x @ r_x
                rho_x = (cost - c_x) / (predicted if predicted > 0 else math.inf)
                return c_x, rho_x, bool(np.isfinite(c_x) and rho_x > RHO_MIN)
            r_v = fit.residual(z + v, compiled)
            n_res += 1
            c_v, rho_v, ok_v = ratio(r_v)
            chosen = (v, r_v, rho_v) if ok_v else None
            if not (ok_v and rho_v >= RHO_GOOD):
                a = np.linalg.solve(A, -(J.T @ (2.0 * (r_v - r - J @ v))))
                d_acc = v + 0.5 * a
                if np.all(np.isfinite(d_acc)) and 2.0 * np.linalg.norm(a) <= ACCEL_MAX * np.linalg.norm(v):
                    r_a = fit.residual(z + d_acc, compiled)
                    n_res += 1
                    c_a, rho_a, ok_a = ratio(r_a)
                    if ok_a and (not ok_v or c_a < c_v):
                        chosen = (d_acc, r_a, rho_a)
            ok = chosen is not None
            step = float(np.max(np.abs(np.where(np.isfinite(v), v, np.inf)))) if not ok else \
                float(np.max(np.abs(chosen[0])))
            if ok:
                lam, nu = lam * max(1.0 / 3.0, 1.0 - (2.0 * chosen[2] - 1.0) ** 3), 2.0
            else:
                lam, nu = lam * nu, 2.0 * nu
            lam = min(max(lam, LAMBDA_RANGE[0]), LAMBDA_RANGE[1])
            if ok:
                delta, r = chosen[0], chosen[1]
                if chosen[2] >= RHO_EXTEND:        # the extension: doubled while the cost falls
                    c_best = 0.5 * r @ r
                    for _ in range(EXTEND_MAX):
                        r_x = fit.residual(z + 2.0 * delta, compiled)
                        n_res += 1
                        c_x = 0.5 * r_x @ r_x
                        if not (np.isfinite(c_x) and c_x < c_best):
                            break
                        delta, r, c_best = 2.0 * delta, r_x, c_x
                z = z + delta
                break
        rejections = 0 if ok else rejections + 1
        it += 1
        hist_loss.append(np.array([0.5 * float(r[:m] @ r[:m])]))
        done = solve.converged(hist_loss, hist_z, z[None], np.array([ok]), np.array([step]),
                               np.array([rejections]), m, "lm", decrement=np.array([dec]))
        if bool(done[0]):
            done_at = it
        hist_z.append(z[None].copy())
        it_times.append(time.perf_counter() - t_it)
    total = time.perf_counter() - t_start
    r_final = fit.residual(z, compiled)
    return {"z": z, "iterations": it, "converged": done_at >= 0, "loop_s": total,
            "iteration_s": it_times, "n_jacobian": n_jac, "n_residual": n_res,
            "data_cost": 0.5 * float(r_final[:m] @ r_final[:m]),
            "cost_with_prior": 0.5 * float(r_final @ r_final), "hist_loss": [float(h[0]) for h in hist_loss]}


# --- checks ------------------------------------------------------------------------------------
def rhs_check(fit: CasadiFit, p: Params, n: int = 50, seed: int = 1) -> dict:
    """Largest relative difference of the CasADi RHS and ``Lagrange()`` at random states near
    the recording's equilibrium (the metric of ``numpy_model.rhs_check``), against the JAX
    model evaluated op by op and jitted (XLA fuses and reorders the cancelling belt-force sums,
    which moves its last digits where the terms cancel)."""
    rng = np.random.default_rng(seed)
    model = Lagrange()
    jrhs = jax.jit(lambda y, u: model(p, y, u))
    y0 = np.asarray(rec_equilibrium(p))
    G = fit.g0
    worst = {"eager": 0.0, "jit": 0.0, "jit_rel_to_component_max": 0.0}
    A, B = [], []
    for _ in range(n):
        y = y0 + rng.normal(size=18) * np.r_[np.full(9, 1e-3), np.full(9, 0.1)]
        u = rng.normal(size=3) * 10.0
        b = np.asarray(fit.rhs(y, u, G)).ravel()
        for kind, a in (("eager", np.asarray(model(p, jnp.asarray(y), jnp.asarray(u)))),
                        ("jit", np.asarray(jrhs(y, u)))):
            worst[kind] = max(worst[kind],
                              float(np.max(np.abs(a - b) / (np.abs(a) + 1e-9 * np.max(np.abs(a))))))
        A.append(a)
        B.append(b)
    A, B = np.array(A), np.array(B)
    worst["jit_rel_to_component_max"] = float(np.max(np.max(np.abs(A - B), 0) / np.max(np.abs(A), 0)))
    return worst


def rec_equilibrium(p: Params):
    from robotau_jax.equilibrium import static_equilibrium

    rec = load_recording(CSV)
    return static_equilibrium(Lagrange(), p, loop_setup(rec, p).ref_q[0])[0]


def simulation_check(fit: CasadiFit, rec, p0: Params, z: np.ndarray) -> dict:
    """CasADi's outputs against closed_loop_fixed (same n_sub) at log-parameters z."""
    from identification.parametrization import scale_groups

    setup = loop_setup(rec, p0)
    pz = scale_groups(p0, GROUPS, jnp.asarray(z))
    yj = np.asarray(jax.jit(lambda p: closed_loop_fixed(Lagrange(), p, setup, n_sub=fit.n_sub)[0])(pz))
    yc = np.asarray(fit.f_sim(z))
    err = np.max(np.abs(yc - yj), axis=0)
    rel = err / np.max(np.abs(yj), axis=0)
    return {"max_rel_to_signal_max": float(np.max(rel)), "max_err_in_sigma": float(np.max(err / fit.sigma)),
            "per_signal_rel": {s: float(v) for s, v in zip(OUTPUTS, rel)}}


def jacobian_check(fit: CasadiFit, rec, p0: Params, z: np.ndarray) -> dict:
    prob = Problem(rec, p0, GROUPS, n_sub=fit.n_sub)
    Jj = prob.jacobian(z)
    rc, Jc = fit.residual_jacobian(z)
    rj = np.asarray(prob.primal_residual(z))
    Jc = Jc[:fit.m]
    col = np.linalg.norm(Jj, axis=0)
    return {"max_col_rel": float(np.max(np.linalg.norm(Jc - Jj, axis=0) / col)),
            "residual_max_abs_diff": float(np.max(np.abs(rc[:fit.m] - rj)))}


# --- the run ---------------------------------------------------------------------------------------
def load() -> float:
    return float(os.getloadavg()[0])


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def summarize_iterations(times: list[float]) -> dict:
    t = np.asarray(times)
    return {"median_s": float(np.median(t)), "mean_s": float(np.mean(t)), "min_s": float(np.min(t)),
            "max_s": float(np.max(t))} if t.size else {}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--substeps", type=int, default=None,
                    help="RK4 substeps per sample on the CasADi side (default: what identify picks, "
                         "replay.substeps at the start: 8 on the shipped recording)")
    ap.add_argument("--max-iter", type=int, default=150)
    ap.add_argument("--json-out", default=str(ROOT / "benchmarks" / "casadi_fit.json"))
    ap.add_argument("--codegen", action="store_true", help="also time CasADi's generated C (gcc)")
    ap.add_argument("--skip-identify", action="store_true")
    ap.add_argument("--skip-checks", action="store_true")
    ap.add_argument("--from-json", action="store_true", help="only print the tables of --json-out")
    args = ap.parse_args(argv)
    if args.from_json:
        print(markdown(json.loads(Path(args.json_out).read_text())))
        return
    cmd = "python benchmarks/casadi_fit.py " + " ".join(argv if argv is not None else sys.argv[1:])
    out: dict = {"command": cmd.strip(), "machine": {
        "platform.processor()": platform.processor(), "cpu": cpu_name(), "os.cpu_count()": os.cpu_count(),
        "python": platform.python_version(), "casadi": ca.__version__, "jax": jax.__version__,
        "numpy": np.__version__, "load_1min_at_start": load()}}

    rec = load_recording(CSV)
    truth = load_params(TRUTH)
    p0 = demo_start(truth)
    n_id = substeps(Lagrange(), p0, loop_setup(rec, p0))
    n_sub = args.substeps or n_id
    out["n_sub"] = n_sub
    out["n_sub_identify"] = n_id
    if n_sub != n_id:
        print(f"warning: identify uses {n_id} substeps at this start, CasADi {n_sub}", file=sys.stderr)
    true_g = np.array([sum(float(getattr(truth, n)) for n in g) for g in GROUPS])
    six = [NAMES.index(s) for s in SIX]

    # CasADi
    load_before = load()
    fit = CasadiFit(rec, p0, n_sub)
    print(f"casadi setup {fit.setup_s:.2f} s; instructions {fit.n_instructions}", flush=True)
    z0 = np.zeros(len(GROUPS))
    t = time.perf_counter()
    fit.residual_jacobian(z0)
    first_rj = time.perf_counter() - t
    t = time.perf_counter()
    fit.residual(z0)
    first_r = time.perf_counter() - t
    res = lm_numpy(fit, z0, args.max_iter)
    cas = {"backend": "SX virtual machine (expanded sample Function, MX mapaccum over samples)",
           "solver": "Levenberg-Marquardt in NumPy (identification.lm's rule)",
           "setup_s": fit.setup_s + first_rj + first_r, "construction_s": fit.setup_s,
           "first_rJ_eval_s": first_rj, "first_r_eval_s": first_r,
           "iteration": summarize_iterations(res["iteration_s"]),
           "iterations": res["iterations"], "converged": res["converged"], "loop_s": res["loop_s"],
           "total_s": fit.setup_s + first_rj + first_r + res["loop_s"],
           "n_jacobian": res["n_jacobian"], "n_residual": res["n_residual"],
           "data_cost": res["data_cost"], "cost_with_prior": res["cost_with_prior"],
           "instructions": fit.n_instructions,
           "six_over_truth": {s: float(fit.g0[k] * np.exp(res["z"][k]) / true_g[k]) for s, k in zip(SIX, six)},
           "all_over_truth": {n: float(fit.g0[k] * np.exp(res["z"][k]) / true_g[k]) for k, n in enumerate(NAMES)},
           "load_1min": [load_before, load()]}
    print(f"casadi: {res['iterations']} iterations, {cas['iteration']['median_s']:.3f} s each (median), "
          f"data cost {res['data_cost']:.6g}, total {cas['total_s']:.1f} s", flush=True)
    out["casadi"] = cas
    z_cas = res["z"]

    if args.codegen:
        load_before = load()
        t = time.perf_counter()
        fit._codegen()
        fit.residual_jacobian(z0, True)
        fit.residual(z0, True)
        cg_first = time.perf_counter() - t
        rc = lm_numpy(fit, z0, args.max_iter, compiled=True)
        out["casadi_codegen"] = {**fit.codegen, "setup_s": fit.setup_s + cg_first,
                                 "iteration": summarize_iterations(rc["iteration_s"]),
                                 "iterations": rc["iterations"], "converged": rc["converged"],
                                 "loop_s": rc["loop_s"], "total_s": fit.setup_s + cg_first + rc["loop_s"],
                                 "data_cost": rc["data_cost"],
                                 "six_over_truth": {s: float(fit.g0[k] * np.exp(rc["z"][k]) / true_g[k])
                                                    for s, k in zip(SIX, six)},
                                 "load_1min": [load_before, load()]}
        print(f"casadi C: {rc['iterations']} iterations, "
              f"{out['casadi_codegen']['iteration']['median_s']:.3f} s each", flush=True)

    if not args.skip_identify:
        load_before = load()
        stamps = []
        t = time.perf_counter()
        result = identify(CSV, estimate="unknown", init=p0, n_starts=1, max_iter=args.max_iter,
                          progress=False, callback=lambda it, Z, loss: stamps.append(time.perf_counter()))
        total = time.perf_counter() - t
        per_it = np.diff(stamps)          # iterations 2.. (the first one compiles)
        med = float(np.median(per_it)) if per_it.size else float("nan")
        ours = {"setup_s": total - med * result["iterations"] if per_it.size else None,
                "first_iteration_s": stamps[0] - t if stamps else None,
                "iteration": summarize_iterations(list(per_it)),
                "iterations": result["iterations"], "converged": result["converged"], "total_s": total,
                "wall_time_s": result["wall_time_s"], "optimizer_wall_time_s": result["optimizer_wall_time_s"],
                "data_cost": result["fit"]["cost"], "identifiable": result["identifiable"],
                "six_over_truth": {s: result["groups"][s]["value"] / true_g[NAMES.index(s)] for s in SIX},
                "six_rel_std_pct": {s: result["groups"][s]["rel_std_pct"] for s in SIX},
                "all_over_truth": {n: result["groups"][n]["value"] / true_g[k] for k, n in enumerate(NAMES)},
                "load_1min": [load_before, load()]}
        z_ours = np.log(np.array([result["groups"][n]["value"] for n in NAMES]) / fit.g0)
        ours["max_abs_log_diff_to_casadi"] = float(np.max(np.abs(z_ours - z_cas)))
        print(f"identify: {result['iterations']} iterations, {med:.3f} s each (median), data cost "
              f"{result['fit']['cost']:.6g}, total {total:.1f} s", flush=True)
        out["identify"] = ours

    if not args.skip_checks:
        t = time.perf_counter()
        out["checks"] = {"rhs_max_rel": rhs_check(fit, p0),
                         "simulation_at_start": simulation_check(fit, rec, p0, z0),
                         "simulation_at_casadi_result": simulation_check(fit, rec, p0, z_cas),
                         "jacobian_at_start": jacobian_check(fit, rec, p0, z0)}
        out["checks"]["time_s"] = time.perf_counter() - t
        c = out["checks"]
        print(f"checks: rhs {c['rhs_max_rel']['eager']:.2e} (jit {c['rhs_max_rel']['jit']:.2e}), simulation {c['simulation_at_start']['max_rel_to_signal_max']:.2e}"
              f" / {c['simulation_at_casadi_result']['max_rel_to_signal_max']:.2e}, jacobian "
              f"{c['jacobian_at_start']['max_col_rel']:.2e}", flush=True)
    out["machine"]["load_1min_at_end"] = load()
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(out, indent=1) + "\n")
    print(markdown(out))


def markdown(out: dict) -> str:
    """The tables of docs/identification_speed.md's CasADi section, from the JSON."""
    rows = [("CasADi SX virtual machine, NumPy LM", out.get("casadi")),
            ("CasADi generated C (gcc -O1), NumPy LM", out.get("casadi_codegen")),
            ("`identify` (JAX, first call: compilation included)", out.get("identify"))]
    lines = ["| | setup [s] | per iteration [s] (median) | iterations | total [s] | final data cost ½‖r‖² |",
             "|---|---:|---:|---:|---:|---:|"]
    for name, r in rows:
        if not r:
            continue
        conv = "" if r["converged"] else " (not converged)"
        lines.append(f"| {name} | {r['setup_s']:.1f} | {r['iteration']['median_s']:.3f} | "
                     f"{r['iterations']}{conv} | {r['total_s']:.1f} | {r['data_cost']:.2f} |")
    lines += ["", "| group | " + " | ".join(n for n, r in rows if r) + " |",
              "|---|" + "---:|" * sum(1 for _, r in rows if r)]
    for g in SIX:
        lines.append(f"| {g} | " + " | ".join(f"{r['six_over_truth'][g]:.4f}" for _, r in rows if r) + " |")
    m = out["machine"]
    lines += ["", f"Machine: `platform.processor()` = {m['platform.processor()']!r} ({m['cpu']}), "
              f"`os.cpu_count()` = {m['os.cpu_count()']}; Python {m['python']}, CasADi {m['casadi']}, "
              f"jax {m['jax']}, numpy {m['numpy']}. Command: `{out['command']}`; RK4 substeps per "
              f"sample {out['n_sub']} (identify's own choice at this start: {out['n_sub_identify']}). "
              f"1-minute load average at the start {m['load_1min_at_start']:.2f}, at the end "
              f"{m['load_1min_at_end']:.2f}."]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
