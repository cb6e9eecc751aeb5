"""Figures (matplotlib). Lengths are drawn in mm, velocities labelled in m/s."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from .errors import InputError
from .flow import split_layer
from .geometry import bed_basis, bed_to_lab
from .model import DrumModel

__all__ = [
    "FigureOptions",
    "DISPLAY_NAMES",
    "display_name",
    "save_figure",
    "plot_bed",
    "plot_concentration_map",
    "plot_velocity_field",
    "plot_occupancy_maps",
    "plot_velocity_profiles",
    "plot_surface_velocity",
    "plot_axial_occupancy",
    "plot_msd",
    "plot_concentration_profiles",
    "plot_fit_curves",
    "plot_residuals",
    "plot_profile_likelihood",
    "plot_tornado",
    "plot_turnover_ratio_sweep",
    "plot_left_out",
]


FIGURE_FORMATS = ("png", "svg", "pdf")

#: Plain-language labels, with units, of the code names that reach figures.
DISPLAY_NAMES = {
    "u_m_m_s": "u_m, mid-chord surface velocity (m/s)",
    "u_law_ref_m_s": "u_ref, u_m at ωL²/2 = 1e-3 m²/s (m/s)",
    "u_law_exponent": "b, flux exponent of the u_m law (-)",
    "u_law_fill_exponent": "c, fill exponent of the u_m law (-)",
    "creep_slip": "ε, creep lag under δ as a fraction of ω(h+δ) (-)",
    "creep_depth_fraction": "λ, creep decay length / passive depth (-)",
    "creep_decay_diameters": "n, creep decay length / mean bead diameter (-)",
    "diffusion_prefactor": "k_D, diffusion prefactor (-)",
    "percolation_prefactor": "k_p, percolation prefactor (-)",
    "m_over_n": "M/N, packing constant (-)",
    "k_av": "k_AV, packing constant (-)",
    "k_lt": "k_LT, packing constant (-)",
    "e_bar": "Ē, mean void diameter ratio (-)",
    "rpm": "drum speed (rpm)",
    "fill": "fill fraction (-)",
    "size_ratio": "size ratio d_s/d_l (-)",
    "fines_fraction": "fines fraction C_f0 (-)",
    "restitution": "restitution coefficient e_p (-)",
    "friction": "friction coefficient μ_p (-)",
    "repose_offset_deg": "repose angle offset (°)",
    "delta_mid_m": "active-layer depth δ at mid-chord (m)",
    "peak_concentration": "peak fines concentration (-)",
    "peak_y_over_Hw": "depth of the peak, y/H_w (-)",
    "peak_y_over_Hw_mid": "depth of the mid-chord peak, y/H_w (-)",
    "turnover_small_s": "fines turnover time (t_br)_S (s)",
    "turnover_large_s": "coarse turnover time (t_br)_L (s)",
    "turnover_ratio": "turnover ratio (t_br)_S/(t_br)_L (-)",
    "segregation_index": "segregation index (-)",
}


def display_name(code: str) -> str:
    """The label of a code name on a figure: ``Lambda[0.5]`` is "Λ at x/2L = 0.5"; a
    per-condition name ``name@cond`` keeps its condition in brackets."""
    import re

    from .fitting.parameters import split_name

    base, cond = split_name(code)
    tail = f" [{cond}]" if cond else ""
    m = re.fullmatch(r"Lambda\[([0-9.]+)\]", base)
    if m:
        return f"Λ at x/2L = {m.group(1)}{tail}"
    m = re.fullmatch(r"u_s_m_s\[([0-9.]+)\]", base)
    if m:
        return f"u_s at x/2L = {m.group(1)} (m/s){tail}"
    return DISPLAY_NAMES.get(base, base) + tail


@dataclass(frozen=True)
class FigureOptions:
    """How figures are saved: file formats (png, svg, pdf) and the raster resolution (dpi)."""

    formats: tuple = ("png",)
    dpi: int = 150

    def __post_init__(self):
        bad = [f for f in self.formats if f not in FIGURE_FORMATS]
        if bad or not self.formats:
            first = bad[0] if bad else ""
            choices = ", ".join(FIGURE_FORMATS)
            raise InputError(f"--figure-format {first!r}: must be one of {choices}")
        if not 50 <= self.dpi <= 1200:
            raise InputError(f"--dpi {self.dpi!r}: must lie in [50, 1200]")

    def names(self, stem: str) -> list[str]:
        """The file names a figure ``stem`` is saved under."""
        return [f"{stem}.{f}" for f in self.formats]


def save_figure(fig, folder, stem: str, options: FigureOptions | None = None) -> list[str]:
    """Save ``fig`` as ``folder/stem.<format>`` for each of ``options.formats``, close it, and
    return the file names."""
    options = options or FigureOptions()
    names = options.names(stem)
    for name in names:
        fig.savefig(Path(folder) / name, dpi=options.dpi, bbox_inches="tight")
    plt.close(fig)
    return names


def _drum_wall(ax, radius, **style):
    """The drum wall, a circle of ``radius`` (m) about the origin, drawn in mm."""
    t = np.linspace(0.0, 2.0 * np.pi, 400)
    ax.plot(1e3 * radius * np.cos(t), 1e3 * radius * np.sin(t), color="0.3", **style)


def _speed_quiver(ax, X, Z, U, W, arrow_mm, *, shrink):
    """Velocity arrows at (X, Z) (m) coloured by speed, the fastest ``arrow_mm`` long, with a
    speed colour bar; returns the quiver."""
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
        scale=float(speed.max()) / arrow_mm,
        width=0.003,
    )
    ax.figure.colorbar(q, ax=ax, shrink=shrink).set_label("speed (m/s)")
    return q


@eqx.filter_jit
def _bed_fields(model, x, xq, frac):
    """δ(x), α(x), and on the quiver points (xq, frac · H_w(xq)) their depth and (u, v), in one
    compiled call (op by op, the flow's evaluations take longer than compiling them)."""
    flow = model.flow
    YQ = model.geometry.bed_depth(xq)[:, None] * frac[None, :]
    # One reading of the layer, with its x-derivative for v, at x and the quiver columns: each
    # reading is a copy of the rheology's roots in the compiled program.
    both = jnp.concatenate([x, xq])
    prof, slope = jax.jvp(flow.layer, (both,), (jnp.ones_like(both),))
    (at_x, _), at_q = split_layer((prof, slope), [x.shape[0], xq.shape[0]])
    u, v = flow.column_velocity(xq, YQ, layer=at_q)
    return at_x[0], flow.alpha(x, layer=at_x), YQ, u, v


@eqx.filter_jit
def _map_profiles(sol, model, s, eta):
    """:func:`~drumjax.segregation.column_profiles` compiled (op by op it takes seconds)."""
    from .segregation import column_profiles

    return column_profiles(sol, model, s, eta)


def plot_bed(model: DrumModel, sense: int = 1, ax=None, n_quiver: tuple[int, int] = (24, 14)):
    """Lab-frame view of the bed: drum wall, free surface, δ(x), α(x) and the velocity field."""
    geo = model.geometry
    R, L = float(geo.radius), float(geo.half_chord)
    xi = float(model.repose_angle)
    if ax is None:
        _, ax = plt.subplots(figsize=(6.4, 6.0), constrained_layout=True)
    _drum_wall(ax, R, lw=1.2, label="drum wall")
    x = np.linspace(0.0, 2.0 * L, 301)
    nx, ny = n_quiver
    xq = np.linspace(0.03, 0.97, nx) * 2.0 * L
    frac = np.linspace(0.03, 0.97, ny)
    d, a, YQ, u, v = (np.asarray(q) for q in _bed_fields(model, x, xq, frac))
    for y, style, label in [
        (np.zeros_like(x), dict(color="k", lw=1.5), "free surface"),
        (d, dict(color="C3", lw=1.5), r"interface $y=\delta(x)$"),
        (a, dict(color="C0", lw=1.2, ls="--"), r"reversal $y=\alpha(x)$"),
    ]:
        X, Z = bed_to_lab(x, y, geo, xi, sense=sense)
        ax.plot(1e3 * np.asarray(X), 1e3 * np.asarray(Z), label=label, **style)
    XQ = np.repeat(xq[:, None], ny, axis=1)
    e_x, e_y = (np.asarray(e) for e in bed_basis(xi, sense))
    U = u * e_x[0] + v * e_y[0]
    W = u * e_x[1] + v * e_y[1]
    X, Z = bed_to_lab(XQ, YQ, geo, xi, sense=sense)
    _speed_quiver(ax, X, Z, U, W, 0.06 * R * 1e3, shrink=0.7)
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
        # The interface is a grid line: δ at the vertices, without reading the layer again.
        1e3 * np.asarray(g.yv[:, g.n_active]),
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
        prof = np.asarray(_map_profiles(sol, model, jnp.asarray(s, float), jnp.asarray(eta)))
        for k, si in enumerate(s):
            ax2.plot(prof[k], eta, label=f"x/2L = {si:.1f}")
        ax2.axvline(
            float(model.material.fines_fraction),
            color="0.5",
            lw=0.8,
            ls=":",
            label=r"mean $C_{f0}$",
        )
        ax2.invert_yaxis()
        ax2.set_xlabel(r"$C_f$")
        ax2.set_ylabel(r"$y/H_w$")
        ax2.legend(fontsize=7, frameon=False)
    return ax


# ---------------------------------------------------------------------------------------------
# Figures of `drumjax analyse` (measured fields). Inputs are plain arrays, lengths in m.


def plot_velocity_field(table, radius, ax=None, min_visits=5):
    """Lab-frame mean velocity vectors per cell (the paper's Fig. 5), coloured by speed."""
    if ax is None:
        _, ax = plt.subplots(figsize=(6.0, 5.4), constrained_layout=True)
    X, Z = np.asarray(table["X_m"]), np.asarray(table["Z_m"])
    vX, vZ = np.asarray(table["vX_m_s"]), np.asarray(table["vZ_m_s"])
    ok = np.isfinite(vX) & (np.asarray(table["visits"]) >= min_visits)
    _drum_wall(ax, radius, lw=1.0)
    _speed_quiver(ax, X[ok], Z[ok], vX[ok], vZ[ok], 0.1 * radius * 1e3, shrink=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Z (mm)")
    ax.set_title("mean velocity per cell")
    return ax


def plot_occupancy_maps(edges, occupancy: dict, radius):
    """Occupancy (fraction of tracking time per cell) of each species (Fig. 11). Returns fig."""
    names = list(occupancy)
    fig, axes = plt.subplots(
        1, len(names), figsize=(5.0 * len(names), 4.6), constrained_layout=True, squeeze=False
    )
    for ax, name in zip(axes[0], names, strict=False):
        occ = np.ma.masked_equal(occupancy[name], 0.0)
        m = ax.pcolormesh(1e3 * edges, 1e3 * edges, occ.T, cmap="magma_r")
        _drum_wall(ax, radius, lw=1.0)
        ax.set_aspect("equal")
        ax.set_xlabel("X (mm)")
        ax.set_ylabel("Z (mm)")
        ax.set_title(f"occupancy, {name} tracers")
        cb = fig.colorbar(m, ax=ax, shrink=0.8, pad=0.02, fraction=0.05)
        cb.set_label("fraction of time per cell")
        cb.formatter.set_powerlimits((-2, 3))
    return fig


def plot_velocity_profiles(rows, positions, model_profiles=None, data_style="-"):
    """u(y) at chosen x/2L, per species, with standard errors (Fig. 6, 7, 10); the all-tracer
    profile is a line (``data_style="-"``) or markers with error bars. Returns fig."""
    fig, axes = plt.subplots(
        1,
        len(positions),
        figsize=(2.6 * len(positions), 4.2),
        sharey=True,
        constrained_layout=True,
        squeeze=False,
    )
    sp = np.asarray(rows["species"])
    s = np.asarray(rows["x_over_2L"])
    for ax, sk in zip(axes[0], positions, strict=False):
        for name, style in (("small", "o"), ("large", "s"), ("all", data_style)):
            m = (sp == name) & np.isclose(s, sk)
            if not m.any():
                continue
            y = 1e3 * np.asarray(rows["y_m"])[m]
            u = np.asarray(rows["u_m_s"])[m]
            e = np.asarray(rows["u_err_m_s"])[m]
            if style == "-":
                ax.plot(u, y, color="k", lw=1.0, label="all tracers")
            elif name == "all":
                ax.errorbar(u, y, xerr=e, fmt=style, ms=3, color="k", label="measured")
            else:
                ax.errorbar(u, y, xerr=e, fmt=style, ms=3, label=name, alpha=0.8)
        if model_profiles is not None and sk in model_profiles:
            yy, uu = model_profiles[sk]
            ax.plot(uu, 1e3 * np.asarray(yy), color="C3", lw=1.2, label="model")
        ax.axvline(0.0, color="0.6", lw=0.6)
        ax.set_title(f"x/2L = {sk:g}")
        ax.set_xlabel("u (m/s)")
    axes[0][0].invert_yaxis()
    axes[0][0].set_ylabel("depth y (mm)")
    axes[0][0].legend(fontsize=7, frameon=False)
    return fig


def plot_surface_velocity(table, ax=None):
    """u_s/u_m against x/L (Fig. 9) and the surface y-velocity (Fig. 8). Returns the axes."""
    if ax is None:
        _, ax = plt.subplots(figsize=(5.4, 3.8), constrained_layout=True)
    xl = np.asarray(table["x_over_L"])
    ax.errorbar(
        xl,
        table["us_over_um"],
        yerr=np.asarray(table["us_err_m_s"]) / np.nanmax(np.asarray(table["us_m_s"])),
        fmt="o",
        ms=4,
        label=r"$u_s/u_m$",
    )
    ax.set_xlabel("x/L")
    ax.set_ylabel(r"$u_s/u_m$")
    ax2 = ax.twinx()
    ax2.plot(xl, table["vs_m_s"], "s--", ms=3, color="C1", label="surface v (m/s)")
    ax2.set_ylabel("surface v (m/s)", color="C1")
    ax.set_title("surface velocity")
    return ax


def plot_axial_occupancy(edges, occupancy: dict, ax=None):
    """Fraction of tracking time per axial slice, per species (Fig. 12)."""
    if ax is None:
        _, ax = plt.subplots(figsize=(5.4, 3.6), constrained_layout=True)
    centres = 0.5 * (edges[1:] + edges[:-1])
    for name, occ in occupancy.items():
        ax.step(1e3 * centres, occ, where="mid", label=name)
    ax.set_xlabel("axial position (mm)")
    ax.set_ylabel("fraction of time per slice")
    ax.legend(frameon=False)
    ax.set_title("axial occupancy")
    return ax


def plot_bed_visits(v: dict, ax=None):
    """Visits per bed-frame cell (x/2L × y/H_w), the cells with fewer than ``min_visits``
    hatched: where the record is too short to use. Returns ax."""
    if ax is None:
        _, ax = plt.subplots(figsize=(6.4, 3.6), constrained_layout=True)
    counts = np.asarray(v["visits"], float)
    m = ax.pcolormesh(v["s_edges"], v["eta_edges"], np.ma.masked_equal(counts, 0).T, cmap="viridis")
    low = counts < v["min_visits"]
    s, e = v["s_edges"], v["eta_edges"]
    for i, j in zip(*np.nonzero(low), strict=True):
        ax.add_patch(
            plt.Rectangle(
                (s[i], e[j]),
                s[i + 1] - s[i],
                e[j + 1] - e[j],
                fill=False,
                hatch="xx",
                ec="0.4",
                lw=0,
            )
        )
    ax.invert_yaxis()
    ax.set_xlabel("x / 2L")
    ax.set_ylabel("y / H_w (depth)")
    ax.set_title(f"visits per cell (hatched: fewer than {v['min_visits']}, not used)")
    ax.figure.colorbar(m, ax=ax, label="visits")
    return ax


_SPECIES_COLOURS = {"small": "C0", "large": "C1", "all": "C2"}


def plot_msd(msd: dict, species_of: dict, species_curves: dict, ax=None):
    """Mean-squared axial displacement against lag: each tracer (faint), and each species' mean
    over its tracers with the standard error and its fitted 2 D_z τ + b (Eq. 12), as
    ``species_curves[name] = {lag_s, msd_m2, msd_se_m2, Dz_m2_s, intercept_m2, tracers}``."""
    if ax is None:
        _, ax = plt.subplots(figsize=(5.6, 4.2), constrained_layout=True)
    for tid, d in msd.items():
        c = _SPECIES_COLOURS.get(species_of[tid], "C2")
        ax.plot(d["lags_s"], 1e6 * np.asarray(d["msd_m2"]), color=c, lw=0.5, alpha=0.25)
    for name, c in _SPECIES_COLOURS.items():
        cur = species_curves.get(name)
        if cur is None or not np.isfinite(cur["msd_m2"]).any():
            continue
        lag, mean = cur["lag_s"], cur["msd_m2"]
        ax.errorbar(
            lag,
            1e6 * mean,
            yerr=1e6 * np.nan_to_num(cur["msd_se_m2"]),
            fmt="o",
            ms=3,
            color=c,
            capsize=2,
            label=f"{name} tracers: mean ± s.e. ({cur['tracers']})",
        )
        dz, b = cur["Dz_m2_s"], cur["intercept_m2"]
        if np.isfinite(dz):
            ax.plot(
                lag,
                1e6 * (2 * dz * lag + b),
                color=c,
                lw=1.2,
                label=rf"fit $2D_z\tau + b$: $D_z$ = {dz:.2g} m²/s",
            )
    ax.set_xlabel(r"lag $\tau$ (s)")
    ax.set_ylabel(r"$\langle\Delta z^2\rangle$ (mm$^2$)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(frameon=False, fontsize=7)
    else:
        ax.text(
            0.5,
            0.5,
            "no species mean: the record has too few lags for D_z",
            transform=ax.transAxes,
            ha="center",
            fontsize=8,
        )
    ax.set_title("axial mean-squared displacement (Eq. 12)", fontsize=9)
    return ax


def plot_concentration_profiles(table, positions, model=None):
    """Fines concentration C against y/H_w at chosen x/2L, measured (with errors) and, given
    ``model = (eta, C[len(positions), len(eta)])``, the model (Fig. 13-15). Returns fig."""
    fig, axes = plt.subplots(
        1,
        len(positions),
        figsize=(2.4 * len(positions), 4.0),
        sharey=True,
        sharex=True,
        constrained_layout=True,
        squeeze=False,
    )
    s = np.round(np.asarray(table["x_over_2L"], float), 6)
    for k, (ax, sk) in enumerate(zip(axes[0], positions, strict=False)):
        m = np.isclose(s, sk)
        ax.errorbar(
            np.asarray(table["concentration"])[m],
            np.asarray(table["y_over_Hw"])[m],
            xerr=np.asarray(table["concentration_err"])[m],
            fmt="o",
            ms=3,
            color="k",
            label="measured",
        )
        if model is not None:
            eta, c = model
            ax.plot(c[k], eta, color="C3", lw=1.2, label="model")
        ax.set_title(f"x/2L = {sk:g}")
        ax.set_xlabel("fines fraction C (-)")
        ax.set_xlim(0.0, 1.0)
    axes[0][0].set_ylim(1.0, 0.0)
    axes[0][0].set_ylabel("depth y/H_w (-)")
    axes[0][0].legend(fontsize=7, frameon=False)
    return fig


def plot_fit_curves(s, curves: dict):
    """Fitted Λ(x) and u_s(x) against x/2L with ±1σ bands, per condition; ``curves`` maps a
    condition to {"Lambda": (v, se), "u_s": (v, se), "u_s_data": (s, u, σ)}. Returns fig."""
    has_us = any("u_s" in c for c in curves.values())
    fig, axes = plt.subplots(
        1,
        2 if has_us else 1,
        figsize=(9.0 if has_us else 4.8, 3.8),
        constrained_layout=True,
        squeeze=False,
    )
    for k, (name, c) in enumerate(curves.items()):
        col = f"C{k}"
        v, se = c["Lambda"]
        ax = axes[0][0]
        ax.plot(s, v, color=col, label=name)
        ax.fill_between(s, v - se, v + se, color=col, alpha=0.25, lw=0)
        if has_us and "u_s" in c:
            v, se = c["u_s"]
            ax = axes[0][1]
            ax.plot(s, v, color=col, label=f"{name}: fit ±1σ")
            ax.fill_between(s, v - se, v + se, color=col, alpha=0.25, lw=0)
            ds, du, de = c.get("u_s_data", ((), (), ()))
            if len(ds):
                ax.errorbar(
                    ds, du, yerr=de, fmt="o", ms=3, color=col, alpha=0.7, label=f"{name}: measured"
                )
    axes[0][0].set_xlabel("x/2L (-)")
    axes[0][0].set_ylabel("Λ = α/δ (-)")
    axes[0][0].set_title("flow-reversal depth ratio")
    axes[0][0].legend(fontsize=7, frameon=False)
    if has_us:
        axes[0][1].set_xlabel("x/2L (-)")
        axes[0][1].set_ylabel("surface velocity u_s (m/s)")
        axes[0][1].set_title("surface velocity")
        axes[0][1].legend(fontsize=7, frameon=False)
    return fig


def plot_residuals(table):
    """Weighted residuals (model - data)/σ per observation, by condition and kind, with their
    histogram against the unit normal. Returns fig."""
    fig, (a1, a2) = plt.subplots(
        1, 2, figsize=(9.5, 3.6), constrained_layout=True, gridspec_kw={"width_ratios": [3, 1]}
    )
    r = np.asarray(table["weighted_residual"], float)
    groups = list(dict.fromkeys(zip(table["condition"], table["observation"], strict=True)))
    for k, (c, o) in enumerate(groups):
        m = (np.asarray(table["condition"]) == c) & (np.asarray(table["observation"]) == o)
        a1.plot(np.flatnonzero(m), r[m], "o", ms=2.5, color=f"C{k % 10}", label=f"{c}: {o}")
    a1.axhline(0.0, color="0.5", lw=0.6)
    for v in (-2, 2):
        a1.axhline(v, color="0.7", lw=0.6, ls="--")
    a1.set_xlabel("observation index")
    a1.set_ylabel("(model − data)/σ (-)")
    a1.legend(fontsize=7, frameon=False, ncol=2)
    lim = max(4.0, float(np.nanmax(np.abs(r))) if r.size else 4.0)
    bins = np.linspace(-lim, lim, 41)
    a2.hist(r, bins=bins, density=True, color="0.6", orientation="horizontal")
    z = np.linspace(-lim, lim, 200)
    a2.plot(np.exp(-0.5 * z**2) / np.sqrt(2 * np.pi), z, color="C3", label="N(0, 1)")
    a2.set_xlabel("density (-)")
    a2.legend(fontsize=7, frameon=False)
    return fig


def plot_profile_likelihood(profile: dict, ax=None):
    """Δχ²/χ²_red against one parameter (the profile likelihood), with the 1σ level."""
    if ax is None:
        _, ax = plt.subplots(figsize=(4.8, 3.6), constrained_layout=True)
    ax.plot(profile["values"], profile["scaled_delta_chi2"], "o-", ms=3)
    ax.axhline(1.0, color="C3", lw=0.8, ls="--", label="1σ (Δχ²/χ²_red = 1)")
    ax.set_xlabel(display_name(profile["parameter"]))
    ax.set_ylabel("Δχ² / χ²_red (-)")
    ax.legend(fontsize=7, frameon=False)
    return ax.figure


def plot_tornado(inputs, elasticity, outputs, show=None, ncols=4):
    """Tornado chart: elasticities d ln y / d ln θ of every output (or those in ``show``), one
    panel each, inputs sorted by size, labelled in words with units."""
    show = list(outputs) if show is None else [o for o in show if o in outputs]
    nrows = -(-len(show) // ncols)
    ncols = min(ncols, len(show))
    fig, axes = plt.subplots(
        nrows,
        ncols,
        figsize=(3.6 * ncols, nrows * (0.26 * len(inputs) + 1.5)),
        constrained_layout=True,
        squeeze=False,
    )
    for ax in axes.flat[len(show) :]:
        ax.set_visible(False)
    for ax, o in zip(axes.flat, show, strict=False):
        e = np.asarray(elasticity)[list(outputs).index(o)]
        order = np.argsort(np.abs(np.nan_to_num(e)))
        ax.barh(np.arange(len(order)), e[order], color=np.where(e[order] >= 0, "C0", "C3"))
        ax.set_yticks(np.arange(len(order)), [display_name(inputs[i]) for i in order], fontsize=7)
        ax.axvline(0.0, color="0.4", lw=0.6)
        ax.set_title(display_name(o), fontsize=9)
        ax.set_xlabel("elasticity d ln(output) / d ln(input)", fontsize=8)
    return fig


def plot_turnover_ratio_sweep(fines_fraction, rpms, ratio, ratio_eq22a=None):
    """(t_br)_S/(t_br)_L against C_f0 at several rpm, from the segregation solve (lines) and,
    optionally, Eq. 22a with the solve's peak concentration (dashed). ``ratio``: (n_rpm, n_c)."""
    fig, ax = plt.subplots(figsize=(5.2, 3.8), constrained_layout=True)
    for k, r in enumerate(rpms):
        ax.plot(fines_fraction, ratio[k], "o-", ms=3, color=f"C{k}", label=f"{r:g} rpm: Eq. 1 + 17")
        if ratio_eq22a is not None:
            ax.plot(
                fines_fraction,
                ratio_eq22a[k],
                "--",
                color=f"C{k}",
                lw=1,
                label=f"{r:g} rpm: Eq. 22a",
            )
    ax.set_xlabel("fines fraction C_f0 (-)")
    ax.set_ylabel("turnover-time ratio (t_br)_S/(t_br)_L (-)")
    ax.legend(fontsize=7, frameon=False)
    return fig


def _band(ax, x, y, sd, color, label):
    o = np.argsort(x)
    ax.plot(x[o], y[o], "-", color=color, label=label)
    ax.fill_between(x[o], (y - sd)[o], (y + sd)[o], color=color, alpha=0.25, lw=0)


def _left_out_along_chord(axes, rows, color):
    """δ(x) and u_s(x) of a left-out condition: measured ± σ, predicted ± sd."""
    kinds = rows["kind"]
    for ax, kind, scale, ylab in (
        (axes[0], "delta", 1e3, "δ (mm)"),
        (axes[1], "surface", 1.0, "u_s (m/s)"),
    ):
        m = kinds == kind
        if m.any():
            x = rows["x_over_2L"][m]
            ax.errorbar(
                x,
                rows["observed"][m] * scale,
                rows["sigma"][m] * scale,
                fmt="o",
                ms=3,
                color="k",
                label="measured ± σ",
            )
            _band(
                ax,
                x,
                rows["predicted"][m] * scale,
                rows["sd_predictive"][m] * scale,
                color,
                "predicted ± sd",
            )
        ax.set_xlabel("x/2L")
        ax.set_ylabel(ylab)


def _left_out_velocity(ax, rows, color):
    """The velocity profile at the station nearest mid-chord: measured ± σ, predicted ± sd."""
    m = rows["kind"] == "velocity"
    if m.any():
        s = rows["x_over_2L"][m]
        mid = np.abs(s - s[np.argmin(np.abs(s - 0.5))]) < 1e-9
        y = rows["y_m"][m][mid] * 1e3
        ax.errorbar(
            rows["observed"][m][mid], y, xerr=rows["sigma"][m][mid], fmt="o", ms=3, color="k"
        )
        o = np.argsort(y)
        p, sd = rows["predicted"][m][mid][o], rows["sd_predictive"][m][mid][o]
        ax.plot(p, y[o], "-", color=color)
        ax.fill_betweenx(y[o], p - sd, p + sd, alpha=0.25, lw=0, color=color)
        ax.invert_yaxis()
        ax.set_title(f"velocity at x/2L = {s[mid][0]:.2f}", fontsize=9)
    ax.set_xlabel("u (m/s)")
    ax.set_ylabel("depth y (mm)")


def _left_out_fines(ax, rows, color):
    """C(y/H_w) at mid-chord: measured ± σ, predicted ± sd (a log-odds fit's rows drawn as C)."""
    from .fitting.kinds.concentration_logit import expit

    kinds = rows["kind"]
    mid = np.abs(rows["x_over_2L"] - 0.5) < 1e-6
    m = (kinds == "concentration") & mid
    # A log-odds fit's rows are drawn as C: the points and band carried back through 1/(1+e^-z).
    lg = (kinds == "concentration_logit") & mid
    back = expit if lg.any() else (lambda c: c)
    m = m | lg
    if m.any():
        eta = rows["y_over_Hw"][m]
        o = np.argsort(eta)
        z, s = rows["observed"][m], rows["sigma"][m]
        ax.errorbar(
            back(z),
            eta,
            xerr=[back(z) - back(z - s), back(z + s) - back(z)],
            fmt="o",
            ms=3,
            color="k",
        )
        p, sd = rows["predicted"][m][o], rows["sd_predictive"][m][o]
        ax.plot(back(p), eta[o], "-", color=color)
        ax.fill_betweenx(eta[o], back(p - sd), back(p + sd), alpha=0.25, lw=0, color=color)
        ax.invert_yaxis()
        ax.set_title("fines at mid-chord", fontsize=9)
    ax.set_xlabel("C (-)")
    ax.set_ylabel("y/H_w")


def plot_left_out(fold: dict):
    """A left-out condition of ``drumjax validate``: measured δ(x), u_s(x), the mid-chord
    velocity profile and C(y/H_w) against the prediction from the other conditions, with the
    ±1 sd predictive band (σ, τ and the parameters) shaded."""
    rows = {k: np.asarray(v) for k, v in fold["rows"].items()}
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8))
    _left_out_along_chord(axes, rows, "C3")
    _left_out_velocity(axes[2], rows, "C3")
    _left_out_fines(axes[3], rows, "C3")
    axes[0].legend(fontsize=8)
    d = fold["drum"]
    fig.suptitle(
        f"{fold['left_out']} ({d['rpm']:.2f} rpm, fill {d['fill']:.3f}) predicted from "
        f"{', '.join(fold['trained_on'])}",
        fontsize=10,
    )
    fig.tight_layout()
    return fig
