"""Figures (matplotlib). Lengths are drawn in mm, velocities labelled in m/s."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .geometry import bed_basis, bed_to_lab  # noqa: E402
from .model import DrumModel  # noqa: E402

__all__ = ["plot_bed", "plot_concentration_map"]


def plot_bed(model: DrumModel, sense: int = 1, ax=None, n_quiver: tuple[int, int] = (24, 14)):
    """Lab-frame view of the bed: drum wall, free surface, δ(x), α(x) and the velocity field."""
    geo, flow = model.geometry, model.flow
    R, L = float(geo.radius), float(geo.half_chord)
    xi = float(model.repose_angle)
    if ax is None:
        _, ax = plt.subplots(figsize=(6.4, 6.0), constrained_layout=True)
    t = np.linspace(0.0, 2.0 * np.pi, 400)
    ax.plot(1e3 * R * np.cos(t), 1e3 * R * np.sin(t), color="0.3", lw=1.2, label="drum wall")
    x = np.linspace(0.0, 2.0 * L, 301)
    for y, style, label in [
        (np.zeros_like(x), dict(color="k", lw=1.5), "free surface"),
        (np.asarray(flow.delta(x)), dict(color="C3", lw=1.5), r"interface $y=\delta(x)$"),
        (np.asarray(flow.alpha(x)), dict(color="C0", lw=1.2, ls="--"), r"reversal $y=\alpha(x)$"),
    ]:
        X, Z = bed_to_lab(x, y, geo, xi, sense=sense)
        ax.plot(1e3 * np.asarray(X), 1e3 * np.asarray(Z), label=label, **style)
    nx, ny = n_quiver
    xq = np.linspace(0.03, 0.97, nx) * 2.0 * L
    Hw = np.asarray(geo.bed_depth(xq))
    frac = np.linspace(0.03, 0.97, ny)
    XQ = np.repeat(xq[:, None], ny, axis=1)
    YQ = Hw[:, None] * frac[None, :]
    u, v = (np.asarray(a) for a in flow.velocity(XQ, YQ))
    e_x, e_y = (np.asarray(e) for e in bed_basis(xi, sense))
    U = u * e_x[0] + v * e_y[0]
    W = u * e_x[1] + v * e_y[1]
    X, Z = bed_to_lab(XQ, YQ, geo, xi, sense=sense)
    speed = np.hypot(U, W)
    q = ax.quiver(
        1e3 * np.asarray(X),
        1e3 * np.asarray(Z),
        U,
        W,
        speed,
        cmap="viridis",
        angles="xy",
        scale_units="xy",
        scale=float(speed.max()) / (0.06 * R * 1e3),
        width=0.003,
    )
    cb = ax.figure.colorbar(q, ax=ax, shrink=0.7)
    cb.set_label("speed (m/s)")
    ax.set_aspect("equal")
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Z (mm)")
    ax.set_xlim(-1.08e3 * R, 1.08e3 * R)
    ax.set_ylim(-1.08e3 * R, 0.6e3 * R)
    ax.legend(loc="upper left", fontsize=8, frameon=False)
    return ax


def plot_concentration_map(sol, model: DrumModel, s=(0.1, 0.3, 0.5, 0.7, 0.9), ax=None):
    """Bed-frame map of the steady fines concentration with δ(x), beside the profiles
    C(y/H_w) at chord positions ``s`` (the paper's Fig. 13). Returns the map's axes."""
    from .segregation import column_profiles

    g = sol.grid
    if ax is None:
        fig, (ax, ax2) = plt.subplots(
            1, 2, figsize=(10.0, 4.2), width_ratios=(2.2, 1.0), constrained_layout=True
        )
    else:
        fig, ax2 = ax.figure, None
    xv = np.asarray(g.xv)
    X = np.broadcast_to(xv[:, None], np.asarray(g.yv).shape)
    c = np.asarray(sol.concentration)
    m = ax.pcolormesh(
        1e3 * X, 1e3 * np.asarray(g.yv), c, cmap="viridis", vmin=0.0, vmax=max(c.max(), 1e-3)
    )
    ax.plot(
        1e3 * xv,
        1e3 * np.asarray(model.flow.delta(xv)),
        color="C1",
        lw=1.0,
        ls="--",
        label=r"interface $y=\delta(x)$",
    )
    ax.invert_yaxis()
    ax.set_xlabel("x along the free surface (mm)")
    ax.set_ylabel("depth y (mm)")
    ax.legend(loc="lower right", fontsize=8, frameon=False)
    cb = fig.colorbar(m, ax=ax, shrink=0.85)
    cb.set_label(r"fines concentration $C_f$")
    if ax2 is not None:
        eta = np.linspace(0.0, 1.0, 201)
        prof = np.asarray(column_profiles(sol, model, np.asarray(s), eta))
        for k, si in enumerate(s):
            ax2.plot(prof[k], eta, label=f"x/2L = {si:.1f}")
        ax2.axvline(float(model.material.fines_fraction), color="0.5", lw=0.8, ls=":")
        ax2.invert_yaxis()
        ax2.set_xlabel(r"$C_f$")
        ax2.set_ylabel(r"$y/H_w$")
        ax2.legend(fontsize=7, frameon=False)
    return ax
