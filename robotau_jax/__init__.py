"""robotau_jax: a differentiable simulator of the ROBOTAU cylindrical robot arm.

Pure JAX functions in SI units and float64: enable it before use,
``jax.config.update("jax_enable_x64", True)`` (building parameters checks that it is on).
The public API is small on purpose; each concept has its own module:

    params       Params pytree by thesis symbol, presets, JSON load/save, validation
    layout       the 9 generalized coordinates shared by every model; the operating point
    drive        per-joint ratios, motor constants, voltage limits, reflected inertia
    motor        DC servo (eqs. 41-44)
    belt         the two-belt transmission of one joint (energies, forces)
    rigid_body   arm mass matrix, Coriolis, gravity (eq. 76)
    friction     viscous and Coulomb friction laws
    kinematics   fk, ik, Jacobian, workspace                  (thesis §3.1-3.2)
    lspb         linear segments with parabolic blends        (eqs. 26-40)
    trajectory   Cartesian line/arc through the IK            (§3.3, Apêndices E-F)
    models       Lagrange (energy-consistent, default) and Thesis (eqs. 77-79 as written)
    equilibrium  the static equilibrium of any model and its hold voltage
    inputs       open-loop voltages
    references   link references for controllers
    controllers  PID/PD, the thesis's state feedback, full-state feedback, computed torque
    design       gains: pole placement (eq. 98), LQI, classical rules
    simulate     diffrax integration, open loop or with a controller in the loop
    adjoint      how a solve is differentiated (the hand-written Tsit5 reverse mode by default)
    stability    the step cap that keeps explicit steps inside the belt modes' stability region
    linearize    A, B and poles by jax.jacfwd
    metrics      step-response and tracking metrics
    emps_axis    the EMPS servo axis (validation of identification on real recordings)
"""

from .inputs import ConstantInput, SampledInput, step_input
from .models import Lagrange, Thesis, get_model, initial_state
from .params import PARAM_NAMES, Params, load_params, preset, save_params, validate
from .simulate import SimulationError, Trajectory, simulate

__all__ = [
    "PARAM_NAMES", "ConstantInput", "Lagrange", "Params", "SampledInput", "SimulationError",
    "Thesis", "Trajectory", "get_model", "initial_state", "load_params", "preset", "save_params",
    "simulate", "step_input", "validate",
]
