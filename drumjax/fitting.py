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

Not yet built (issue 5 is open): the `drumjax fit` verb and its outputs, L-BFGS/Adam and
multi-start, priors, several conditions at once, profile likelihoods and the benchmark.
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

__all__ = ["Observations", "FitSpec", "FitResult", "fit", "observations_from_tables"]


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
    """Fitted θ and physical parameters with standard errors, the correlation matrix, χ²,
    degrees of freedom, LM steps and near-singular directions (warnings)."""

    theta: np.ndarray
    names: list
    values: dict
    stderr: dict
    correlation: np.ndarray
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
        chi2=chi2,
        dof=dof,
        steps=int(sol.stats["num_steps"]),
        converged=bool(sol.result == optx.RESULTS.successful),
        warnings=warnings,
    )
