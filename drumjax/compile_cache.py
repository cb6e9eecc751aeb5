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
import functools
import hashlib
import os
import re
import sys
import threading
import types
from importlib import metadata
from pathlib import Path

import jax
import numpy as np

__all__ = [
    "cache_in_use",
    "callback_free_checks",
    "compile_in_background",
    "default_cache_dir",
    "enable_compilation_cache",
    "COMPILE_FLAGS",
    "StoredProgram",
    "stored_programs_dir",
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


#: Set to ``off`` to keep :class:`StoredProgram` from storing or loading traced programs (the
#: compilation cache still serves the compiled executables).
STORED_PROGRAMS_ENV = "DRUMJAX_STORED_PROGRAMS"
_STORE_FOLDER = "drumjax-programs"


def stored_programs_dir() -> Path | None:
    """Where :class:`StoredProgram` keeps its traced programs: a folder inside the compilation
    cache in use, or None where that cache is off or ``DRUMJAX_STORED_PROGRAMS`` is off."""
    if os.environ.get(STORED_PROGRAMS_ENV, "").strip().lower() in _OFF - {""}:
        return None
    where = cache_in_use()
    return None if where is None else Path(where) / _STORE_FOLDER


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")
_PACKAGES = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy")


@functools.lru_cache(maxsize=1)
def _code_version() -> str:
    """The versions of everything a trace depends on: the packages, and drumjax's own source."""
    h = hashlib.sha256()
    for name in _PACKAGES:
        try:
            h.update(f"{name}={metadata.version(name)};".encode())
        except metadata.PackageNotFoundError:  # pragma: no cover - jaxlib always comes with jax
            h.update(f"{name}=?;".encode())
    root = Path(__file__).resolve().parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _code_digest(code: types.CodeType) -> str:
    """A digest of a code object's bytecode, names and constants (nested code included)."""
    h = hashlib.sha256(code.co_code)
    h.update(repr(code.co_names).encode())
    for c in code.co_consts:
        h.update((_code_digest(c) if isinstance(c, types.CodeType) else repr(c)).encode())
    return h.hexdigest()[:16]


def _describe(leaf, depth: int = 0) -> str | None:
    """A text that names a static leaf exactly, or None where none can be trusted to (a
    closure, a lambda, an object whose repr shows only its address, a summarised array)."""
    if leaf is None or isinstance(leaf, (bool, int, float, complex, str, bytes)):
        return f"{type(leaf).__name__}:{leaf!r}"
    if isinstance(leaf, type):
        return f"type:{leaf.__module__}.{leaf.__qualname__}"
    if isinstance(leaf, types.FunctionType):
        if depth > 4:
            return None
        code = leaf.__code__
        inner = [_describe(c.cell_contents, depth + 1) for c in leaf.__closure__ or ()]
        inner += [_describe(d, depth + 1) for d in leaf.__defaults__ or ()]
        if any(p is None for p in inner):
            return None
        # The code object tells two lambdas (or local functions) of one name apart; the
        # closure's cells and the defaults, what a decorator or a factory bound into them.
        body = _code_digest(code)
        return f"function:{leaf.__module__}.{leaf.__qualname__}:{body}({','.join(inner)})"
    text = repr(leaf)
    if _ADDRESS.search(text) or "..." in text:
        return None
    return f"{type(leaf).__module__}.{type(leaf).__qualname__}:{text}"


def _structure_key(name: str, static, dynamic, checks: str | None = None) -> str | None:
    """A digest of everything a trace of ``name`` on these arguments depends on: the static
    part (the tree and each static leaf, printed in full), the dynamic leaves' shapes, dtypes
    and weak types, the package versions and drumjax's source, the backend and the modes that
    change a trace. None where a static part cannot be named exactly."""
    from equinox import _errors

    with np.printoptions(precision=17, floatmode="unique", threshold=sys.maxsize):
        tree = str(jax.tree.structure(static))
        parts = [_describe(leaf) for leaf in jax.tree.leaves(static)]
    if any(p is None for p in parts) or _ADDRESS.search(tree) or "..." in tree:
        return None
    avals = [
        (tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False)))
        for x in jax.tree.leaves(dynamic)
    ]
    h = hashlib.sha256()
    for piece in (
        name,
        _code_version(),
        jax.default_backend(),
        str(jax.config.jax_enable_x64),
        str(getattr(_errors, "EQX_ON_ERROR", "")) if checks is None else checks,
        tree,
        *parts,
        str(jax.tree.structure(dynamic)),
        repr(avals),
    ):
        h.update(piece.encode())
        h.update(b"\0")
    return h.hexdigest()


