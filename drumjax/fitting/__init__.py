"""Calibration of the flow and segregation model to measured profiles.

- :mod:`.observations`: the profile tables of `drumjax analyse` (or digitised by hand), with
  default uncertainties;
- :mod:`.parameters`: Λ knots, u_m or u_s knots, k_D, k_p, fill and a repose-angle offset,
  bounded by smooth transforms, fixed or free, shared or per condition, with Gaussian priors;
- :mod:`.core`: weighted least squares through the forward model (the implicit steady solve
  for concentrations), by Levenberg-Marquardt (optimistix), L-BFGS or Adam (optax), multi-start,
  Gauss-Newton covariance and profile likelihoods;
- :mod:`.config`, :mod:`.report`: `drumjax fit` configs and outputs, and `predict --params`;
- :mod:`.kinetics`: first- and zeroth-order fits to a segregation index I(t).
"""

from .config import CONDITION_SCHEMA, FIT_SCHEMA, load_fit_problem, run_fit_config
from .core import (
    OPTIMIZERS,
    Condition,
    FitError,
    FitResult,
    Problem,
    condition_residuals,
    fit,
    fit_multistart,
    profile_likelihood,
    start_points,
)
from .kinetics import fit_kinetics
from .observations import ObservationError, Observations, observations_from_tables, read_profiles
from .parameters import GROUPS, Param, Parametrisation, build_parametrisation
from .report import (
    FIT_FILES,
    apply_params,
    band,
    predicted_table,
    read_params,
    write_fit_outputs,
)

__all__ = [
    "CONDITION_SCHEMA",
    "FIT_SCHEMA",
    "GROUPS",
    "OPTIMIZERS",
    "Condition",
    "FitError",
    "FitResult",
    "ObservationError",
    "Observations",
    "Param",
    "Parametrisation",
    "Problem",
    "FIT_FILES",
    "apply_params",
    "read_params",
    "band",
    "build_parametrisation",
    "condition_residuals",
    "fit",
    "fit_kinetics",
    "fit_multistart",
    "load_fit_problem",
    "observations_from_tables",
    "predicted_table",
    "profile_likelihood",
    "read_profiles",
    "run_fit_config",
    "start_points",
    "write_fit_outputs",
]
