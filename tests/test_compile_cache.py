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