class _Mismatch(Exception):
    """An output's structure is not the one its template promised: the program cannot be
    stored, and the call goes the ordinary way."""


_MAGIC = b"drumjax-program-1\n"


class _Pending:
    """A stored program lowered for its arguments; ``compile()`` keeps it for the calls."""

    def __init__(self, memo, key, lowered, out_tree):
        self._memo, self._key, self._lowered, self._tree = memo, key, lowered, out_tree

    def compile(self):
        compiled = self._lowered.compile()
        self._memo.setdefault(self._key, (compiled, self._tree))
        return compiled


class _Compiled:
    """A stored program already compiled in this process."""

    def __init__(self, compiled):
        self._compiled = compiled

    def compile(self):
        return self._compiled


class StoredProgram:
    """``fun(*args, **kwargs)`` jitted as ``equinox.filter_jit`` would, and also stored, once
    traced, as a serialised ``jax.export`` program under :func:`stored_programs_dir`, keyed by
    everything the trace depends on (:func:`_structure_key`). A later process with the same
    structure then loads it instead of tracing it again (the main job's LM step: 9 s of
    tracing), and the compilation cache serves its executable as before.

    ``outputs`` says how the result is rebuilt from the flat arrays a stored program returns:
    None where it is arrays in tuples, lists and dicts (its structure is stored with it); else
    ``fun`` returns a tuple and ``outputs`` gives, per element, None for one array, an int
    ``i`` for a pytree shaped as the ``i``-th positional argument, or a pytree whose structure
    (static leaves included) it has. A structure that cannot be named exactly, an output that
    breaks its template, or a program that cannot be exported runs as a plain ``filter_jit``
    call, as without the store. With ``callback_free``, the program is traced under
    :func:`callback_free_checks` wherever it is called from."""

    def __init__(self, fun, name: str, outputs: tuple | None = None, callback_free: bool = False):
        import equinox as eqx

        self.fun, self.name = fun, name
        self.outputs = None if outputs is None else tuple(outputs)
        self.callback_free = callback_free
        self._jit = eqx.filter_jit(fun)
        self._memo: dict = {}
        self._unstorable: set = set()
        self.counts = {"traced": 0, "loaded": 0, "plain": 0}

    def _checks(self):
        """The checks this program is traced with, wherever it is called from."""
        return callback_free_checks() if self.callback_free else contextlib.nullcontext()

    def _templates(self, args):
        return [None if o is None else (args[o] if isinstance(o, int) else o) for o in self.outputs]

    def _find(self, args, kwargs):
        """(key, leaves, the stored program and its output structure) for these arguments,
        loaded or traced and stored; None where they go the plain way."""
        import equinox as eqx

        where = stored_programs_dir()
        dyn, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, tree = jax.tree.flatten(dyn)
        # Inside another trace the call is part of that program: nothing to store.
        if where is None or any(isinstance(x, jax.core.Tracer) for x in leaves):
            return None
        checks = "callback-free" if self.callback_free else None
        key = _structure_key(self.name, (self.fun, self.outputs, static), dyn, checks)
        if key is None or key in self._unstorable:
            return None
        if key in self._memo:
            return key, leaves, None
        path = where / f"{key}.jaxexport"
        got = self._load(path)
        if got is None:
            got = self._trace(path, static, tree, leaves, args)
        if got is None:
            self._unstorable.add(key)
            return None
        return key, leaves, got

    @staticmethod
    def _lower(exp, leaves):
        # Lowered from the shapes alone: called on the arrays themselves, jit would compile
        # again when their placement changes (the first step's inputs against the later
        # steps' own outputs), 30 s for the main job's step.
        specs = [
            jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=getattr(x, "weak_type", False))
            for x in leaves
        ]
        return jax.jit(exp.call).lower(*specs)

    def __call__(self, *args, **kwargs):
        found = self._find(args, kwargs)
        if found is None:
            return self._plain(args, kwargs)
        key, leaves, got = found
        if got is not None:
            exp, out_tree = got
            self._memo[key] = (self._lower(exp, leaves).compile(), out_tree)
        call, out_tree = self._memo[key]
        flat_out = call(*leaves)
        if out_tree is not None:
            return jax.tree.unflatten(out_tree, flat_out)
        return self._rebuild(flat_out, args)

    def lower(self, *args, **kwargs):
        """The program for these arguments, loaded or traced (and stored), lowered but not
        compiled: its ``.compile()`` (on another thread, say) keeps the executable for the
        later calls. Where the arguments go the plain way, ``filter_jit``'s own lowering."""
        found = self._find(args, kwargs)
        if found is None:
            with self._checks():
                return self._jit.lower(*args, **kwargs)
        key, leaves, got = found
        if got is None:
            return _Compiled(self._memo[key][0])
        return _Pending(self._memo, key, self._lower(got[0], leaves), got[1])

    def _plain(self, args, kwargs):
        self.counts["plain"] += 1
        with self._checks():
            return self._jit(*args, **kwargs)

    def _load(self, path: Path):
        from jax import export

        try:
            blob = path.read_bytes()
            if not blob.startswith(_MAGIC):
                return None
            at = len(_MAGIC)
            n = int.from_bytes(blob[at : at + 8], "little")
            tree_bytes, body = blob[at + 8 : at + 8 + n], blob[at + 8 + n :]
            out_tree = None
            if self.outputs is None:
                out_tree = jax.tree_util.PyTreeDef.deserialize_using_proto(
                    jax.tree_util.default_registry, tree_bytes
                )
            exp = export.deserialize(bytearray(body))
        except Exception:  # absent, unreadable or written by another jax: trace instead
            return None
        self.counts["loaded"] += 1
        return exp, out_tree

    def _trace(self, path: Path, static, tree, leaves, args):
        import equinox as eqx
        from jax import export

        templates = None if self.outputs is None else self._templates(args)
        out_tree = []

        def flat(*ls):
            a, kw = eqx.combine(jax.tree.unflatten(tree, ls), static)
            out = self.fun(*a, **kw)
            if templates is None:
                arrays, structure = jax.tree.flatten(out)
                if not all(eqx.is_array(x) for x in arrays):
                    raise _Mismatch
                try:
                    structure.serialize_using_proto()
                except ValueError:  # a node of its own type: no stored structure for it
                    raise _Mismatch from None
                out_tree.append(structure)
                return arrays
            if not isinstance(out, tuple) or len(out) != len(templates):
                raise _Mismatch
            flat_out = []
            for o, t in zip(out, templates, strict=True):
                if t is None:
                    if not eqx.is_array(o):
                        raise _Mismatch
                    flat_out.append([o])
                    continue
                od, os_ = eqx.partition(o, eqx.is_array)
                td, ts = eqx.partition(t, eqx.is_array)
                if jax.tree.structure(od) != jax.tree.structure(td) or _structure_key(
                    "", os_, ()
                ) != _structure_key("", ts, ()):
                    raise _Mismatch
                flat_out.append(jax.tree.leaves(od))
            return flat_out

        try:
            # The programs may hold LAPACK calls, whose layout jax does not promise across
            # versions; the key holds the versions, so a stored program never meets another.
            with self._checks():
                exp = export.export(
                    jax.jit(flat), disabled_checks=[export.DisabledSafetyCheck.custom_call("ALL")]
                )(*leaves)
            structure = out_tree[0] if out_tree else None
            tree_bytes = b"" if structure is None else structure.serialize_using_proto()
            blob = _MAGIC + len(tree_bytes).to_bytes(8, "little") + tree_bytes + exp.serialize()
        except _Mismatch:
            return None
        except Exception:  # not exportable (a host callback, say): the ordinary way
            return None
        self.counts["traced"] += 1
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(blob)
            os.replace(tmp, path)
        except OSError:  # a full or read-only disk: this process keeps its program in memory
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
        return exp, structure

    def _rebuild(self, flat_out, args):
        import equinox as eqx

        out = []
        for leaves, t in zip(flat_out, self._templates(args), strict=True):
            if t is None:
                out.append(leaves[0])
                continue
            td, ts = eqx.partition(t, eqx.is_array)
            out.append(eqx.combine(jax.tree.unflatten(jax.tree.structure(td), leaves), ts))
        return tuple(out)
