"""PEPT analysis: trajectories to the bed-frame quantities the paper measures.

Uses NumPy (and pandas for files); it is not part of the differentiable core.
"""

from .dispersion import dispersion_per_tracer, fit_dz, msd
from .fields import (
    binned_stats,
    concentration_from_occupancy,
    occupancy,
    path_occupancy,
)
from .frame import DrumFrame, estimate_frame, fit_rigid_rotation, plane_indices, wall_centre
from .pipeline import (
    AnalysisResult,
    analyse,
    config_from_dict,
    load_analysis_config,
    run_config,
    write_outputs,
)
from .structure import active_layer_entries, layer_depths, surface_velocity, velocity_profiles
from .trajectories import (
    Trajectories,
    TrajectoryError,
    local_polynomial_velocity,
    read_trajectories,
    segments,
    time_weights,
)

__all__ = [
    "AnalysisResult",
    "DrumFrame",
    "Trajectories",
    "TrajectoryError",
    "active_layer_entries",
    "analyse",
    "binned_stats",
    "concentration_from_occupancy",
    "config_from_dict",
    "dispersion_per_tracer",
    "estimate_frame",
    "fit_dz",
    "fit_rigid_rotation",
    "layer_depths",
    "load_analysis_config",
    "local_polynomial_velocity",
    "msd",
    "occupancy",
    "path_occupancy",
    "plane_indices",
    "read_trajectories",
    "run_config",
    "segments",
    "surface_velocity",
    "time_weights",
    "velocity_profiles",
    "wall_centre",
    "write_outputs",
]
