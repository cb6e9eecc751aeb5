"""The persistent compilation cache: where it lives, how it is turned off, and that a second
process loads a compiled function from it instead of compiling."""

import os
import subprocess
import sys

from helpers import paper_model

from drumjax.compile_cache import (
    callback_free_checks,
    default_cache_dir,
    enable_compilation_cache,
)


def test_the_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("DRUMJAX_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "drumjax" / "jax"
    monkeypatch.setenv("DRUMJAX_CACHE_DIR", str(tmp_path / "here"))
    assert default_cache_dir() == tmp_path / "here"
    for off in ("off", "OFF", "0", ""):
        monkeypatch.setenv("DRUMJAX_CACHE_DIR", off)
        assert default_cache_dir() is None
        assert enable_compilation_cache() is None


def test_an_unusable_folder_leaves_the_cache_off(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert enable_compilation_cache(blocker / "cache") is None


_CHILD = """
import jax, jax.numpy as jnp, jax.monitoring as mon
from drumjax.compile_cache import enable_compilation_cache
events = []
mon.register_event_listener(lambda name, **kw: events.append(name))
enable_compilation_cache(min_compile_s=0.0)
jax.jit(lambda x: jnp.sin(x) * jnp.cos(x + 1.0)).lower(jnp.ones(3)).compile()
n = lambda end: sum(e.endswith(end) for e in events)
print(n("cache_hits"), n("cache_misses"))
"""


def test_a_second_process_loads_instead_of_compiling(tmp_path):
    env = {**os.environ, "DRUMJAX_CACHE_DIR": str(tmp_path / "c")}

    def run():
        out = subprocess.run(
            [sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, check=True
        )
        return tuple(int(v) for v in out.stdout.split()[-2:])

    hits, misses = run()
    assert hits == 0 and misses >= 1
    assert any(p.name.startswith("jit_") for p in (tmp_path / "c").iterdir())
    hits, misses = run()
    assert hits >= 1 and misses == 0


def _implicit_solve_jacobian_hlo():
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import drumjax as dj

    m = paper_model()
    opts = dj.DEFAULT_OPTIONS.replace(nx=12, n_active=6, n_passive=4)

    def f(k):
        mm = eqx.tree_at(lambda q: q.diffusion.prefactor, m, k)
        return dj.solve_steady(mm, opts, throw=False).concentration.sum()

    return jax.jit(jax.jacfwd(f)).lower(jnp.asarray(1.0)).as_text()


def test_a_fit_graph_traced_callback_free_can_be_stored():
    """lineax checks its tangent solves in the implicit JVP with a host callback, which JAX
    never stores in the cache; traced under ``callback_free_checks`` the graph has none, and
    outside it the checks are back."""
    before = _implicit_solve_jacobian_hlo()
    with callback_free_checks():
        inside = _implicit_solve_jacobian_hlo()
    after = _implicit_solve_jacobian_hlo()
    assert "callback" not in inside
    assert "callback" in before and "callback" in after


def test_a_solve_compiled_in_the_background_is_not_compiled_again():
    """``lower_steady`` + ``compile_in_background``: once the thread is done, the first
    ``solve_steady`` of that structure runs without a backend compile, and gives the answer
    of a solve compiled in the usual way."""
    import jax
    import jax.monitoring as mon
    import numpy as np

    import drumjax as dj
    from drumjax.compile_cache import compile_in_background
    from drumjax.segregation import lower_steady

    m = paper_model()
    opts = dj.DEFAULT_OPTIONS.replace(nx=10, n_active=5, n_passive=3)
    compiles = []

    def listen(name, secs, **kw):
        if name == "/jax/core/compile/backend_compile_duration" and "_solve" in kw.get(
            "fun_name", ""
        ):
            compiles.append(kw["fun_name"])

    mon.register_event_duration_secs_listener(listen)
    try:
        compile_in_background([lower_steady(m, opts)]).join()
        before = len(compiles)
        assert before >= 1
        sol = dj.solve_steady(m, opts)
        assert len(compiles) == before
        other = dj.solve_steady(m, opts.replace(rtol=opts.rtol * 0.999))
        assert len(compiles) > before
    finally:
        mon.unregister_event_duration_listener(listen)
    np.testing.assert_allclose(sol.concentration, other.concentration, atol=1e-9)
    assert jax.numpy.all(sol.concentration >= 0)


def test_the_command_says_when_its_cache_folder_cannot_be_used(monkeypatch, tmp_path, capsys):
    from drumjax.cli import main

    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("DRUMJAX_CACHE_DIR", str(blocker / "cache"))
    assert main(["fit", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"the compilation cache folder {blocker / 'cache'} cannot be made" in err
    assert "Traceback" not in err
    monkeypatch.setenv("DRUMJAX_CACHE_DIR", "off")
    assert main(["fit", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "compilation cache" not in capsys.readouterr().err


def test_the_command_adds_its_compile_flags_once_and_keeps_the_users():
    from drumjax.compile_cache import COMPILE_FLAGS, use_compile_flags

    env = {}
    assert use_compile_flags(env) == " ".join(COMPILE_FLAGS)
    assert use_compile_flags(env) == " ".join(COMPILE_FLAGS)
    users = "--xla_llvm_disable_expensive_passes=false --xla_dump_to=/tmp/d"
    # A flag the user names keeps the user's value; the others are added.
    assert use_compile_flags({"XLA_FLAGS": users}).split() == [*users.split(), *COMPILE_FLAGS[1:]]
    every = " ".join(f.replace("true", "false") for f in COMPILE_FLAGS)
    assert use_compile_flags({"XLA_FLAGS": every}) == every
    other = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    assert use_compile_flags(other).split() == [
        "--xla_force_host_platform_device_count=4",
        *COMPILE_FLAGS,
    ]


class _Scale(__import__("equinox").Module):
    """A pytree with one array and one static field, as the fit's arguments are."""

    a: object
    power: int = __import__("equinox").field(static=True)


CALLS = {"n": 0}


def _scaled(m, x):
    CALLS["n"] += 1
    import jax.numpy as jnp

    return _Scale(m.a * 2.0, m.power), jnp.sum(m.a * x**m.power)


def _with_callback(m, x):
    import jax

    jax.debug.callback(lambda v: None, x)
    return _scaled(m, x)


def _broken_template(m, x):
    return _Scale(m.a, m.power + 1), x


def _store(monkeypatch, tmp_path):
    from drumjax import compile_cache

    monkeypatch.setattr(compile_cache, "stored_programs_dir", lambda: tmp_path)


def test_a_stored_program_is_loaded_instead_of_traced(monkeypatch, tmp_path):
    """The first call of a structure traces and stores; a fresh StoredProgram (as in a new
    process) loads it without tracing and returns the same values and structure; a change of
    a static field or of a shape is a new structure and is traced."""
    import jax.numpy as jnp
    import numpy as np

    from drumjax.compile_cache import StoredProgram

    _store(monkeypatch, tmp_path)
    m, x = _Scale(jnp.arange(3.0), 2), jnp.asarray([1.0, 2.0, 3.0])
    first = StoredProgram(_scaled, "scaled", outputs=(0, None))
    n0 = CALLS["n"]
    out = first(m, x)
    assert CALLS["n"] == n0 + 1 and first.counts["traced"] == 1
    again = StoredProgram(_scaled, "scaled", outputs=(0, None))
    back = again(m, x)
    assert CALLS["n"] == n0 + 1 and again.counts == {"traced": 0, "loaded": 1, "plain": 0}
    assert isinstance(back[0], _Scale) and back[0].power == 2
    np.testing.assert_array_equal(back[0].a, [0.0, 2.0, 4.0])
    assert float(back[1]) == float(out[1]) == 0.0 * 1 + 1.0 * 4 + 2.0 * 9
    again(_Scale(jnp.arange(3.0), 3), x)
    again(_Scale(jnp.arange(4.0), 2), jnp.ones(4))
    assert again.counts["traced"] == 2 and CALLS["n"] == n0 + 3
    assert len(list(tmp_path.glob("*.jaxexport"))) == 3


def test_what_cannot_be_stored_runs_as_a_plain_jit(monkeypatch, tmp_path):
    """Inside another trace, with a host callback, with an output that breaks its template,
    with a static closure that cannot be named, or with a damaged file: the right answer, by
    the ordinary jit (or by tracing again)."""
    import jax
    import jax.numpy as jnp

    from drumjax.compile_cache import StoredProgram

    _store(monkeypatch, tmp_path)
    m, x = _Scale(jnp.arange(3.0), 1), jnp.asarray([1.0, 1.0, 1.0])
    p = StoredProgram(_scaled, "scaled1", outputs=(0, None))
    assert float(jax.jit(lambda v: p(m, v)[1])(x)) == 3.0
    assert float(jax.grad(lambda v: p(m, v)[1])(x)[2]) == 2.0
    assert p.counts == {"traced": 0, "loaded": 0, "plain": 2}
    cb = StoredProgram(_with_callback, "callback", outputs=(0, None))
    assert float(cb(m, x)[1]) == 3.0 and float(cb(m, x)[1]) == 3.0
    assert cb.counts == {"traced": 0, "loaded": 0, "plain": 2}
    bad = StoredProgram(_broken_template, "broken", outputs=(0, None))
    assert bad(m, x)[0].power == 2 and bad.counts["plain"] == 1
    secret = object()
    closure = StoredProgram(lambda mm, v: (mm, v * (secret is not None)), "closure", (0, None))
    assert float(closure(m, x)[1][0]) == 1.0 and closure.counts["plain"] == 1
    assert not list(tmp_path.glob("*.jaxexport"))
    ok = StoredProgram(_scaled, "scaled1", outputs=(0, None))
    ok(m, x)
    (path,) = tmp_path.glob("*.jaxexport")
    path.write_bytes(b"not a program")
    fresh = StoredProgram(_scaled, "scaled1", outputs=(0, None))
    assert float(fresh(m, x)[1]) == 3.0 and fresh.counts["traced"] == 1


def test_the_structure_key_names_every_static_leaf_exactly(monkeypatch):
    """Two lambdas of one name, a decorator's closure and floats that print alike to eight
    digits all give keys of their own; an object known only by its address gives none."""
    import numpy as np

    from drumjax import compile_cache as cc

    def key(static):
        return cc._structure_key("k", static, ())

    f = lambda v: v + 1  # noqa: E731
    g = lambda v: v - 1  # noqa: E731
    assert key((f,)) != key((g,)) and key((f,)) == key((f,))

    def deco(inner):
        def wrapped(v):
            return inner(v)

        return wrapped

    assert key((deco(f),)) != key((deco(g),)) is not None
    assert key((np.float64(0.1234567891),)) != key((np.float64(0.1234567892),))
    assert key((np.arange(2000.0),)) != key((np.arange(2000.0) + 1e-9,))
    assert key((object(),)) is None
    before = key((f,))
    monkeypatch.setattr(cc, "_code_version", lambda: "another drumjax")
    assert key((f,)) != before


_STORED_CHILD = """
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from drumjax.compile_cache import StoredProgram, enable_compilation_cache
enable_compilation_cache(min_compile_s=0.0)
def f(x):
    return (jnp.cumsum(jnp.sin(x)), jnp.sum(x))
p = StoredProgram(f, "child", outputs=(None, None))
out = p(jnp.linspace(0.0, 1.0, 7))
print(p.counts["traced"], p.counts["loaded"], repr(float(out[0][-1])))
"""


def test_a_second_process_loads_the_stored_program(tmp_path):
    env = {**os.environ, "DRUMJAX_CACHE_DIR": str(tmp_path / "c")}
    env.pop("DRUMJAX_STORED_PROGRAMS", None)

    def run():
        out = subprocess.run(
            [sys.executable, "-c", _STORED_CHILD],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        return out.stdout.split()[-3:]

    traced, loaded, first = run()
    assert (traced, loaded) == ("1", "0")
    assert len(list((tmp_path / "c" / "drumjax-programs").glob("*.jaxexport"))) == 1
    traced, loaded, second = run()
    assert (traced, loaded) == ("0", "1") and second == first
    env["DRUMJAX_STORED_PROGRAMS"] = "off"
    assert run()[:2] == ["0", "0"]
