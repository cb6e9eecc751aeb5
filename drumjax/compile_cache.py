"""JAX's persistent compilation cache for drumjax runs.

A fit compiles its Levenberg–Marquardt step through the implicit solve once per problem
structure, which on 2 CPU cores takes 0.5–1.5 minutes; the compiled executable depends only on
that structure (shapes, options, jax version), not on the data or the start values, so a second
process with the same structure can load it from disk instead. The ``drumjax`` command turns
the cache on; a script or notebook calls :func:`enable_compilation_cache` itself.

Where: ``DRUMJAX_CACHE_DIR`` when set (``off`` disables it), else
``$XDG_CACHE_HOME/drumjax/jax`` (``~/.cache/drumjax/jax``). Only compilations longer than
``min_compile_s`` are stored. Deleting the folder is always safe.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path

import jax

__all__ = [
    "cache_in_use",
    "callback_free_checks",
    "compile_in_background",
    "default_cache_dir",
    "enable_compilation_cache",
    "COMPILE_FLAGS",
    "use_compile_flags",
]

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


#: XLA options the ``drumjax`` command adds to ``XLA_FLAGS`` (unless it names them already):
#: LLVM's expensive optimisation passes off (the main job's cold run 143 -> 133 s, with
#: bit-identical fitted values), and XLA's CPU fusion emitters off, which compile the model's
#: many small fusions more slowly than the classic elemental emitter: the main job's LM
#: Jacobian compiled in 27.6 s instead of 32.5 s (three runs each, 2 cores) and ran in 0.38 s
#: instead of 0.48 s, its fitted values equal to 1e-9 (docs/fitting.md).
COMPILE_FLAGS = (
    "--xla_llvm_disable_expensive_passes=true",
    "--xla_cpu_use_fusion_emitters=false",
)


def use_compile_flags(environ=None) -> str:
    """Add :data:`COMPILE_FLAGS` to ``XLA_FLAGS`` in ``environ`` (default ``os.environ``)
    where the user's flags do not set them; returns the new value. It acts only before JAX
    starts its backend (the first computation), and on processes started after it."""
    env = os.environ if environ is None else environ
    have = env.get("XLA_FLAGS", "")
    named = {f.split("=", 1)[0] for f in have.split()}
    extra = [f for f in COMPILE_FLAGS if f.split("=", 1)[0] not in named]
    env["XLA_FLAGS"] = " ".join([have, *extra]).strip()
    return env["XLA_FLAGS"]


def cache_in_use() -> str | None:
    """The compilation cache folder this process stores into and loads from, or None."""
    return jax.config.jax_compilation_cache_dir or None


@contextlib.contextmanager
def callback_free_checks():
    """While tracing inside this block, equinox's runtime checks return NaN instead of calling
    back into Python to raise. JAX never stores an executable that holds a host callback, and
    the only such checks in a fit are lineax's in the implicit JVP's tangent solves, whose
    factorisation the primal Newton solve has just used; a failure there gives a NaN step that
    Levenberg–Marquardt rejects, and the fit reports it as not converged.

    The checks are traced unjitted inside the block, so the NaN version never enters (and a
    raising version never leaks out of) equinox's own trace cache. A no-op where this equinox
    does not have the pieces it relies on."""
    try:
        from equinox import _errors
    except ImportError:  # pragma: no cover - a future equinox
        yield
        return
    names = ("EQX_ON_ERROR", "branched_error_if_impl", "branched_error_if_impl_jit")
    if not all(hasattr(_errors, n) for n in names):  # pragma: no cover
        yield
        return
    old = _errors.EQX_ON_ERROR, _errors.branched_error_if_impl_jit
    _errors.EQX_ON_ERROR = "nan"
    _errors.branched_error_if_impl_jit = _errors.branched_error_if_impl
    try:
        yield
    finally:
        _errors.EQX_ON_ERROR, _errors.branched_error_if_impl_jit = old


def compile_in_background(lowered) -> threading.Thread:
    """Compile already-lowered functions (``jax.stages.Lowered``) on a daemon thread and return
    it. XLA compiles without the GIL, so on a second core it works while the caller goes on;
    a later call of the same function with the same argument structure then finds the
    executable compiled. Lowering (tracing) stays with the caller, so no trace sees another
    thread's state (``callback_free_checks``). A compile that fails here is left to the later
    call, which compiles as it would have and raises there."""

    def work():
        for lo in lowered:
            with contextlib.suppress(Exception):
                lo.compile()

    t = threading.Thread(target=work, name="drumjax-precompile", daemon=True)
    t.start()
    return t
