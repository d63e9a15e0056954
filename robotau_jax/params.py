"""Every physical parameter of ROBOTAU, by its thesis symbol, as one immutable pytree.

Names follow the thesis with the joint suffix ``b`` (base, θ), ``h`` (horizontal, r) and
``v`` (vertical, z): ``Jmb`` is the base motor inertia, ``KT2v`` the stiffness of the
vertical carriage belt, ``Jp4h`` the inertia of the fourth pulley of the horizontal drive.
All values are SI: kg, m, s, rad, N, N·m, V, Ω, H.

Per joint ``j``, the drive chain is

    motor (Jmj, Ktj, Raj, Laj, cmj) ─ pulley 1 (Jp1j, c1j)
        ─ belt KT1j, ratio ij ─ shaft 2 with pulleys 2+3 (Jp2j + Jp3j, c2j)
        ─ belt KT2j ─ pulley 4 (Jp4j, radius rp4j) / link (c3j)

For the base, the second belt has ratio ``ib`` again (two 6:1 stages, 36:1 total); for r
and z it drives the carriage through pulley 3 of radius ``rp3j``.

Presets
-------
``thesis_tables`` (default)
    Tabelas 1–3 and Apêndice A in SI, as ``docs/model.md`` explains:
    Jm from kg·cm² (×1e-4), cm = 0.5 N·m·s/rad, base ratio 6 *per stage*.
``thesis_appendix_g``
    The numbers the thesis itself used in Apêndice G (Tabelas 7–9): motor inertias 100×
    the table (Jmv = 0.0039 kg·m²) and the total base ratio 36 used in each stage, as
    eqs. 77 write it. Only useful to reproduce the thesis.

The voltage limits ``Umaxj`` are the voltage that drives the catalogue peak current
Imax into a stalled motor, ``Umax = Ra·Imax`` (Anexos A–B: G414-603 20 A, G414-414 15 A,
G413-404 10.6 A), so that the armature current can never exceed the peak rating.

Coulomb friction ``Fcj`` acts on the link coordinate (N·m for θ, N for r and z) and is
zero in both presets, as in the thesis.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path

import equinox as eqx

from ._io import unique_keys

Scalar = float  # a Python float, or a JAX scalar once inside jit/vmap

JOINTS = ("b", "h", "v")

_MOTOR = ("Jm", "Kt", "Ra", "La", "cm", "Umax")
_TRANS = ("Jp1", "Jp2", "Jp3", "Jp4", "c1", "c2", "c3", "KT1", "KT2", "i",
          "rp1", "rp2", "rp3", "rp4", "Fc")


class Params(eqx.Module):
    """All ROBOTAU parameters (SI). Build with :func:`preset`, change with :meth:`replace`."""

    # Motors (Tabela 1, Anexos A-B)
    Jmb: Scalar; Jmh: Scalar; Jmv: Scalar          # motor inertia [kg·m²]
    Ktb: Scalar; Kth: Scalar; Ktv: Scalar          # torque = back-EMF constant [N·m/A = V·s/rad]
    Rab: Scalar; Rah: Scalar; Rav: Scalar          # armature resistance [Ω]
    Lab: Scalar; Lah: Scalar; Lav: Scalar          # armature inductance [H]
    cmb: Scalar; cmh: Scalar; cmv: Scalar          # motor viscous damping [N·m·s/rad]
    Umaxb: Scalar; Umaxh: Scalar; Umaxv: Scalar    # armature voltage limit [V]
    # Transmissions (Tabelas 2-3)
    Jp1b: Scalar; Jp1h: Scalar; Jp1v: Scalar       # pulley inertias [kg·m²]
    Jp2b: Scalar; Jp2h: Scalar; Jp2v: Scalar
    Jp3b: Scalar; Jp3h: Scalar; Jp3v: Scalar
    Jp4b: Scalar; Jp4h: Scalar; Jp4v: Scalar
    c1b: Scalar; c1h: Scalar; c1v: Scalar          # damping [N·m·s/rad]
    c2b: Scalar; c2h: Scalar; c2v: Scalar
    c3b: Scalar; c3h: Scalar; c3v: Scalar          # link-side damping [N·m·s/rad] (r, z: per pulley-4 rad)
    KT1b: Scalar; KT1h: Scalar; KT1v: Scalar       # first belt stiffness [N·m/rad]
    KT2b: Scalar; KT2h: Scalar; KT2v: Scalar       # second belt [N·m/rad] for b, [N/m] for h, v
    ib: Scalar; ih: Scalar; iv: Scalar             # ratio per belt stage [-]
    rp1b: Scalar; rp1h: Scalar; rp1v: Scalar       # pulley radii [m]
    rp2b: Scalar; rp2h: Scalar; rp2v: Scalar
    rp3b: Scalar; rp3h: Scalar; rp3v: Scalar
    rp4b: Scalar; rp4h: Scalar; rp4v: Scalar
    Fcb: Scalar; Fch: Scalar; Fcv: Scalar          # Coulomb friction on the link [N·m], [N], [N]
    # Rigid body (Apêndice A) and geometry
    m1: Scalar                                      # vertical positioner mass [kg]
    m2: Scalar                                      # horizontal positioner mass [kg]
    Izz1: Scalar                                    # [kg·m²]
    Izz2: Scalar                                    # [kg·m²]
    D: Scalar                                       # offset of the vertical positioner [m]
    g: Scalar                                       # gravity [m/s²], acting along −z
    # Joint limits (Apêndice C)
    theta_min: Scalar; theta_max: Scalar            # [rad]
    r_min: Scalar; r_max: Scalar                    # [m]
    z_min: Scalar; z_max: Scalar                    # [m]

    def replace(self, **changes) -> "Params":
        """A copy with some parameters changed; unknown names are an error listing the valid ones."""
        _check_names(changes, "Params.replace")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        return {n: getattr(self, n) for n in PARAM_NAMES}

    def joint(self, name: str, j: str):
        """``p.joint("KT2", "v") is p.KT2v``."""
        return getattr(self, name + j)

    def stack(self, name: str):
        """The three joints' values of one symbol, in the order b, h, v:
        ``p.stack("Kt") == jnp.stack([p.Ktb, p.Kth, p.Ktv])``."""
        import jax.numpy as jnp

        return jnp.stack([getattr(self, name + j) for j in JOINTS])


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Params))

# What the thesis could not measure and leaves "to be identified in future work".
UNKNOWN_NAMES: tuple[str, ...] = tuple(
    f"{p}{j}" for p in ("Jm", "Jp1", "Jp2", "Jp3", "Jp4", "cm", "c1", "c2", "c3", "KT1", "KT2")
    for j in JOINTS
)

_POSITIVE = tuple(
    n for n in PARAM_NAMES
    if n.startswith(("Jm", "Jp", "Kt", "Ra", "KT", "rp", "Umax")) or n in
    ("ib", "ih", "iv", "m1", "m2", "Izz1", "Izz2")
)
_NONNEGATIVE = tuple(
    n for n in PARAM_NAMES if n.startswith(("La", "cm", "c1", "c2", "c3", "Fc")) or n == "D"
)


def _check_names(names, where: str) -> None:
    unknown = sorted(set(names) - set(PARAM_NAMES))
    if unknown:
        raise ValueError(
            f"{where}: unknown parameter name(s) {unknown}. Valid names: {', '.join(PARAM_NAMES)}"
        )


def validate(p: Params, source: str = "parameters") -> Params:
    """Raise ``ValueError`` naming the parameter if a value is not physical.

    Checked outside ``jit`` (on concrete values): masses, inertias, stiffnesses, ratios, radii,
    resistances, torque constants and voltage limits must be > 0; damping, inductance,
    Coulomb friction and the offset D must be ≥ 0; every value finite; joint limits ordered.
    """
    import numpy as np

    for n in PARAM_NAMES:
        v = np.asarray(getattr(p, n), dtype=float)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{source}: parameter {n} = {v} is not finite")
        if n in _POSITIVE and np.any(v <= 0):
            raise ValueError(f"{source}: parameter {n} = {v} must be > 0 (non-physical value)")
        if n in _NONNEGATIVE and np.any(v < 0):
            raise ValueError(f"{source}: parameter {n} = {v} must be >= 0 (non-physical value)")
    for lo, hi in (("theta_min", "theta_max"), ("r_min", "r_max"), ("z_min", "z_max")):
        if np.any(np.asarray(getattr(p, lo)) >= np.asarray(getattr(p, hi))):
            raise ValueError(f"{source}: joint limit {lo} must be below {hi}")
    return p


def _thesis_tables() -> dict[str, float]:
    d: dict[str, float] = {}
    per_joint = {
        # Tabela 1 (Jm kg·cm² → kg·m²; La mH → H), cm = 0.5 (docs/model.md, erratum 2)
        "Jm": (2.60e-4, 1.50e-4, 0.39e-4),
        "Kt": (0.80, 0.56, 0.53),
        "Ra": (1.50, 2.70, 4.90),
        "La": (4.60e-3, 5.80e-3, 8.50e-3),
        "cm": (0.5, 0.5, 0.5),
        "Umax": (1.50 * 20.0, 2.70 * 15.0, 4.90 * 10.6),  # Ra·Imax
        # Tabela 2
        "Jp1": (0.001, 0.001, 0.001),
        "Jp2": (0.010, 0.015, 0.015),
        "Jp3": (0.001, 0.001, 0.001),
        "Jp4": (0.010, 0.001, 0.001),
        "c1": (0.5, 0.5, 0.5),
        "c2": (0.5, 0.5, 0.5),
        "c3": (0.5, 0.5, 0.5),
        "KT1": (1e4, 1e4, 1e4),
        "KT2": (1e4, 2e4, 2e4),
        # Tabela 3; base 36:1 in two 6:1 stages (docs/model.md, erratum 4)
        "i": (6.0, 3.0, 3.0),
        "rp1": (0.0210, 0.0240, 0.0240),
        "rp2": (0.1270, 0.0725, 0.0725),
        "rp3": (0.0210, 0.0230, 0.0230),
        "rp4": (0.1270, 0.0230, 0.0230),
        "Fc": (0.0, 0.0, 0.0),
    }
    for name, vals in per_joint.items():
        for j, v in zip(JOINTS, vals):
            d[name + j] = float(v)
    d.update(m1=46.0, m2=21.0, Izz1=0.1916, Izz2=3.0436, D=0.135, g=9.81,
             theta_min=0.0, theta_max=math.pi, r_min=0.270, r_max=0.710,
             z_min=0.175, z_max=0.860)
    return d


def _thesis_appendix_g() -> dict[str, float]:
    d = _thesis_tables()
    for j in JOINTS:
        d["Jm" + j] *= 100.0   # Apêndice G: Jmv = 0.0039 (docs/model.md, erratum 1)
    d["ib"] = 36.0             # eqs. 77 use the total ratio in each stage (docs/model.md, erratum 4)
    return d


PRESETS: dict[str, callable] = {
    "thesis_tables": _thesis_tables,
    "thesis_appendix_g": _thesis_appendix_g,
}


def require_float64() -> None:
    """robotau_jax computes in float64; fail early, with the fix, when JAX is set to float32."""
    import jax

    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "robotau_jax needs JAX in float64: call jax.config.update('jax_enable_x64', True) "
            "before building parameters (the robotau command does this itself)")


def preset(name: str = "thesis_tables", **overrides: float) -> Params:
    """A named parameter set, optionally with some values overridden."""
    require_float64()
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")
    values = PRESETS[name]()
    _check_names(overrides, f"preset {name!r}")
    values.update({k: float(v) for k, v in overrides.items()})
    return validate(Params(**values), f"preset {name!r}")


def from_dict(values: Mapping[str, float], base: str | Params = "thesis_tables",
              source: str = "parameters") -> Params:
    """Override a preset (or a given ``Params``) with ``{name: value}``, checked."""
    _check_names(values, source)
    bad = [k for k, v in values.items() if not isinstance(v, (int, float)) or isinstance(v, bool)]
    if bad:
        raise ValueError(f"{source}: parameter(s) {bad} must be numbers")
    floats = {}
    for k, v in values.items():
        try:
            floats[k] = float(v)
        except OverflowError:
            raise ValueError(f"{source}: parameter {k} is an integer beyond the range of a float") from None
    p = preset(base) if isinstance(base, str) else base
    return validate(dataclasses.replace(p, **floats), source)


def load_params(path: str | os.PathLike, base: str | Params = "thesis_tables") -> Params:
    """Read ``{name: value}`` JSON overriding ``base``.

    Also accepts an identification result (``{"parameters": {name: {"value": …}}}``), so the
    output of ``robotau identify`` can be fed straight back as ``--params``; its other keys are
    not read, and a parameter name among them is refused.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, not a parameter file")
    try:
        raw = json.loads(path.read_bytes().decode("utf-8-sig"), parse_constant=_reject_constant,
                         object_pairs_hook=unique_keys)
    except FileNotFoundError:
        raise ValueError(f"{path}: parameter file not found") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a UTF-8 text file") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object {{name: value}}")
    if "parameters" in raw and not isinstance(raw["parameters"], dict):
        raise ValueError(f"{path}: 'parameters' must be an object {{name: value}}")
    if "parameters" in raw:
        # beside "parameters" the file's other keys are not read (a result's fit, groups, ...);
        # a parameter among them would be silently dropped
        stray = [k for k in raw if k != "parameters" and k in PARAM_NAMES]
        if stray:
            raise ValueError(f"{path}: {', '.join(stray)} beside 'parameters' would not be read; "
                             "put every parameter inside 'parameters'")
        flat = {}
        for k, v in raw["parameters"].items():
            if isinstance(v, dict):
                if "value" not in v:
                    raise ValueError(f"{path}: parameters.{k} is an object without a 'value' "
                                     "(expected {name: number} or an identification result)")
                v = v["value"]
            flat[k] = v
        raw = flat
    return from_dict(raw, base, source=str(path))


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number in strict JSON")


def save_params(p: Params, path: str | os.PathLike) -> None:
    """Write all parameters as ``{name: value}`` JSON, atomically."""
    from ._io import atomic_write_text

    atomic_write_text(path, json.dumps({k: float(v) for k, v in p.to_dict().items()}, indent=2) + "\n")
