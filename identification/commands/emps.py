"""``robotau emps``: identify the EMPS servo axis from its real recordings.

    robotau emps [--data DATA_EMPS.mat] [--validate DATA_EMPS_PULSES.mat] [--plot DIR] [--json]

prints ``{"idim_ls": R, "published": R, "models": {name: R}, "best": R, ...}``, R being
``{"parameters": {name: {"value", "std"}}, "estimation": E, "validation": E}`` and E the
relative errors in percent of the closed-loop simulation (see :mod:`identification.emps`).
The files default to ``$ROBOTAU_EMPS_DIR`` or ``../shared/data/emps`` next to the repository.
"""

from __future__ import annotations

from pathlib import Path

from identification.cli import CLIError, emit

MODEL_CHOICES = ("rigid", "asym", "compliant", "two_mass")
DEFAULT_MODELS = ("rigid", "asym", "compliant")


def register(subparsers, parent):
    from identification.emps import default_data_dir

    d = default_data_dir()
    p = subparsers.add_parser(
        "emps", parents=[parent],
        help="identify the EMPS benchmark axis (real recordings) and compare with the published model",
        description="IDIM-LS and closed-loop output-error identification of the EMPS servo axis.",
    )
    p.add_argument("--data", default=str(d / "DATA_EMPS.mat"), help="estimation recording (.mat)")
    p.add_argument("--validate", default=str(d / "DATA_EMPS_PULSES.mat"),
                   help="validation recording with pulses (.mat)")
    p.add_argument("--models", default=",".join(DEFAULT_MODELS),
                   help=f"comma-separated output-error models among {', '.join(MODEL_CHOICES)}")
    p.add_argument("--plot", metavar="DIR", help="write the benchmark-style figures into DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification import emps as E

    models = tuple(m.strip() for m in args.models.split(",") if m.strip())
    bad = [m for m in models if m not in MODEL_CHOICES]
    if bad or not models:
        raise CLIError(f"--models: unknown model(s) {bad}; choose among {', '.join(MODEL_CHOICES)}")
    est = E.load_emps(args.data)
    val = E.load_emps(args.validate, require_pulses=True)
    out = E.run_study(est, val, models=models)
    if args.plot:
        E.log(f"plots → {args.plot}")
        out["plots"] = plot_study(est, val, out, Path(args.plot))
    emit(args, out, text=summary(out))
    return 0


def _row(name, R):
    e, v = R["estimation"], R["validation"]
    return (f"{name:<22} est {e['position']:.4f} {e['velocity']:.3f} {e['acceleration']:7.2f} {e['force']:5.2f}"
            f" | val {v['position']:.4f} {v['velocity']:.3f} {v['acceleration']:7.2f} {v['force']:5.2f}"
            f" | acc(like-for-like) {e['acceleration_filtered']:.2f} / {v['acceleration_filtered']:.2f}")


def summary(out) -> str:
    lines = ["EMPS: relative errors [%] of the closed-loop simulation (position velocity acceleration force)"]
    lines.append(_row("published (our loop)", out["published"]))
    rep = out["published"]["reported"]
    lines.append(f"{'published (paper)':<22} est {rep['estimation']['position']:.4f} {rep['estimation']['velocity']:.3f} "
                 f"{rep['estimation']['acceleration']:7.2f} {rep['estimation']['force']:5.2f} | val "
                 f"{rep['validation']['position']:.4f} {rep['validation']['velocity']:.3f} "
                 f"{rep['validation']['acceleration']:7.2f} {rep['validation']['force']:5.2f}")
    lines.append(_row("IDIM-LS", out["idim_ls"]))
    for k, R in out["models"].items():
        lines.append(_row(f"OE {k}", R))
    lines.append(f"best: {out['best']['model']}")
    for k, p in out["best"]["parameters"].items():
        lines.append(f"  {k:<8} {p['value']:.6g} ± {p['std']:.2g}")
    return "\n".join(lines)


def plot_study(est, val, out, folder: Path) -> list[str]:
    """Benchmark-style figures: measured (blue) against simulated (red), per file."""
    import numpy as np

    from identification import emps as E
    from identification.io import atomic_savefig, pyplot
    from robotau_jax.emps_axis import Axis

    plt = pyplot()
    best = out["best"]
    runs = {
        "published": (Axis("rigid"), {k: v["value"] for k, v in out["published"]["parameters"].items()}),
        "best": (Axis(best["model"]), {k: v["value"] for k, v in best["parameters"].items()}),
    }
    paths = []
    for tag, d in (("estimation", est), ("validation", val)):
        qf, dq, ddq = E.measured_derivatives(d)
        meas = (qf, dq, ddq, d.force)
        sims = {k: E.simulate_params(d, ax, p) for k, (ax, p) in runs.items()}
        for who, s in sims.items():
            fig, axs = plt.subplots(2, 2, figsize=(11, 7))
            for a, m, key, lab in zip(axs.flat, meas, ("q", "v", "a", "force"),
                                      ("Position [m]", "Velocity [m/s]", "Acceleration [m/s²]", "Force [N]")):
                a.plot(d.t, m, "b", lw=0.8, label="measured")
                a.plot(d.t, s[key], "r", lw=0.6, label=f"simulated ({who})")
                a.set_ylabel(lab)
                a.set_xlabel("t [s]")
                a.grid(True)
            axs[0, 0].legend(loc="best", fontsize=8)
            fig.suptitle(f"EMPS {tag} ({Path(d.path).name}): {who} model in the closed loop")
            p = folder / f"emps_{tag}_{who}.png"
            atomic_savefig(fig, p)
            plt.close(fig)
            paths.append(str(p))
        # a close look at one pulse: the flexibility shows in the acceleration and force
        edges = np.flatnonzero(np.diff(d.pulses) != 0)
        i0 = int(edges[len(edges) // 2]) - 50 if len(edges) else d.n // 2
        sl = slice(max(i0, 0), min(i0 + 250, d.n))
        fig, axs = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        axs[0].plot(d.t[sl], ddq[sl], "b", label="measured (filtered)")
        axs[1].plot(d.t[sl], d.force[sl], "b", label="measured")
        for who, s in sims.items():
            axs[0].plot(d.t[sl], s["a"][sl], label=who)
            axs[1].plot(d.t[sl], s["force"][sl], label=who)
        axs[0].set_ylabel("Acceleration [m/s²]")
        axs[1].set_ylabel("Force [N]")
        axs[1].set_xlabel("t [s]")
        for a in axs:
            a.grid(True)
            a.legend(fontsize=8)
        fig.suptitle(f"EMPS {tag}: zoom")
        p = folder / f"emps_{tag}_zoom.png"
        atomic_savefig(fig, p)
        plt.close(fig)
        paths.append(str(p))
    return paths
