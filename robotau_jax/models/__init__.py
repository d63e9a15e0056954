"""ROBOTAU dynamic models: pure functions ``(params, y, u) -> dy/dt``.

Both share one state layout, so a simulation, a plot or an identification run can swap one
for the other:

    q = (θ1b, θ2b, θ,  θ1h, θ2h, r,  θ1v, θ2v, z)       y = (q, q̇[, i_b, i_h, i_v])

θ1j is the motor shaft, θ2j the intermediate shaft, and θ, r, z the links.
"""

from .lagrange import Lagrange
from ..layout import LINK, MOTOR, N_Q, Q_NAMES, SHAFT, initial_state, rest_state
from .thesis import Thesis, thesis_reduced_vertical

MODELS = {"lagrange": Lagrange, "thesis": Thesis}


def get_model(name: str, **options):
    """``get_model("lagrange", coulomb=True)``; unknown names are an error listing the valid ones."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; valid models: {', '.join(MODELS)}")
    return MODELS[name](**options)


__all__ = ["LINK", "MODELS", "MOTOR", "N_Q", "Q_NAMES", "SHAFT", "Lagrange", "Thesis",
           "get_model", "initial_state", "rest_state", "thesis_reduced_vertical"]
