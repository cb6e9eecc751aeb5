"""Calibration of the flow and segregation model to measured profiles.

- :mod:`.observations`: the profile tables of `drumjax analyse` (or digitised by hand), with
  default uncertainties;
- :mod:`.parameters`: Λ knots, u_m or u_s knots, k_D, k_p, fill and a repose-angle offset,
  bounded by smooth transforms (:mod:`.transforms`), fixed or free, shared or per condition,
  with Gaussian priors; :mod:`.surfaces`: the surface velocity's parametrisations;
- :mod:`.objective`: the weighted residuals as a pure function of (θ, args), the data traced;
- :mod:`.optimise`: Levenberg-Marquardt, L-BFGS or Adam through optimistix, multi-start, the
  discrepancy error model and profile likelihoods;
- :mod:`.uncertainty`: Gauss-Newton covariance, weak directions, ML discrepancies;
- :mod:`.kinds`: the observation kinds, one class each, and their registry;
- :mod:`.config`, :mod:`.report`: `drumjax fit` configs and outputs; :mod:`.diagnostics`:
  identified combinations, sampling and the discretisation check; :mod:`.params_file`:
  params.json read back onto a model; :mod:`.bands`: ±1σ bands by the delta method and
  predict's predictive bands; :mod:`.correlated`: the AR(1)-correlated discrepancy;
- :mod:`.validate`: leave-one-out cross-validation (`drumjax validate`);
- :mod:`.kinetics`: first- and zeroth-order fits to a segregation index I(t).
"""

from .bands import InputErrors, band, prediction_bands, predictive_sd
from .config import (
    CONDITION_SCHEMA,
    FIT_SCHEMA,
    fit_options,
    load_fit_problem,
    run_fit_config,
    subproblem,
)
from .error_models import Chi2, CorrelatedDiscrepancy, Discrepancy, ErrorModel
from .kinds import KINDS, ObservationKind, register_kind
from .kinetics import fit_kinetics
from .objective import Condition, FitArgs, Problem, condition_residuals, residuals
from .observations import (
    DepartureDepth,
    InterfaceDepth,
    ObservationError,
    Observations,
    observations_from_tables,
    read_profiles,
)
from .optimise import (
    ERROR_MODELS,
    OPTIMIZERS,
    FitError,
    FitResult,
    fit,
    fit_multistart,
    profile_likelihood,
    start_points,
)
from .optimisers import LBFGS, Adam, LevenbergMarquardt, Optimizer
from .parameters import (
    FRICTION_NAMES,
    FROUDE_NAMES,
    GROUPS,
    LAW_NAMES,
    LAW_SURFACES,
    RHEOLOGY_NAMES,
    Param,
    Parametrisation,
    build_parametrisation,
)
from .params_file import apply_params, read_params
from .report import FIT_FILES, predicted_table, write_fit_outputs
from .sampling import BinAverages, PointValues
from .settings import FitSettings
from .surfaces import FIT_SURFACES, FitSurface
from .transforms import TRANSFORMS, Transform
from .uncertainty import ml_discrepancy
from .validate import (
    VALIDATE_FILES,
    predict_left_out,
    run_validate,
    validation_metrics,
    write_validation,
)

__all__ = [
    "KINDS",
    "ObservationKind",
    "register_kind",
    "Optimizer",
    "LevenbergMarquardt",
    "LBFGS",
    "Adam",
    "ErrorModel",
    "Chi2",
    "Discrepancy",
    "FitSettings",
    "FitSurface",
    "FIT_SURFACES",
    "Transform",
    "TRANSFORMS",
    "DepartureDepth",
    "InterfaceDepth",
    "BinAverages",
    "PointValues",
    "LAW_NAMES",
    "LAW_SURFACES",
    "RHEOLOGY_NAMES",
    "FRICTION_NAMES",
    "FROUDE_NAMES",
    "VALIDATE_FILES",
    "fit_options",
    "predict_left_out",
    "prediction_bands",
    "predictive_sd",
    "InputErrors",
    "CorrelatedDiscrepancy",
    "run_validate",
    "subproblem",
    "validation_metrics",
    "write_validation",
    "CONDITION_SCHEMA",
    "ERROR_MODELS",
    "FitArgs",
    "ml_discrepancy",
    "residuals",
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
