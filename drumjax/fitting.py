"""Calibration of the flow and segregation model to measured profiles (issue 5, first part).

Parameters live in an unconstrained vector θ; :class:`FitSpec` maps it to a model:
- Λ at knots of x/2L: Λ = Λ_min + (1 - Λ_min) sigmoid(θ), so Λ_min < Λ < 1 always;
- the surface velocity: u_m times the paper's Fig. 9 shape, u_m = exp(θ), or none (Eq. 10);
- the diffusion and percolation prefactors k_D = exp(θ), k_p = exp(θ), used only when
  concentration profiles are fitted (they enter through the steady solve of Eq. 1).
The objective is weighted least squares, Σ ((model - data)/σ)², over velocity profiles u(x, y),
surface velocities u_s(x), active-layer depths δ(x) and (optionally) concentration profiles
C(x, y/H_w); it is minimised by Levenberg-Marquardt (optimistix) with Jacobians from JAX
(through the implicit solve). The Gauss-Newton covariance (JᵀJ)⁻¹, scaled by the reduced χ²,
gives standard errors and correlations.

`drumjax fit CONFIG.toml --out DIR` (:func:`run_fit_config`) fits one condition. Fitting
concentration profiles (and with them k_D, k_p) does not work yet and is refused. Not yet built
(issue 5 is open): L-BFGS/Adam and multi-start, priors, several conditions at once, profile
likelihoods, predicting from params.json and the benchmark against gradient-free fits.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .flow import make_flow
from .model import DrumModel
from .profiles import PaperSurfaceVelocity, Spline

__all__ = [
    "Observations",
    "FitSpec",
    "FitResult",
    "fit",
    "observations_from_tables",
    "FIT_SCHEMA",
    "run_fit_config",
]


@dataclass(frozen=True)
class Observations:
    """Measured profiles in the bed frame (SI): each entry is a tuple of equal-length arrays."""

    velocity: tuple = ()  # (x_m, y_m, u_m_s, sigma_m_s)
    surface: tuple = ()  # (x_m, us_m_s, sigma_m_s)
    delta: tuple = ()  # (x_m, delta_m, sigma_m)
    concentration: tuple = ()  # (x_over_2L, y_over_Hw, C, sigma)

    def count(self):
        return sum(
            len(part[0])
            for part in (self.velocity, self.surface, self.delta, self.concentration)
            if part
        )


def _default_sigma(value, err, rel=0.05, floor=1e-4):
    """Given errors where finite and positive; else rel·|value| (5 % for PEPT velocities,
    as the paper states), never below ``floor``."""
    value = np.asarray(value, float)
    err = np.asarray(err, float) if err is not None else np.full(value.shape, np.nan)
    out = np.where(np.isfinite(err) & (err > 0), err, rel * np.abs(value))
    return np.maximum(out, floor)


def observations_from_tables(
    velocity=None, surface=None, depths=None, concentration=None, species="all"
) -> Observations:
    """Observations from the `drumjax analyse` tables (dicts or DataFrames of columns, see
    docs/data_formats.md); missing errors get the documented defaults."""
    out = {}
    if velocity is not None:
        sp = np.asarray(velocity["species"])
        m = sp == species
        u = np.asarray(velocity["u_m_s"], float)[m]
        out["velocity"] = (
            np.asarray(velocity["x_m"], float)[m],
            np.asarray(velocity["y_m"], float)[m],
            u,
            _default_sigma(u, np.asarray(velocity["u_err_m_s"], float)[m]),
        )
    if surface is not None:
        us = np.asarray(surface["us_m_s"], float)
        out["surface"] = (
            np.asarray(surface["x_m"], float),
            us,
            _default_sigma(us, surface["us_err_m_s"]),
        )
    if depths is not None:
        d = np.asarray(depths["delta_m"], float)
        ok = np.isfinite(d)
        out["delta"] = (
            np.asarray(depths["x_m"], float)[ok],
            d[ok],
            _default_sigma(d[ok], np.asarray(depths["delta_err_m"], float)[ok]),
        )
    if concentration is not None:
        c = np.asarray(concentration["concentration"], float)
        ok = np.isfinite(c)
        err = np.asarray(concentration["concentration_err"], float)
        out["concentration"] = (
            np.asarray(concentration["x_over_2L"], float)[ok],
            np.asarray(concentration["y_over_Hw"], float)[ok],
            c[ok],
            _default_sigma(c[ok], err[ok], rel=0.1, floor=0.01),
        )
    return Observations(**out)


@dataclass(frozen=True)
class FitSpec:
    """What is fitted: Λ knots (x/2L), whether u_s = u_m × Fig. 9 shape is used and fitted,
    whether k_D and k_p are fitted, and the segregation grid for concentration data."""

    base: DrumModel
    lambda_knots: tuple = (0.1, 0.3, 0.5, 0.7, 0.9)
    lambda_min: float = 0.34
    surface_velocity: bool = True
    fit_prefactors: bool = False
    grid: dict = field(default_factory=lambda: dict(nx=32, n_active=8, n_passive=8))

    def names(self):
        n = [f"Lambda[{k:g}]" for k in self.lambda_knots]
        if self.surface_velocity:
            n.append("u_m_m_s")
        if self.fit_prefactors:
            n += ["diffusion_prefactor", "percolation_prefactor"]
        return n

    def to_params(self, theta):
        """Physical parameters (dict of arrays) of an unconstrained θ."""
        k = len(self.lambda_knots)
        p = {"Lambda": self.lambda_min + (1.0 - self.lambda_min) * jax.nn.sigmoid(theta[:k])}
        i = k
        if self.surface_velocity:
            p["u_m_m_s"] = jnp.exp(theta[i])
            i += 1
        if self.fit_prefactors:
            p["diffusion_prefactor"] = jnp.exp(theta[i])
            p["percolation_prefactor"] = jnp.exp(theta[i + 1])
        return p

    def from_params(self, lam, u_m=None, k_d=1.0, k_p=1.0):
        """θ for given physical values (Λ at the knots, u_m (m/s), prefactors)."""
        lam = np.asarray(lam, float)
        z = (lam - self.lambda_min) / (1.0 - self.lambda_min)
        th = list(np.log(z / (1.0 - z)))
        if self.surface_velocity:
            th.append(np.log(u_m))
        if self.fit_prefactors:
            th += [np.log(k_d), np.log(k_p)]
        return jnp.asarray(th)

    def model(self, theta) -> DrumModel:
        p = self.to_params(theta)
        b = self.base
        us = PaperSurfaceVelocity(p["u_m_m_s"]) if self.surface_velocity else None
        flow = make_flow(b.geometry, b.flow.omega, Spline(self.lambda_knots, p["Lambda"]), us)
        m = eqx.tree_at(lambda m: m.flow, b, flow)
        if self.fit_prefactors:
            m = eqx.tree_at(
                lambda m: (m.diffusion.prefactor, m.percolation.prefactor),
                m,
                (p["diffusion_prefactor"], p["percolation_prefactor"]),
            )
        return m


def _residuals(theta, spec: FitSpec, obs: Observations):
    m = spec.model(theta)
    flow = m.flow
    parts = []
    if obs.velocity:
        x, y, u, s = obs.velocity
        parts.append((flow.u(x, y) - u) / s)
    if obs.surface:
        x, us, s = obs.surface
        parts.append((flow.surface_velocity_at(x) - us) / s)
    if obs.delta:
        x, d, s = obs.delta
        parts.append((flow.delta(x) - d) / s)
    if obs.concentration:
        from .segregation import column_profiles, solve_steady

        sv, eta, c, s = obs.concentration
        sol = solve_steady(m, **spec.grid)
        grid_s = np.unique(np.asarray(sv))
        prof = column_profiles(sol, m, jnp.asarray(grid_s), jnp.asarray(np.unique(eta)))
        i = np.searchsorted(grid_s, sv)
        j = np.searchsorted(np.unique(eta), eta)
        parts.append((prof[i, j] - c) / s)
    return jnp.concatenate(parts)


@dataclass(frozen=True)
class FitResult:
    """Fitted θ and physical parameters with standard errors, the correlation matrix, the
    weighted residuals (model - data)/σ in the order velocity, surface, delta, concentration, χ²,
    degrees of freedom, LM steps and near-singular directions (warnings)."""

    theta: np.ndarray
    names: list
    values: dict
    stderr: dict
    correlation: np.ndarray
    residuals: np.ndarray
    chi2: float
    dof: int
    steps: int
    converged: bool
    warnings: list

    @property
    def reduced_chi2(self):
        return self.chi2 / max(self.dof, 1)


def fit(
    spec: FitSpec, obs: Observations, theta0=None, rtol=1e-8, atol=1e-10, max_steps=200
) -> FitResult:
    """Weighted least squares by Levenberg-Marquardt; covariance (JᵀJ)⁻¹ χ²_red in θ, carried
    to the physical parameters by the Jacobian of θ -> parameters."""
    if obs.concentration:
        # Wired through the implicit solve, but it fails: during LM the GMRES of the implicit
        # JVP reaches its iteration limit. Refused rather than left to fail obscurely.
        raise NotImplementedError(
            "fitting concentration profiles through the segregation solve does not work yet "
            "(issue 5): the implicit JVP's GMRES reaches its iteration limit during the fit"
        )
    n_obs = obs.count()
    names = spec.names()
    if n_obs <= len(names):
        raise ValueError(f"{n_obs} observations cannot pin down {len(names)} parameters")
    if theta0 is None:
        lam0 = np.full(len(spec.lambda_knots), 0.8)
        theta0 = spec.from_params(lam0, u_m=float(obs.surface[1].max()) if obs.surface else 0.1)
    sol = optx.least_squares(
        lambda th, _: _residuals(th, spec, obs),
        optx.LevenbergMarquardt(rtol=rtol, atol=atol),
        jnp.asarray(theta0, float),
        max_steps=max_steps,
        throw=False,
    )
    th = sol.value
    r = _residuals(th, spec, obs)
    if not bool(jnp.all(jnp.isfinite(r))):
        raise RuntimeError("fit produced non-finite residuals; check the data and the start")
    J = np.asarray(jax.jacfwd(lambda t: _residuals(t, spec, obs))(th))
    chi2 = float(jnp.sum(r**2))
    dof = n_obs - len(names)
    JTJ = J.T @ J
    w, V = np.linalg.eigh(JTJ)
    warnings = []
    if w.min() <= 1e-10 * w.max():
        v = V[:, 0]
        involved = [names[i] for i in np.argsort(-np.abs(v))[:3] if abs(v[i]) > 0.2]
        warnings.append(
            f"near-singular direction (eigenvalue ratio {w.min() / w.max():.1e}) "
            f"involving {', '.join(involved)}"
        )
    cov_theta = np.linalg.pinv(JTJ) * chi2 / max(dof, 1)
    # Physical parameters as a flat vector, and their Jacobian in θ.
    flat = lambda t: jnp.concatenate([jnp.atleast_1d(v) for v in spec.to_params(t).values()])  # noqa: E731
    G = np.asarray(jax.jacfwd(flat)(th))
    cov = G @ cov_theta @ G.T
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    corr = cov / np.outer(np.where(se > 0, se, 1.0), np.where(se > 0, se, 1.0))
    vals = np.asarray(flat(th))
    return FitResult(
        theta=np.asarray(th),
        names=names,
        values=dict(zip(names, vals.tolist(), strict=True)),
        stderr=dict(zip(names, se.tolist(), strict=True)),
        correlation=corr,
        residuals=np.asarray(r),
        chi2=chi2,
        dof=dof,
        steps=int(sol.stats["num_steps"]),
        converged=bool(sol.result == optx.RESULTS.successful),
        warnings=warnings,
    )


# ---------------------------------------------------------------------------------------------
# `drumjax fit`: a drum config (the sections of `drumjax predict`) plus a [fit] section.


def _fit_schema():
    from .config import Key

    return {
        "profiles_dir": Key("string", True, doc="folder with the `drumjax analyse` tables"),
        "species": Key(
            "string",
            default="all",
            choices=("all", "small", "large"),
            doc="which velocity profiles to fit",
        ),
        "use": Key(
            "strings",
            default=["velocity", "surface", "delta"],
            doc="observations: velocity, surface, delta, concentration",
        ),
        "lambda_knots": Key("numbers", default=[0.1, 0.3, 0.5, 0.7, 0.9], doc="x/2L knots"),
        "lambda_min": Key("number", default=0.34, low=0.0, high=1.0, doc="lower bound of Λ"),
        "surface_velocity": Key("bool", default=True, doc="fit u_m of the Fig. 9 u_s shape"),
        "fit_prefactors": Key("bool", default=False, doc="fit k_D and k_p (needs concentration)"),
        "max_steps": Key("integer", default=200, low=1, high=100000, doc="LM step limit"),
    }


FIT_SCHEMA = None  # filled lazily (config imports would be circular at module load)

_TABLES = {
    "velocity": "velocity_profiles.csv",
    "surface": "surface_velocity.csv",
    "delta": "layer_depths.csv",
    "concentration": "concentration_profiles.csv",
}


def load_fit_config(path):
    """Validate a fit config: the predict sections plus [fit]; returns (cfg, base model)."""
    from pathlib import Path

    from .config import CONFIG_SCHEMA, ConfigError, model_from_config, read_toml, validate_sections

    path = Path(path)
    raw = read_toml(path)
    fit_raw = {"fit": raw.pop("fit", None)}
    if fit_raw["fit"] is None:
        raise ConfigError(f"{path}: missing section [fit]")
    cfg = validate_sections(
        raw, CONFIG_SCHEMA, str(path), ("drum", "material"), ("name", "description")
    )
    cfg.update(validate_sections(fit_raw, {"fit": _fit_schema()}, str(path), ("fit",)))
    f = cfg["fit"]
    for u in f["use"]:
        if u not in _TABLES:
            raise ConfigError(f"{path}: [fit] use entry {u!r}: must be one of {', '.join(_TABLES)}")
    if f["fit_prefactors"] and "concentration" not in f["use"]:
        raise ConfigError(f"{path}: [fit] fit_prefactors = true needs 'concentration' in use")
    if "concentration" in f["use"]:
        raise ConfigError(
            f"{path}: [fit] use = {f['use']}: fitting 'concentration' profiles does not work "
            "yet (issue 5); fit velocity, surface and delta"
        )
    for k in f["lambda_knots"]:
        if not 0.0 <= k <= 1.0:
            raise ConfigError(f"{path}: [fit] lambda_knots entry {k}: must lie in [0, 1]")
    f["profiles_dir"] = str((path.parent / f["profiles_dir"]).resolve())
    if cfg["flow"]["Lambda"] is None and cfg["flow"]["Lambda_knots"] is None:
        cfg["flow"]["Lambda"] = 0.8  # only the start of Λ; the fit replaces it
    return cfg, model_from_config(cfg, str(path))


def run_fit_config(path):
    """Load a fit config and its profile tables, and fit. Returns (FitResult, cfg, obs, spec)."""
    from pathlib import Path

    import pandas as pd

    from .config import ConfigError

    cfg, base = load_fit_config(path)
    f = cfg["fit"]
    tables = {}
    for u in f["use"]:
        p = Path(f["profiles_dir"]) / _TABLES[u]
        if not p.exists():
            raise ConfigError(f"{path}: [fit] profiles_dir: no {_TABLES[u]} in {p.parent}")
        df = pd.read_csv(p)
        if len(df) == 0:
            raise ConfigError(f"{p}: empty profile file")
        tables[u] = df
    obs = observations_from_tables(
        tables.get("velocity"),
        tables.get("surface"),
        tables.get("delta"),
        tables.get("concentration"),
        species=f["species"],
    )
    spec = FitSpec(
        base,
        tuple(f["lambda_knots"]),
        f["lambda_min"],
        f["surface_velocity"],
        f["fit_prefactors"],
        dict(
            nx=cfg["segregation"]["nx"],
            n_active=cfg["segregation"]["n_active"],
            n_passive=cfg["segregation"]["n_passive"],
        ),
    )
    result = fit(spec, obs, max_steps=f["max_steps"])
    return result, cfg, obs, spec
