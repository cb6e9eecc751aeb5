"""The PEPT side: lines of response to locations (``locate``), trajectories to the bed-frame
quantities the paper measures (``analyse``), and synthetic PEPT from the model (``synthetic``).

Uses NumPy (and pandas for files); it is not part of the differentiable core, and the core
imports nothing from it.
"""

from .bootstrap import Resampler, replicate_spread, resampling_units
from .dispersion import dispersion_per_tracer, fit_dz, msd
from .fields import (
    binned_stats,
    concentration_from_occupancy,
    occupancy,
    path_occupancy,
)
from .files import read_adac, read_lors, read_trajectories, write_pept_points
from .frame import DrumFrame, estimate_frame, fit_rigid_rotation, plane_indices, wall_centre
from .outputs import write_outputs
from .pipeline import (
    AnalysisResult,
    Bed,
    analyse,
    config_from_dict,
    load_analysis_config,
    prepare,
    run_config,
)
from .settings import AnalysisConfig
from .structure import active_layer_entries, layer_depths, surface_velocity, velocity_profiles
from .trajectories import (
    Trajectories,
    TrajectoryError,
    local_polynomial_velocity,
    segments,
    time_weights,
)

__all__ = [
    "AnalysisConfig",
    "AnalysisResult",
    "Bed",
    "Resampler",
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
    "read_adac",
    "read_lors",
    "read_trajectories",
    "prepare",
    "replicate_spread",
    "resampling_units",
    "run_config",
    "segments",
    "surface_velocity",
    "time_weights",
    "velocity_profiles",
    "wall_centre",
    "write_outputs",
    "write_pept_points",
]
