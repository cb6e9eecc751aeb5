import os
import shutil
import tempfile

# The tests check behaviour and accuracy, not speed, and compiling is most of their time: at
# XLA's backend optimisation level 0 the model's programs compile 30-40 % faster and run about
# twice as slowly, with the same results; without XLA's CPU fusion emitters they compile
# another 30 % faster (the main job's Jacobian 24 -> 16 s). Set before JAX starts its backend.
os.environ["XLA_FLAGS"] = " ".join(
    [
        os.environ.get("XLA_FLAGS", ""),
        "--xla_backend_optimization_level=0",
        "--xla_cpu_use_fusion_emitters=false",
    ]
).strip()

import jax  # noqa: E402
import pytest

import drumjax  # noqa: E402, F401  (turns on float64)
from drumjax.compile_cache import enable_compilation_cache  # noqa: E402

jax.config.update("jax_enable_x64", True)


_TEST_CACHE = "DRUMJAX_TEST_CACHE_DIR"


def pytest_configure(config):
    """One compilation cache for the whole test run, shared by the xdist workers and the
    CLI's subprocesses (they inherit the environment), and never the user's own: a structure
    compiled by one test loads from disk in the next."""
    where = os.environ.get(_TEST_CACHE)
    if not where:
        where = tempfile.mkdtemp(prefix="drumjax-test-cache-")
        os.environ[_TEST_CACHE] = where
        config._drumjax_cache_owner = where
    os.environ["DRUMJAX_CACHE_DIR"] = where
    # Tests count traces; a program another worker stored would spare some of them. The
    # store's own tests turn it on.
    os.environ.setdefault("DRUMJAX_STORED_PROGRAMS", "off")
    enable_compilation_cache(where)


def pytest_unconfigure(config):
    where = getattr(config, "_drumjax_cache_owner", None)
    if where:
        shutil.rmtree(where, ignore_errors=True)


SHARED = __import__("pathlib").Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture
def paper_geometry():
    return drumjax.DrumGeometry(0.12, 0.26)


@pytest.fixture
def paper_omega():
    return drumjax.rpm_to_omega(9.6)
