"""Every figure the toolkit draws, headless (matplotlib's Agg backend), written atomically."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .io import atomic_savefig, pyplot

def plot_workspace(ws, path, title: str = "ROBOTAU workspace (Apêndice C)") -> None:
    """Figura 7: the cylindrical volume seen from above (xy), the front (xz), the side (yz)
    and in 3D; written atomically to ``path``."""
    plt = pyplot()
    p = np.asarray(ws.p)
    fig = plt.figure(figsize=(11, 9))
    views = [((0, 1), "x [m]", "y [m]", "top (xy)"), ((0, 2), "x [m]", "z [m]", "front (xz)"),
             ((1, 2), "y [m]", "z [m]", "side (yz)")]
    for k, ((i, j), xl, yl, name) in enumerate(views):
        ax = fig.add_subplot(2, 2, k + 1)
        ax.plot(p[:, i], p[:, j], "b.", markersize=1)
        ax.set(xlabel=xl, ylabel=yl, title=name, aspect="equal")
        ax.grid(True)
    ax = fig.add_subplot(2, 2, 4, projection="3d")
    ax.plot(p[:, 0], p[:, 1], p[:, 2], "b.", markersize=0.5)
    ax.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]", title="3D")
    ax.view_init(elev=60, azim=-102)  # MATLAB's view(-12, 60)
    fig.suptitle(title)
    try:
        atomic_savefig(fig, path)
    finally:
        plt.close(fig)


def plot_trajectory(samples, path, title: str = "trajectory") -> None:
    """Figuras 9–16: the path in xy, x(t), y(t), θ(t), r(t), z(t), and the joint speeds."""
    plt = pyplot()
    s = {k: np.asarray(getattr(samples, k)) for k in ("t", "p", "pd", "q", "qd")}
    t = s["t"]
    fig, axes = plt.subplots(3, 3, figsize=(13, 10))
    ax = axes[0, 0]
    ax.plot(s["p"][:, 0], s["p"][:, 1], "r-")
    ax.plot(s["p"][::max(1, len(t) // 32), 0], s["p"][::max(1, len(t) // 32), 1], "k*")
    ax.set(xlabel="x [m]", ylabel="y [m]", title="path (xy)", aspect="equal")
    panels = [
        (axes[0, 1], s["p"][:, 0], "x [m]"), (axes[0, 2], s["p"][:, 1], "y [m]"),
        (axes[1, 0], np.degrees(s["q"][:, 0]), "θ [deg]"), (axes[1, 1], s["q"][:, 1], "r [m]"),
        (axes[1, 2], s["q"][:, 2], "z [m]"),
        (axes[2, 0], np.degrees(s["qd"][:, 0]), "dθ/dt [deg/s]"),
        (axes[2, 1], s["qd"][:, 1], "dr/dt [m/s]"), (axes[2, 2], s["qd"][:, 2], "dz/dt [m/s]"),
    ]
    for a, y, label in panels:
        a.plot(t, y, "k-")
        a.set(xlabel="t [s]", ylabel=label)
    for a in axes.flat:
        a.grid(True)
    fig.suptitle(title)
    fig.tight_layout()
    try:
        atomic_savefig(fig, path)
    finally:
        plt.close(fig)


_UNITS = {"theta_mb": "rad", "theta_mh": "rad", "theta_mv": "rad", "theta": "rad", "r": "m",
          "z": "m", "u_b": "V", "u_h": "V", "u_v": "V"}


def plot_signals(path, t, signals, meas: np.ndarray, sim: np.ndarray, title: str = "", extra=None):
    """Measured against simulated signals of a recording, with the residuals below each."""
    plt = pyplot()
    n = len(signals)
    rows = 2 * math.ceil(n / 3) + (2 if extra else 0)
    fig = plt.figure(figsize=(14, 2.1 * rows))
    gs = fig.add_gridspec(rows, 3)
    for k, c in enumerate(signals):
        row, col = 2 * (k // 3), k % 3
        ax = fig.add_subplot(gs[row, col])
        ax.plot(t, meas[:, k], "k", lw=1.0, label="measured")
        ax.plot(t, sim[:, k], "r--", lw=0.9, label="simulated")
        ax.set_ylabel(f"{c} [{_UNITS[c]}]")
        if k == 0:
            ax.legend(fontsize=7)
        ax2 = fig.add_subplot(gs[row + 1, col])
        ax2.plot(t, sim[:, k] - meas[:, k], "b", lw=0.6)
        ax2.set_ylabel(f"residual [{_UNITS[c]}]", fontsize=8)
    if extra:
        extra(fig, gs, rows)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def plot_identification(path, t, signals, meas, sim, run: dict, result: dict, g0, title: str = ""):
    """The fit of the best start, the convergence of every start, and the correlations."""
    names = result["estimated"]

    def extra(fig, gs, rows):
        ax = fig.add_subplot(gs[rows - 2:, 0])
        hl = run["hist_loss"]
        for i in range(hl.shape[1]):
            ax.semilogy(np.maximum(hl[:, i], 1e-300), lw=1)
        ax.set_xlabel("iteration")
        ax.set_ylabel("cost ½‖r‖²")
        ax.set_title("convergence (every start)", fontsize=9)
        ax = fig.add_subplot(gs[rows - 2:, 1])
        hz = run["hist_z"][:, result["best_start"], :]
        vals = np.asarray(g0)[None, :] * np.exp(hz)
        for k in range(vals.shape[1]):
            ax.semilogy(vals[:, k] / vals[-1, k], lw=0.8)
        ax.set_xlabel("iteration")
        ax.set_ylabel("value / final value")
        ax.set_title("parameter convergence (best start)", fontsize=9)
        ax = fig.add_subplot(gs[rows - 2:, 2])
        c = np.asarray(result["correlation"]["matrix"])
        im = ax.imshow(c, vmin=-1, vmax=1, cmap="RdBu_r")
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, rotation=90, fontsize=5)
        ax.set_yticks(range(len(names)))
        ax.set_yticklabels(names, fontsize=5)
        ax.set_title("correlation", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046)

    plot_signals(path, t, signals, meas, sim, title=title, extra=extra)


def plot_joint_std(path, names, alone: dict, together, reported=None) -> None:
    """Several recordings identified together: every group's relative std from each recording
    alone and from all of them (Gauss–Newton, at the joint estimate), and the std reported
    (from simulated repeats, where they were made), against the 2 % line."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(12, 5))
    _std_bars(ax, names, {**alone, "together": together},
              None if reported is None else ("together, reported (simulated repeats)", reported))
    ax.set(ylabel="relative std [%]",
           title="what each recording determines alone and all together (bars: Gauss–Newton at the "
                 "joint estimate, capped at 1e4 %)")
    fig.tight_layout()
    try:
        atomic_savefig(fig, path)
    finally:
        plt.close(fig)


