"""JAX's persistent compilation cache for drumjax runs.

A fit compiles its Levenberg–Marquardt loop through the implicit solve once per problem
structure, which on 2 CPU cores takes 1.5–4 minutes; the compiled executable depends only on
that structure (shapes, options, jax version), not on the data or the start values, so a second
process with the same structure can load it from disk instead. The ``drumjax`` command turns
the cache on; a script or notebook calls :func:`enable_compilation_cache` itself.

Where: ``DRUMJAX_CACHE_DIR`` when set (``off`` disables it), else
``$XDG_CACHE_HOME/drumjax/jax`` (``~/.cache/drumjax/jax``). Only compilations longer than
``min_compile_s`` are stored. Deleting the folder is always safe.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

__all__ = ["default_cache_dir", "enable_compilation_cache"]

_OFF = {"off", "0", "no", "false", "none"}


def default_cache_dir() -> Path | None:
    """The cache folder drumjax uses, or None where ``DRUMJAX_CACHE_DIR`` turns it off."""
    env = os.environ.get("DRUMJAX_CACHE_DIR")
    if env is not None:
        env = env.strip()
        return None if env.lower() in _OFF or not env else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "drumjax" / "jax"


def enable_compilation_cache(path=None, min_compile_s: float = 1.0) -> Path | None:
    """Store and reuse compiled executables under ``path`` (default :func:`default_cache_dir`);
    returns the folder in use, or None where the cache is off or the folder cannot be made
    (then everything compiles as before)."""
    where = default_cache_dir() if path is None else Path(path).expanduser()
    if where is None:
        return None
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(where, os.W_OK):
        return None
    current = jax.config.jax_compilation_cache_dir
    if current and Path(current) == where:
        return where
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    return where
