"""The package face: importing the model's core loads no optimiser, table or plotting library,
and the lazily loaded names resolve to the same objects as their modules'."""

import subprocess
import sys

import pytest

HEAVY = ("optimistix", "lineax", "optax", "pandas", "matplotlib")


def _python(code: str) -> str:
    """What ``code`` prints, run in a fresh interpreter (imports start from nothing)."""
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout


@pytest.mark.parametrize("module", ["drumjax", "drumjax.flow", "drumjax.turnover"])
def test_importing_the_core_loads_no_optimiser_pandas_or_matplotlib(module):
    code = (
        f"import sys, {module}\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
        "print(','.join(m for m in sys.modules if m.startswith('drumjax.fitting')))"
    )
    out = _python(code).splitlines()
    assert out == ["", ""], out


def test_lazy_names_are_the_modules_own():
    import drumjax as dj
    from drumjax import segregation
    from drumjax.config import load_model

    assert dj.solve_steady is segregation.solve_steady
    assert dj.load_model is load_model
    assert dj.fitting.fit is __import__("drumjax.fitting", fromlist=["fit"]).fit
    assert {"solve_steady", "fitting", "load_model"} <= set(dir(dj))
    with pytest.raises(AttributeError, match="no attribute 'nonesuch'"):
        dj.nonesuch  # noqa: B018


def test_every_public_name_resolves():
    import drumjax as dj

    for name in dj.__all__:
        assert getattr(dj, name) is not None, name


def test_plots_leave_the_backend_to_the_user():
    """Importing drumjax.plots does not choose a backend (a notebook keeps its inline one)."""
    code = (
        "import matplotlib\n"
        "matplotlib.use('svg')\n"
        "import drumjax.plots\n"
        "print(matplotlib.get_backend())"
    )
    out = _python(code).strip()
    assert out == "svg"


def test_the_old_analysis_name_warns_and_gives_the_pept_modules():
    code = (
        "import warnings\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    import drumjax.analysis.pipeline as old\n"
        "    from drumjax.analysis import io\n"
        "import drumjax.pept.pipeline as new, drumjax.pept.files as files\n"
        "print(old is new, io is files, any('drumjax.pept' in str(x.message) for x in w))"
    )
    out = _python(code).split()
    assert out == ["True", "True", "True"]
