"""robotau_jax: a differentiable simulator of the ROBOTAU cylindrical robot arm.

Public API (kept small on purpose; submodules hold the rest):

- parameters: :class:`Params`, :func:`preset`, :func:`load_params`, :func:`save_params`
"""

import jax as _jax

# Identification and gradient checks need float64; everything here is SI and double precision.
_jax.config.update("jax_enable_x64", True)

from .params import PARAM_NAMES, Params, load_params, preset, save_params, validate  # noqa: E402

__all__ = ["PARAM_NAMES", "Params", "load_params", "preset", "save_params", "validate"]
