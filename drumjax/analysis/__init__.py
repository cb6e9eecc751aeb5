"""The old name of :mod:`drumjax.pept`, kept importable for one release.

``import drumjax.analysis`` (or any of its submodules) warns and gives the modules of
:mod:`drumjax.pept` themselves, so that code written against the old name keeps working."""

import importlib
import sys
import warnings

from .. import pept as _pept
from ..pept import *  # noqa: F403
from ..pept import __all__  # noqa: F401

warnings.warn(
    "drumjax.analysis is now drumjax.pept; the old name will be removed in the next release",
    DeprecationWarning,
    stacklevel=2,
)

_SUBMODULES = (
    "batch",
    "blocks",
    "bootstrap",
    "checks",
    "dispersion",
    "fields",
    "frame",
    "files",
    "io",
    "locate",
    "outputs",
    "pipeline",
    "structure",
    "synthetic",
    "trajectories",
)
_RENAMED = {"io": "files"}
for _name in _SUBMODULES:
    _mod = importlib.import_module(f"{_pept.__name__}.{_RENAMED.get(_name, _name)}")
    sys.modules[f"{__name__}.{_name}"] = _mod
    globals()[_name] = _mod
