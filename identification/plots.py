"""Every figure the toolkit draws, headless (matplotlib's Agg backend), written atomically."""

from __future__ import annotations

import math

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
