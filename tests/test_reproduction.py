import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location(
        "reproduce_ding2002", ROOT / "scripts" / "reproduce_ding2002.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow  # CI runs `scripts/reproduce_ding2002.py --check` directly
def test_reproduction_doc_is_current():
    mod = _script()
    assert (ROOT / "docs" / "reproduction.md").read_text() == mod.build()


def test_reproduction_inversions(paper_geometry):
    mod = _script()
    import drumjax as dj

    lam = mod.lambda_for_delta_mid(paper_geometry, 0.0455)
    flow = dj.make_flow(paper_geometry, 1.0, lam)
    assert abs(float(flow.delta(paper_geometry.half_chord)) - 0.0455) < 1e-10
    om = float(dj.rpm_to_omega(9.6))
    d = mod.delta_for_mono_turnover(paper_geometry, om, 3.0)
    assert abs(mod.mono_with_delta(paper_geometry, om, d) - 3.0) < 1e-10
