"""Writing results: JSON with non-finite values refused, file hashes and provenance records."""

from __future__ import annotations

import hashlib
import json
import math
import sys
from pathlib import Path

from .errors import ComputationError

__all__ = ["provenance", "sha256", "to_jsonable", "write_json"]


def sha256(path) -> str:
    """The SHA-256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def provenance(config_path=None, inputs=None, options=None) -> dict:
    """What a result was made from: drumjax version, command line, the config file and every
    input file (path and SHA-256), and the segregation solver options when there are any."""
    from . import __version__

    files = {}
    if config_path is not None:
        files["config"] = config_path
    files.update({k: v for k, v in (inputs or {}).items() if v is not None})
    out = {
        "drumjax_version": __version__,
        "command": ["drumjax", *sys.argv[1:]] if sys.argv and sys.argv[0] else None,
        "input_sha256": {
            k: {"path": str(Path(v).resolve()), "sha256": sha256(v)} for k, v in files.items()
        },
    }
    if options is not None:
        out["segregation_options"] = options.to_dict()
    return out


def to_jsonable(obj, where: str = ""):
    """Convert JAX/NumPy scalars and arrays to plain Python for JSON; a NaN or infinity raises
    :class:`ComputationError` naming its key."""
    if isinstance(obj, dict):
        return {k: to_jsonable(v, f"{where}.{k}" if where else str(k)) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if hasattr(obj, "tolist"):
        return to_jsonable(obj.tolist(), where)
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ComputationError(f"result {where or 'value'} = {obj!r} is not finite; not written")
    return obj


def write_json(path, obj):
    Path(path).write_text(json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n")
