"""The fit objective: weighted residuals of every condition's observations, as a pure function
of the unconstrained parameters θ and of ``args`` (the problem's data, the fixed values and the
error model), so that one compilation serves every data set of the same structure.

A residual is (model − data)/σ_tot with σ_tot² = σ² + τ_k², σ the measurement error and τ_k the
model discrepancy of its observation kind k (zero in the plain χ² mode), then one residual
(p − μ)/s per Gaussian prior. Concentration residuals go through the implicit steady solve of
Eq. 1 (``drumjax.segregation.solve_steady``), so their Jacobian is exact.
"""

from __future__ import annotations

from collections import Counter

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..model import DrumModel
from ..segregation.options import DEFAULT_OPTIONS, SegregationOptions
from .observations import KINDS, Observations
from .parameters import Parametrisation

__all__ = [
    "Condition",
    "Problem",
    "FitArgs",
    "condition_residuals",
    "residuals",
    "FAILED_SOLVE_RESIDUAL",
    "TRACES",
]

# A residual for observations whose steady solve failed at a trial point: large, finite, with a
# zero gradient, so the optimiser rejects the step instead of being poisoned by NaN.
FAILED_SOLVE_RESIDUAL = 1e3

#: How often each compiled entry point of the fit has been traced (a diagnostic: a new data
#: set of the same structure must not add to it).
TRACES: Counter = Counter()


class Condition(eqx.Module):
    """One measured condition: its name, base model (geometry, ω, material, closures), its
    observations and the segregation solver options for C(x, y)."""

    name: str = eqx.field(static=True)
    base: DrumModel
    obs: Observations
    options: SegregationOptions = DEFAULT_OPTIONS


def _rotate_into_model(x, y, L, phi):
    """Bed-frame points of the analysis, expressed in the model's frame turned by ``phi``
    (rad) about the mid-chord surface point (L, 0)."""
    c, s = jnp.cos(phi), jnp.sin(phi)
    dx = x - L
    return L + c * dx - s * y, s * dx + c * y


def _total_sigma(s, tau, kind):
    return jnp.sqrt(jnp.asarray(s) ** 2 + tau[KINDS.index(kind)] ** 2)


def condition_predictions(
    model: DrumModel, obs: Observations, options: SegregationOptions = DEFAULT_OPTIONS, offset=0.0
):
    """Model values at every observation of one condition, in the order of ``obs.parts()``, and
    whether the steady solve (if any) succeeded.

    With a repose-angle offset φ, velocity data are compared with the model velocity at the
    rotated point, projected back onto the analysis' x direction."""
    flow = model.flow
    out = []
    ok = jnp.asarray(True)
    if obs.velocity:
        x, y = obs.velocity[:2]
        L = model.geometry.half_chord
        xm, ym = _rotate_into_model(jnp.asarray(x), jnp.asarray(y), L, offset)
        um, vm = flow.u(xm, ym), flow.v(xm, ym)
        out.append(jnp.cos(offset) * um + jnp.sin(offset) * vm)
    if obs.surface:
        out.append(flow.surface_velocity_at(jnp.asarray(obs.surface[0])))
    if obs.delta:
        out.append(flow.delta(jnp.asarray(obs.delta[0])))
    if obs.concentration:
        from ..segregation import column_profiles, solve_steady

        su, eu, iu, ie = obs.concentration_cells
        sol = solve_steady(model, options, throw=False)
        prof = column_profiles(sol, model, jnp.asarray(su), jnp.asarray(eu))
        out.append(prof[iu, ie])
        ok = sol.result == optx.RESULTS.successful
    return out, ok


def condition_residuals(
    model: DrumModel,
    obs: Observations,
    options: SegregationOptions = DEFAULT_OPTIONS,
    offset=0.0,
    tau=None,
):
    """Weighted residuals (model − data)/σ_tot of one condition, in the order of
    ``obs.parts()``; ``tau`` (one discrepancy per kind of ``KINDS``, default zero)."""
    tau = jnp.zeros(len(KINDS)) if tau is None else jnp.asarray(tau)
    pred, ok = condition_predictions(model, obs, options, offset)
    out = []
    for (kind, part), p in zip(obs.parts(), pred, strict=True):
        r = (p - jnp.asarray(part[-2])) / _total_sigma(part[-1], tau, kind)
        if kind == "concentration":
            r = jnp.where(ok, r, FAILED_SOLVE_RESIDUAL)
        out.append(r)
    return jnp.concatenate(out)


class Problem(eqx.Module):
    """A fit problem: the parametrisation (static structure) and the conditions it is fitted
    to (their models and observations are traced leaves)."""

    par: Parametrisation = eqx.field(static=True)
    conditions: tuple

    def models(self, theta, fixed=None):
        vals = self.par.values(theta, fixed)
        return {c.name: self.par.apply(vals, c.base, c.name)[0] for c in self.conditions}

    def residuals(self, theta, fixed=None, tau=None):
        """All weighted residuals: each condition's data, then one per prior."""
        return residuals(theta, FitArgs.of(self, fixed, tau))

    def jacobian(self, theta, fixed=None, tau=None):
        """∂r/∂θ at ``theta`` (forward mode, compiled once per problem structure)."""
        return _jacobian(jnp.asarray(theta, float), FitArgs.of(self, fixed, tau))

    @property
    def n_data(self):
        return sum(c.obs.count() for c in self.conditions)

    def labels(self):
        """(condition, kind) for each data residual, in order."""
        out = []
        for c in self.conditions:
            for kind, part in c.obs.parts():
                out += [(c.name, kind)] * len(part[0])
        return out

    def sigmas(self):
        """Measurement errors of every data residual, in order (numpy)."""
        return np.concatenate([c.obs.sigmas() for c in self.conditions])

    def physical(self, theta, fixed=None):
        """Physical values of the free parameters, as a vector (for the delta method)."""
        vals = self.par.values(theta, fixed)
        return jnp.stack([vals[n] for n in self.par.names()])


class FitArgs(eqx.Module):
    """What the compiled objective takes besides θ: the problem (its data as leaves), the
    values of the fixed parameters, the discrepancy τ per observation kind (SI units of each
    kind), and the priors' means and sds."""

    problem: Problem
    fixed: jax.Array
    tau: jax.Array
    prior_mean: jax.Array
    prior_sd: jax.Array

    @classmethod
    def of(cls, problem: Problem, fixed=None, tau=None):
        par = problem.par
        fixed = par.fixed_values() if fixed is None else jnp.asarray(fixed, float)
        tau = jnp.zeros(len(KINDS)) if tau is None else jnp.asarray(tau, float)
        _, mu, sd = par.priors()
        return cls(problem, fixed, tau, jnp.asarray(mu), jnp.asarray(sd))


def residuals(theta, args: FitArgs):
    """The objective's residual vector r(θ; args): data, then priors (dimensionless)."""
    problem = args.problem
    par = problem.par
    vals = par.values(theta, args.fixed)
    out = []
    for c in problem.conditions:
        m, _ = par.apply(vals, c.base, c.name)
        out.append(
            condition_residuals(m, c.obs, c.options, par.repose_offset(vals, c.name), args.tau)
        )
    k, _, _ = par.priors()
    if k:
        p = jnp.stack([vals[par.params[i].name] for i in k])
        out.append((p - args.prior_mean) / args.prior_sd)
    return jnp.concatenate(out)


def _jacobian_impl(theta, args):
    TRACES["jacobian"] += 1
    return jax.jacfwd(residuals)(theta, args)


_jacobian = eqx.filter_jit(_jacobian_impl)