def plot_simulation(path, cols, title):
    """Link positions and voltages of ``robotau simulate``."""
    plt = pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    t = cols["t"]
    for ax, c, unit in zip(axes, ("theta", "r", "z"), ("rad", "m", "m")):
        ax.plot(t, cols[c], label=f"{c} (link)")
        ax.set_ylabel(f"{c} [{unit}]")
        ax.grid(True)
    for c in ("u_b", "u_h", "u_v"):
        axes[3].plot(t, cols[c], label=c)
    axes[3].set_ylabel("voltage [V]")
    axes[3].set_xlabel("t [s]")
    axes[3].legend()
    axes[3].grid(True)
    axes[0].set_title(title)
    atomic_savefig(fig, path)
    plt.close(fig)


def plot_appendix_g(res: dict, plot_dir) -> list[str]:
    """Figuras 24 and 26: the reduced vertical model's closed-loop step with the thesis's K1,
    without and with K2 = 100 (arrays from :func:`identification.thesis.appendix_g_step`)."""
    plt = pyplot()
    paths = []
    for name, title in (("fig24", "POSIÇÃO: ALOCAÇÃO DE PÓLOS (Figura 24)"),
                        ("fig26", "POSIÇÃO: ALOCAÇÃO DE PÓLOS + GANHO PROPORCIONAL (Figura 26)")):
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(res["t"], res[f"{name}_printed_eq98"], label="K1 as printed (eq. 98)")
        ax.plot(res["t"], res[f"{name}_placed"], "--", label="K1 from place_poles")
        if name == "fig26":
            ax.axhline(1.0, color="k", lw=0.5)
        ax.set(title=title, xlabel="Tempo (s)", ylabel="Translação do eixo vertical (m)")
        ax.grid(True)
        ax.legend()
        path = Path(plot_dir) / f"{name}.png"
        atomic_savefig(fig, path)
        plt.close(fig)
        paths.append(str(path))
    return paths


