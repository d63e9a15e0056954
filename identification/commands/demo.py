"""``robotau demo``: run every showcase step and write its files into one folder.

A step is ``Step(name, run)`` with ``run(outdir, ctx) -> dict`` (a JSON-able summary). Steps
run in the order of :data:`STEPS` and share ``ctx``, a dict that starts with
``{"params": Params}``; a step may leave things there for the steps after it (the
kinematics steps leave their ``Samples`` under ``ctx["references"][name]``). To add a step,
append to ``STEPS``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable, NamedTuple

from identification.cli import CLIError, emit


class Step(NamedTuple):
    name: str
    run: Callable[[Path, dict], dict]


def _workspace(outdir: Path, ctx: dict) -> dict:
    from identification.plots import plot_workspace
    from robotau_jax.kinematics import workspace_grid

    ws = workspace_grid(ctx["params"])
    plot_workspace(ws, outdir / "workspace.png")
    return {"files": ["workspace.png"], "points": int(ws.p.shape[0])}


def _reference(kind: str) -> Callable[[Path, dict], dict]:
    def run(outdir: Path, ctx: dict) -> dict:
        from identification.commands.kinematics import build_trajectory, sample_times, summarize
        from identification.io import write_trajectory_csv as write_csv
        from identification.plots import plot_trajectory
        from robotau_jax.trajectory import THESIS_DURATION

        p = ctx["params"]
        traj = build_trajectory(kind, None, None, THESIS_DURATION, float(p.D),
                                theta_ref=0.5 * (float(p.theta_min) + float(p.theta_max)))
        samples = traj.sample(sample_times(THESIS_DURATION, 0.01))
        write_csv(samples, outdir / f"{kind}.csv")
        plot_trajectory(samples, outdir / f"{kind}.png",
                        title=f"ROBOTAU {kind} (Apêndice {'E' if kind == 'line' else 'F'})")
        ctx.setdefault("references", {})[kind] = samples
        return {"files": [f"{kind}.csv", f"{kind}.png"], **summarize(samples, p)}

    return run


def _identify(outdir: Path, ctx: dict) -> dict:
    """The main job: identify the unknown stiffness, damping and inertia groups of the shipped
    (synthetic, labelled) recording ``data/robotau_synthetic_01.csv`` and compare with its truth."""
    from identification.demo import identify_shipped

    res = identify_shipped(outdir, quick=True)
    ctx["identified"] = res["result"]
    res["files"] = [Path(res["result"]).name, Path(res["plot"]).name]
    return res


def _experiment(outdir: Path, ctx: dict) -> dict:
    """Design an experiment at what the identify step found (the shipped truth if it did not
    run), record it with a 1 kHz sampled-data PID, identify it: the belts the smooth shipped
    recording could not determine."""
    from identification.demo import design_record_identify

    return design_record_identify(outdir, ctx.get("identified"))


STEPS: list[Step] = [
    Step("workspace", _workspace),
    Step("line", _reference("line")),
    Step("arc", _reference("arc")),
    Step("identify", _identify),
    Step("experiment", _experiment),
]


def _demo(args) -> int:
    from robotau_jax import preset

    outdir = Path(args.out)
    if outdir.exists() and not outdir.is_dir():
        raise CLIError(f"--out {outdir} exists and is not a directory")
    outdir.mkdir(parents=True, exist_ok=True)
    ctx: dict = {"params": preset()}
    names = [st.name for st in STEPS]
    chosen = names if not args.only else [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in chosen if n not in names]
    if unknown:
        raise CLIError(f"--only: unknown step(s) {unknown}; steps: {', '.join(names)}")
    steps = [st for st in STEPS if st.name in chosen]
    results = {}
    for k, step in enumerate(steps, 1):
        print(f"robotau demo: [{k}/{len(steps)}] {step.name} ...", file=sys.stderr, flush=True)
        results[step.name] = step.run(outdir, ctx)
    lines = [f"robotau demo: wrote into {outdir}/"]
    for name, res in results.items():
        lines.append(f"  {name:<10} {', '.join(res.get('files', []))}")
    emit(args, {"out": str(outdir), "steps": results}, "\n".join(lines))
    return 0


def register(subparsers, parent) -> None:
    sp = subparsers.add_parser(
        "demo", parents=[parent], help="run the showcase steps and write their files",
        description="Write the workspace figure and the thesis's line and arc references "
                    "(CSV + figure), identify the shipped synthetic recording (result JSON + "
                    "figure), then design an experiment at that result, record it with a 1 kHz "
                    "sampled-data PID and identify it (experiment, recording, result, figures), "
                    "all into one folder, and print a summary.")
    sp.add_argument("--out", default="robotau_demo", metavar="DIR",
                    help="output folder (default ./robotau_demo)")
    sp.add_argument("--only", metavar="STEP[,STEP]",
                    help="run only these steps (workspace, line, arc, identify, experiment)")
    sp.set_defaults(func=_demo)
