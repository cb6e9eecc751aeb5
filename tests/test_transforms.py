"""The fit parameters' transforms: inverses of each other, their derivatives, their ranges."""

import re

import jax
import numpy as np
import pytest

from drumjax.fitting.param import Param
from drumjax.fitting.transforms import TRANSFORMS, Logit, Transform, make_transform

#: (transform name, low, high, values inside the range)
CASES = [
    ("identity", -np.inf, np.inf, [-3.0, 0.0, 2.5]),
    ("log", 0.0, np.inf, [1e-4, 0.3, 7.0]),
    ("shifted_log", -1.0, np.inf, [-0.999, 0.0, 2.0]),
    ("logit", 0.34, 1.0, [0.341, 0.7, 0.999]),
]


@pytest.mark.parametrize(("name", "low", "high", "values"), CASES)
def test_each_transform_inverts_and_differentiates(name, low, high, values):
    t = TRANSFORMS[name]
    assert t.name == name and make_transform(name) is t
    theta = t.to_theta(np.asarray(values), low, high)
    np.testing.assert_allclose(t.from_theta(theta, low, high), values, rtol=1e-12)
    for v in values:
        assert t.violation(v, low, high) is None
    # d value / dθ against central differences (float64).
    f = jax.vmap(jax.grad(lambda z: t.from_theta(z, low, high)))
    h = 1e-6
    fd = (t.from_theta(theta + h, low, high) - t.from_theta(theta - h, low, high)) / (2 * h)
    np.testing.assert_allclose(f(theta), fd, rtol=1e-6)


@pytest.mark.parametrize(
    ("name", "low", "high", "bad", "why"),
    [
        ("log", 0.0, np.inf, 0.0, "must be positive"),
        ("shifted_log", -1.0, np.inf, -1.0, "must exceed -1"),
        ("logit", 0.0, 0.95, 0.95, r"must lie in \(0, 0.95\)"),
    ],
)
def test_values_outside_the_range_are_named(name, low, high, bad, why):
    p = Param("creep_slip", 0.5 if name != "shifted_log" else 0.0, name, "creep", None, low, high)
    assert p.check_value(bad).startswith(f"creep_slip = {bad}: ")
    assert re.search(why, p.check_value(bad))
    assert p.check_value(np.nan) == "creep_slip = nan: not finite"


def test_profile_grids_stay_inside_the_range():
    steps = np.linspace(-3.0, 3.0, 7)
    log = TRANSFORMS["log"].profile_grid(0.1, 0.08, steps, 0.0, np.inf)
    assert np.all(log > 0) and log[3] == pytest.approx(0.1)
    assert np.all(np.diff(np.log(log)) == pytest.approx(0.8))  # evenly spaced in ln v
    sl = TRANSFORMS["shifted_log"].profile_grid(-0.5, 0.4, steps, -1.0, np.inf)
    assert np.all(sl > -1.0) and sl[3] == pytest.approx(-0.5)
    lg = TRANSFORMS["logit"].profile_grid(0.9, 0.05, steps, 0.0, 0.95)
    assert np.all((lg > 0.0) & (lg < 0.95)) and lg[3] == pytest.approx(0.9)
    np.testing.assert_allclose(
        TRANSFORMS["identity"].profile_grid(1.0, 0.5, steps, 0, 0), 1 + 0.5 * steps
    )


def test_a_parameter_stores_its_transform_by_name_and_reads_it_back():
    p = Param("Lambda[0.5]", 0.8, "logit", "Lambda", None, 0.34, 1.0)
    assert isinstance(p.transform, Logit)
    d = p.to_dict()
    assert d["transform"] == "logit"
    assert Param.from_dict(d) == p
    assert p != Param("Lambda[0.5]", 0.8, "identity", "Lambda", None, 0.34, 1.0)
    with pytest.raises(
        ValueError, match="transform must be one of identity, log, shifted_log, logit; got 'exp'"
    ):
        Param("k", 1.0, "exp", "diffusion_prefactor")


def test_a_new_transform_is_one_class():
    class Square(Transform):
        name = "square"
        positive = True

        def to_theta(self, v, low, high):
            return np.sqrt(v)

        def from_theta(self, t, low, high):
            return t * t

    p = Param("k", 4.0, Square(), "diffusion_prefactor")
    assert float(p.from_theta(p.to_theta(4.0))) == pytest.approx(4.0)
    assert p.check_value(4.0) is None
