import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drumjax.geometry import (
    DrumGeometry,
    bed_basis,
    bed_to_lab,
    central_angle_from_fill,
    froude_number,
    lab_to_bed,
    rpm_to_omega,
)


@pytest.mark.parametrize("fill", [0.001, 0.01, 0.05, 0.1, 0.18, 0.26, 0.35, 0.4, 0.45, 0.499])
def test_central_angle_solves_segment_area(fill):
    th = float(central_angle_from_fill(fill))
    assert abs((th - np.sin(th)) / (2 * np.pi) - fill) < 1e-14
    g = DrumGeometry(0.12, fill)
    L, h, R = float(g.half_chord), float(g.h), 0.12
    assert abs(L**2 + h**2 - R**2) < 1e-15
    assert abs(float(g.bed_area) - fill * np.pi * R**2) < 1e-14
    # R² arcsin(L/R) - Lh is the circular-segment area (Eq. 16 over ρ).
    assert abs(float(g.bed_area) - 0.5 * R**2 * (th - np.sin(th))) < 1e-15


def test_paper_case_numbers(paper_geometry):
    g = paper_geometry
    assert float(g.half_chord) == pytest.approx(0.1106561, abs=1e-7)
    assert float(g.h) == pytest.approx(0.0464245, abs=1e-7)
    assert float(g.loading(2000.0)) == pytest.approx(2000.0 * 0.26 * np.pi * 0.12**2, rel=1e-12)
    assert float(g.froude(rpm_to_omega(9.6))) == pytest.approx(
        (9.6 * 2 * np.pi / 60) ** 2 * 0.12 / 9.81, rel=1e-12
    )
    assert float(froude_number(1.0, 0.5, g=10.0)) == pytest.approx(0.05)


def test_bed_depth(paper_geometry):
    g = paper_geometry
    L, h, R = float(g.half_chord), float(g.h), 0.12
    assert float(g.bed_depth(L)) == pytest.approx(R - h, abs=1e-15)
    assert float(g.bed_depth(0.0)) == pytest.approx(0.0, abs=1e-12)
    assert float(g.bed_depth(2 * L)) == pytest.approx(0.0, abs=1e-12)
    x = jnp.linspace(0.0, 2 * L, 11)
    # The wall point below x lies at radius R.
    r = g.radius_at(x, g.bed_depth(x))
    np.testing.assert_allclose(np.asarray(r), R, atol=1e-14)


def test_from_h_roundtrip(paper_geometry):
    g2 = DrumGeometry.from_h(0.12, paper_geometry.h)
    assert float(g2.fill) == pytest.approx(0.26, abs=1e-13)


def test_grad_half_chord_matches_fd():
    f = lambda fill: DrumGeometry(0.12, fill).half_chord  # noqa: E731
    g = float(jax.grad(f)(0.26))
    eps = 1e-6
    fd = (float(f(0.26 + eps)) - float(f(0.26 - eps))) / (2 * eps)
    assert g == pytest.approx(fd, rel=1e-8)


def test_jit_and_vmap_over_fill():
    fills = jnp.array([0.1, 0.2, 0.3, 0.45])
    hs = jax.jit(jax.vmap(lambda f: DrumGeometry(0.1, f).h))(fills)
    ref = [float(DrumGeometry(0.1, f).h) for f in fills]
    np.testing.assert_allclose(np.asarray(hs), ref, rtol=1e-13)


@pytest.mark.parametrize("sense", [1, -1])
def test_frames(paper_geometry, sense):
    g, xi = paper_geometry, np.deg2rad(27.0)
    centre = (0.01, -0.02)
    L, h = float(g.half_chord), float(g.h)
    X, Z = bed_to_lab(L, -h, g, xi, centre, sense)
    assert (float(X), float(Z)) == pytest.approx(centre, abs=1e-15)
    # The chord ends lie on the wall, the upper end (x = 0) higher than the lower one.
    X0, Z0 = bed_to_lab(0.0, 0.0, g, xi, centre, sense)
    X1, Z1 = bed_to_lab(2 * L, 0.0, g, xi, centre, sense)
    for Xe, Ze in [(X0, Z0), (X1, Z1)]:
        assert float(np.hypot(Xe - centre[0], Ze - centre[1])) == pytest.approx(0.12, abs=1e-14)
    assert float(Z0) > float(Z1)
    assert float(np.arctan2(Z0 - Z1, abs(X0 - X1))) == pytest.approx(xi, abs=1e-13)
    # The upper end is on the side the wall carries material up: +X for ccw.
    assert np.sign(float(X0) - centre[0]) == sense
    x = jnp.array([0.01, 0.1, 0.2])
    y = jnp.array([0.0, 0.05, 0.01])
    Xs, Zs = bed_to_lab(x, y, g, xi, centre, sense)
    xb, yb = lab_to_bed(Xs, Zs, g, xi, centre, sense)
    np.testing.assert_allclose(np.asarray(xb), np.asarray(x), atol=1e-15)
    np.testing.assert_allclose(np.asarray(yb), np.asarray(y), atol=1e-15)


@pytest.mark.parametrize("sense", [1, -1])
def test_rigid_rotation_in_bed_frame(paper_geometry, sense):
    """A lab rotation with the given sense projects onto u = -ω(y+h), v = ω(x-L)."""
    g, xi, w = paper_geometry, np.deg2rad(27.0), 1.3
    x, y = jnp.array([0.03, 0.12, 0.19]), jnp.array([0.03, 0.06, 0.01])
    X, Z = bed_to_lab(x, y, g, xi, (0.0, 0.0), sense)
    VX, VZ = -sense * w * Z, sense * w * X
    e_x, e_y = bed_basis(xi, sense)
    u = VX * e_x[0] + VZ * e_x[1]
    v = VX * e_y[0] + VZ * e_y[1]
    np.testing.assert_allclose(np.asarray(u), np.asarray(-w * (y + g.h)), atol=1e-14)
    np.testing.assert_allclose(np.asarray(v), np.asarray(w * (x - g.half_chord)), atol=1e-14)
