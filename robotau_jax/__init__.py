"""robotau_jax: a differentiable simulator of the ROBOTAU cylindrical robot arm.

The public API is small on purpose; each concept has its own module:

    params       Params pytree by thesis symbol, presets, JSON load/save, validation
    kinematics   fk, ik, Jacobian, workspace                  (thesis §3.1-3.2)
    trajectory   LSPB, Cartesian line/arc through the IK      (§3.3, Apêndices E-F)
    motor        DC servo (eqs. 41-44)
    belt         the two-belt transmission of one joint (energies, forces)
    rigid_body   arm mass matrix, Coriolis, gravity (eq. 76)
    models       Lagrange (energy-consistent, default) and Thesis (eqs. 77-79 as written)
    simulate     diffrax integration, open loop or with a controller in the loop
    stability    the step cap that keeps explicit steps inside the belt modes' stability region
    adjoint      the reverse-mode derivative of the Tsit5 solve, written out step by step
    controllers  PID/PD, the thesis's state feedback, computed torque
    linearize    A, B and poles by jax.jacfwd
"""

import jax as _jax

# Identification and gradient checks need float64; everything here is SI and double precision.
_jax.config.update("jax_enable_x64", True)

from .models import Lagrange, Thesis, get_model, initial_state  # noqa: E402
from .params import PARAM_NAMES, Params, load_params, preset, save_params, validate  # noqa: E402
from .simulate import (ConstantInput, Controller, SampledInput, SimulationError,  # noqa: E402
                       Trajectory, simulate, step_input)

__all__ = [
    "PARAM_NAMES", "ConstantInput", "Controller", "Lagrange", "Params", "SampledInput",
    "SimulationError", "Thesis", "Trajectory", "get_model", "initial_state", "load_params",
    "preset", "save_params", "simulate", "step_input", "validate",
]