def plot_tracking(a, path, title):
    """Joint errors and the Cartesian path of a tracking run (``robotau track``)."""
    plt = pyplot()
    fig, axs = plt.subplots(2, 2, figsize=(10, 7))
    names = ("θ [rad]", "r [m]", "z [m]")
    for j in range(3):
        ax = axs.flat[j]
        ax.plot(a["ts"], a["q_ref"][:, j] - a["q"][:, j])
        ax.set(xlabel="t [s]", ylabel=f"error {names[j]}")
        ax.grid(True)
    ax = axs.flat[3]
    ax.plot(a["p_ref"][:, 0], a["p_ref"][:, 1], "k--", label="reference")
    ax.plot(a["p"][:, 0], a["p"][:, 1], label="arm")
    ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal")
    ax.legend()
    ax.grid(True)
    fig.suptitle(title)
    atomic_savefig(fig, path)
    plt.close(fig)


def plot_sweep(path, specs, values, res, metric, *, grid: bool, log: bool) -> None:
    """A sweep's metric over one parameter (a line), or two (a heat map on a grid, a scatter
    for random samples); failed members marked."""
    plt = pyplot()
    z = np.where(res["ok"].astype(bool), res[metric], np.nan)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    names = [s.name for s in specs]
    if len(specs) == 2 and grid:
        a, b = specs
        zz = z.reshape(a.n, b.n)
        xa, xb = np.unique(values[a.name]), np.unique(values[b.name])
        im = ax.pcolormesh(xb, xa, np.ma.masked_invalid(zz), shading="nearest")
        bad = ~np.isfinite(zz)
        if bad.any():
            ii, jj = np.nonzero(bad)
            ax.plot(xb[jj], xa[ii], "kx", ms=6, label="failed")
            ax.legend(loc="upper right", fontsize=8)
        fig.colorbar(im, ax=ax, label=metric)
        ax.set_xlabel(b.name)
        ax.set_ylabel(a.name)
    elif len(specs) == 2:
        sc = ax.scatter(values[names[1]], values[names[0]], c=z, s=18)
        fig.colorbar(sc, ax=ax, label=metric)
        ax.set_xlabel(names[1])
        ax.set_ylabel(names[0])
    else:
        x = values[names[0]]
        order = np.argsort(x)
        ax.plot(x[order], z[order], "o-" if grid and len(specs) == 1 else "o", ms=3)
        ax.set_xlabel(names[0] + ("" if len(specs) == 1 else " (other parameters vary)"))
        ax.set_ylabel(metric)
    if log:
        ax.set_xscale("log")
        if len(specs) == 2:
            ax.set_yscale("log")
    ax.set_title(f"robotau sweep: {metric}")
    atomic_savefig(fig, path)
    plt.close(fig)


def plot_figure22(f: dict, path) -> None:
    """Figura 22 from :func:`identification.thesis.figure22`."""
    plt = pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ts, ys = f["ts"], f["ys"]
    ax[0].plot(ts, ys[:, 6] / f["iv"] * f["rp3v"], label="motor θ1v·rp3v/iv [m]")
    ax[0].plot(ts, ys[:, 7] * f["rp3v"], label="shaft θ2v·rp3v [m]")
    ax[0].plot(ts, ys[:, 8], label="carriage z [m]")
    ax[0].set_title("(a) eqs. 80-82, Uv = 1 V step: free integrator")
    ax[0].set_xlabel("t [s]")
    ax[0].legend()
    ax[0].grid(True)
    ax[1].semilogy(f["t_red"], f["z_red"])
    ax[1].set_title("(b) reduced model (eqs. 88-95), Apêndice G input: pole +41.8")
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("|z| = rp4v·|θ2v| [m]")
    ax[1].grid(True, which="both")
    fig.suptitle("Figura 22 - Resposta do elo vertical (sistema instável), reproduced")
    atomic_savefig(fig, path)
    plt.close(fig)



