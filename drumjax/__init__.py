"""drumjax: a differentiable JAX model of granular segregation in rolling drums.

The model is Ding, Forster, Seville & Parker (2002), Int. J. Multiphase Flow 28, 635-663.
Importing drumjax turns on float64 in JAX.
"""

import jax

jax.config.update("jax_enable_x64", True)

from . import closures, flow, geometry, profiles, rheology, transfer, turnover  # noqa: E402
from .closures import (  # noqa: E402
    E_MIN,
    DingDiffusion,
    FanDiffusion,
    Material,
    PackingConstants,
    SavageLunPercolation,
    SchlickPercolation,
    ding_diffusion_coefficient,
    savage_lun_vp0,
    solids_fraction,
)
from .flow import FlowError, FlowModel, PassiveCreep, check_flow, make_flow  # noqa: E402
from .geometry import (  # noqa: E402
    DrumGeometry,
    bed_to_lab,
    froude_number,
    lab_to_bed,
    rpm_to_omega,
)
from .model import DrumModel, forward_summary  # noqa: E402
from .profiles import Constant, Function, LogSpline, PaperSurfaceVelocity, Spline  # noqa: E402
from .rheology import LayerRheology, ReposeAngleLaw, mixture_diameter, rotation_number  # noqa: E402
from .transfer import SurfaceVelocityLaw  # noqa: E402
from .turnover import (  # noqa: E402
    influx_large,
    influx_small,
    peak_concentration_for_ratio,
    turnover_large,
    turnover_mono,
    turnover_ratio_eq22,
    turnover_ratio_eq22a,
    turnover_small,
    turnover_times,
)

# Names whose modules load the solver (optimistix, lineax), the config schema or the fit: they
# are imported on first use, so that importing the model's core loads none of them.
_LAZY = {
    "DEFAULT_OPTIONS": "segregation",
    "SegregationError": "segregation",
    "SegregationOptions": "segregation",
    "SegregationSolution": "segregation",
    "solve_steady": "segregation",
    "ConfigError": "config",
    "load_config": "config",
    "load_model": "config",
    "model_from_config": "config",
    "ModelConfig": "config",
    "enable_compilation_cache": "compile_cache",
}
_LAZY_MODULES = ("segregation", "fitting", "config", "compile_cache")


def __getattr__(name):
    import importlib

    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    elif name in _LAZY_MODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module 'drumjax' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | set(_LAZY_MODULES))


__version__ = "0.1.0"

__all__ = [
    "DEFAULT_OPTIONS",
    "E_MIN",
    "ConfigError",
    "Constant",
    "DingDiffusion",
    "DrumGeometry",
    "DrumModel",
    "FanDiffusion",
    "FlowError",
    "FlowModel",
    "Function",
    "LogSpline",
    "Material",
    "PackingConstants",
    "PaperSurfaceVelocity",
    "SavageLunPercolation",
    "SchlickPercolation",
    "Spline",
    "bed_to_lab",
    "check_flow",
    "SurfaceVelocityLaw",
    "transfer",
    "LayerRheology",
    "ReposeAngleLaw",
    "rotation_number",
    "mixture_diameter",
    "rheology",
    "closures",
    "ding_diffusion_coefficient",
    "enable_compilation_cache",
    "fitting",
    "flow",
    "forward_summary",
    "froude_number",
    "geometry",
    "influx_large",
    "influx_small",
    "lab_to_bed",
    "load_config",
    "load_model",
    "make_flow",
    "PassiveCreep",
    "model_from_config",
    "ModelConfig",
    "peak_concentration_for_ratio",
    "profiles",
    "rpm_to_omega",
    "savage_lun_vp0",
    "segregation",
    "SegregationError",
    "SegregationOptions",
    "SegregationSolution",
    "solve_steady",
    "solids_fraction",
    "turnover",
    "turnover_large",
    "turnover_mono",
    "turnover_ratio_eq22",
    "turnover_ratio_eq22a",
    "turnover_small",
    "turnover_times",
    "__version__",
]
