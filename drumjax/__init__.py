"""drumjax: a differentiable JAX model of granular segregation in rolling drums.

The model is Ding, Forster, Seville & Parker (2002), Int. J. Multiphase Flow 28, 635-663.
Importing drumjax turns on float64 in JAX.
"""

import jax

jax.config.update("jax_enable_x64", True)

from . import closures, fitting, flow, geometry, profiles, segregation, transfer, turnover  # noqa: E402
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
from .compile_cache import enable_compilation_cache  # noqa: E402
from .config import ConfigError, load_config, load_model, model_from_config  # noqa: E402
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
from .segregation import (  # noqa: E402
    DEFAULT_OPTIONS,
    SegregationError,
    SegregationOptions,
    SegregationSolution,
    solve_steady,
)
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
)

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
    "__version__",
]
