import jax
import pytest

import drumjax  # noqa: F401  (turns on float64)

jax.config.update("jax_enable_x64", True)

SHARED = __import__("pathlib").Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture
def paper_geometry():
    return drumjax.DrumGeometry(0.12, 0.26)


@pytest.fixture
def paper_omega():
    return drumjax.rpm_to_omega(9.6)