def _std_bars(ax, names, bars: dict, marker: tuple | None = None, cap: float = 1e4) -> None:
    """Relative std [%] per group: one bar per entry of ``bars`` side by side, ``marker``
    (label, values) on the last bar, the 2 % line; log scale, values capped at ``cap``."""
    x = np.arange(len(names))
    w = 0.8 / len(bars)
    for k, (label, std) in enumerate(bars.items()):
        ax.bar(x - 0.4 + w * (k + 0.5), np.minimum(np.asarray(std, float), cap), w, label=label)
    if marker is not None:
        ax.plot(x + 0.4 - w / 2, np.minimum(np.asarray(marker[1], float), cap), "k_", ms=9, mew=2,
                ls="none", label=marker[0])
    ax.axhline(2.0, color="r", lw=0.8, label="2 %")
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=90, fontsize=7)
    ax.legend(fontsize=8)


def plot_experiment(path, res: dict) -> None:
    """``robotau design``: one period of the reference and the added voltage, the spectrum of the
    applied voltage against the closed loop's modes, and the Cramér–Rao relative std of every
    group before and after the design."""
    plt = pyplot()
    t, y = res["t"], res["outputs"]
    period = res["trajectory"].period
    one = t <= period
    q, _ = res["trajectory"](t[one])
    fig, ax = plt.subplots(2, 2, figsize=(14, 9))
    for k, name in enumerate(("theta [rad]", "r [m]", "z [m]")):
        ax[0, 0].plot(t[one], q[:, k] - q[0, k], label=f"{name} − start")
    ax[0, 0].set(xlabel="t [s]", ylabel="reference − start", title="reference, one period")
    ax[0, 0].legend(fontsize=8)
    volt = res["experiment"].voltage
    if volt is not None:
        u = volt(t[one])
        for k, j in enumerate("bhv"):
            ax[0, 1].plot(t[one], u[:, k], lw=0.6, label=f"u_exc_{j}")
        ax[0, 1].set(xlabel="t [s]", ylabel="V", title="voltage added on each drive, one period")
        ax[0, 1].legend(fontsize=8)
    else:
        ax[0, 1].set_axis_off()
    fs = 1.0 / float(t[1] - t[0])
    u_all = y[:, 6:9]
    f = np.fft.rfftfreq(u_all.shape[0], 1.0 / fs)
    for k, j in enumerate("bhv"):
        spec = np.abs(np.fft.rfft(u_all[:, k] - u_all[:, k].mean())) * 2 / u_all.shape[0]
        ax[1, 0].loglog(f[1:], spec[1:] + 1e-12, lw=0.6, label=f"u_{j} (applied)")
    for m in res.get("modes_hz", []):
        ax[1, 0].axvline(m, color="k", lw=0.5, ls=":")
    ax[1, 0].set(xlabel="frequency [Hz] (dotted: closed-loop modes)", ylabel="V",
                 title="spectrum of the applied voltage")
    ax[1, 0].legend(fontsize=8)
    rep = res.get("after_repeats")
    bars = {"before (starting excitation)": 100 * np.asarray(res["before"]),
            "after (designed)": 100 * np.asarray(res["after"])}
    if res.get("after_together") is not None:
        bars["after, with the given recordings"] = 100 * np.asarray(res["after_together"])
    _std_bars(ax[1, 1], res["names"], bars,
              None if rep is None or res.get("after_together") is not None
              else ("after, simulated repeats", 100 * np.asarray(rep)))
    ax[1, 1].set(ylabel="relative std [%] (bars: Cramér–Rao)", title="predicted std per group")
    fig.suptitle(f"designed experiment: {t[-1]:g} s at {fs:g} Hz")
    fig.tight_layout()
    try:
        atomic_savefig(fig, path)
    finally:
        plt.close(fig)
