r"""Identification of the EMPS servo axis from its real recordings (Janot, Gautier & Brunot,
2019: ``DATA_EMPS.mat`` for estimation, ``DATA_EMPS_PULSES.mat`` for validation).

One concept per module:

    data           loading (errors that name the file and the missing variable), the
                   published numbers, filtered measured derivatives, the relative errors
    idim           IDIM-LS, the reference method: the inverse model ``gτ·vir = M·q̈ +
                   Fv·q̇ + Fc·sign(q̇) + offset`` by least squares on Butterworth-filtered
                   central-difference derivatives, decimated by 10 (the benchmark's recipe)
    simulation     the closed loop of :mod:`robotau_jax.emps_axis` on a recording's
                   reference and pulses, and its errors against the measurement
    output_error   output-error identification through that differentiable loop
                   (DIDIM-like) by the shared Levenberg–Marquardt loop of
                   :mod:`identification.solve` on the exact forward-mode Jacobian, with
                   Gauss–Newton standard deviations and a separability analysis
    study          everything ``robotau emps`` reports

Every public name of these modules is importable from here (``from identification import
emps as E; E.load_emps(...)``).
"""

from __future__ import annotations

from identification.progress import log

from .data import (BORDER, DECIMATE, FILTER_HZ, FILTER_ORDER, PUBLISHED, REQUIRED, SIGNALS,
                   EmpsData, acceleration_like_for_like, butter_filtfilt, controller_residual,
                   default_data_dir, load_emps, measured_derivatives, relative_errors)
from .idim import IDIM_COLUMNS, idim_ls
from .output_error import (FIT_FTOL, OutputError, fit, gauss_newton_cov, identify, scipy_comparison,
                           separability)
from .simulation import evaluate, loop_of, simulate_params, start_of
from .study import EXTRA_START, run_study

__all__ = ["BORDER", "DECIMATE", "EXTRA_START", "FILTER_HZ", "FILTER_ORDER", "FIT_FTOL",
           "IDIM_COLUMNS",
           "PUBLISHED", "REQUIRED", "SIGNALS", "EmpsData", "OutputError",
           "acceleration_like_for_like", "butter_filtfilt", "controller_residual",
           "default_data_dir", "evaluate", "fit", "gauss_newton_cov", "identify", "idim_ls",
           "load_emps", "log", "loop_of", "measured_derivatives",
           "relative_errors", "run_study", "scipy_comparison", "separability",
           "simulate_params", "start_of"]
