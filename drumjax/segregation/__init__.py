"""Eq. 1, the advection-percolation-diffusion balance of the fines, by conservative finite
volumes on an interface-aligned mapped grid (see docs/segregation.md).

Modules: ``grid`` (the mapped grid and its clustering toward y = δ(x)), ``schemes`` (face
values), ``boundaries`` (surface conditions), ``options`` (the one set of solver options),
``residual``, ``steady`` (the root, with its implicit adjoint), ``transient`` and ``outputs``.
"""

from .boundaries import BOUNDARIES, AbstractBoundary, Dirichlet, ZeroFlux
from .grid import (
    BedGrid,
    InterfaceClustering,
    StreamlineClustering,
    Uniform,
    build_grid,
    clustering_parameter,
    layer_length,
)
from .options import DEFAULT_OPTIONS, SegregationOptions, as_options
from .outputs import (
    column_profiles,
    column_values,
    interface_concentration,
    interface_value,
    logistic_extrapolation,
    midchord_peak,
    segregation_index,
    steady_outputs,
)
from .residual import Closures, closure_fields, make_residual, residual
from .schemes import SCHEMES, AbstractScheme, Hybrid, Kappa, Limited, Upwind, fitted_flux
from .steady import (
    SegregationError,
    SegregationSolution,
    check_solution,
    linear_solvers,
    lower_steady,
    residual_history,
    solve_steady,
)
from .transient import TransientSolution, solve_transient

__all__ = [
    "AbstractBoundary",
    "AbstractScheme",
    "BOUNDARIES",
    "BedGrid",
    "DEFAULT_OPTIONS",
    "Dirichlet",
    "Hybrid",
    "InterfaceClustering",
    "StreamlineClustering",
    "Kappa",
    "Limited",
    "SCHEMES",
    "SegregationError",
    "SegregationOptions",
    "SegregationSolution",
    "TransientSolution",
    "Uniform",
    "Upwind",
    "ZeroFlux",
    "as_options",
    "build_grid",
    "check_solution",
    "clustering_parameter",
    "column_profiles",
    "column_values",
    "fitted_flux",
    "interface_concentration",
    "interface_value",
    "layer_length",
    "linear_solvers",
    "logistic_extrapolation",
    "make_residual",
    "Closures",
    "closure_fields",
    "midchord_peak",
    "residual",
    "residual_history",
    "segregation_index",
    "solve_steady",
    "lower_steady",
    "solve_transient",
    "steady_outputs",
]
