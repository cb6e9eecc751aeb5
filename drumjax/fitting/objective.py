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

from ..compile_cache import StoredProgram
from ..model import DrumModel
from ..segregation.options import DEFAULT_OPTIONS, SegregationOptions
from .kinds import KINDS, ObservationContext
from .observations import DepartureDepth, Observations
from .parameters import Parametrisation, anchor_layers, stack_trees
from .sampling import DEFAULT_SAMPLING, is_unturned

__all__ = [
    "Condition",
    "Problem",
    "FitArgs",
    "condition_residuals",
    "residuals",
    "residuals_with_discrepancy",
    "jacobian",
    "residuals_and_jacobians",
    "FAILED_SOLVE_RESIDUAL",
    "TRACES",
]

# A residual for observations whose steady solve failed at a trial point: large, finite, with a
# zero gradient, so the optimiser rejects the step instead of being poisoned by NaN.
FAILED_SOLVE_RESIDUAL = 1e3

#: How often each compiled entry point of the fit has been traced (a diagnostic: a new data
#: set of the same structure must not add to it).
TRACES: Counter = Counter()


#: The model's δ read by `drumjax analyse`'s default rule.
ANALYSIS_DELTA = DepartureDepth()


class Condition(eqx.Module):
    """One measured condition: its name, base model (geometry, ω, material, closures), its
    observations, the segregation solver options for C(x, y), the rule by which the model's
    δ is observed (:class:`DepartureDepth`, the analysis' own, or :class:`InterfaceDepth`) and
    how the model is sampled in the data's bins (:class:`BinAverages` or :class:`PointValues`).
    ``weight`` 0 keeps the condition in the problem's structure but out of the fit (its
    residuals are zero): cross-validation's folds then share one compiled fit."""

    name: str = eqx.field(static=True)
    base: DrumModel
    obs: Observations
    options: SegregationOptions = DEFAULT_OPTIONS
    delta_rule: eqx.Module = ANALYSIS_DELTA
    sampling: eqx.Module = DEFAULT_SAMPLING
    weight: jax.Array = eqx.field(default=1.0, converter=lambda w: jnp.asarray(w, float))

    @property
    def fitted(self) -> bool:
        """Whether the condition's data enter the fit (its weight is not zero)."""
        return bool(np.asarray(self.weight) != 0.0)


def _weighted(r, weight):
    # A condition held out of the fit contributes exact zeros, whatever its model gives there
    # (a failed solve's NaN included); forward-mode tangents of the other branch are zero.
    return jnp.where(weight != 0.0, weight * r, 0.0)


def _total_sigma(s, tau, kind):
    return jnp.sqrt(jnp.asarray(s) ** 2 + tau[KINDS.index(kind)] ** 2)


def _stacked_solves(models, options: SegregationOptions):
    """The steady solves of several models of one structure on one grid, through one
    ``lax.map`` over the stacked models: the solve is compiled once for all of them (it is
    most of a concentration fit's compile time), whatever each condition's table holds.
    Returns (the solutions' arrays, stacked along a leading axis; the rest of a solution)."""
    from ..segregation import solve_steady

    stacked = stack_trees(models)
    static = []

    def one(m):
        # The map carries arrays only; the rest of the solution (the grid's layer count, the
        # options) is put back on each condition's slice.
        dynamic, rest = eqx.partition(solve_steady(m, options, throw=False), eqx.is_array)
        static.append(rest)
        return dynamic

    return jax.lax.map(one, stacked), static[0]


def _batch_key(model, c: Condition):
    """What conditions must share for their observations to be evaluated as one batch: the
    model's and the observations' structure and leaf shapes (rows apart, which are padded),
    the solver options, the δ rule and the sampling (static)."""
    leaves, tree = jax.tree.flatten(c.obs)
    mleaves, mtree = jax.tree.flatten(model)
    if any(np.ndim(a) > 0 and np.shape(a)[0] == 0 for a in leaves):
        return None
    # A scalar leaf (an analysis' location noise) is stacked, not padded.
    shapes = tuple((np.ndim(a), np.shape(a)[1:], jnp.result_type(a).str) for a in leaves)
    mshapes = tuple((np.shape(a), jnp.result_type(a).str) for a in mleaves)
    return (tree, shapes, mtree, mshapes, c.options, c.delta_rule, c.sampling)


def _rows(a) -> int:
    return np.shape(a)[0] if np.ndim(a) else 0


def _pad_rows(obs_list):
    """The observations of several conditions padded to one size per leaf, repeating each
    leaf's last row (finite, valid coordinates; the padded rows are sliced off after);
    scalar leaves as they are."""
    leaves = [jax.tree.flatten(o)[0] for o in obs_list]
    tree = jax.tree.structure(obs_list[0])
    longest = [max(_rows(ls[i]) for ls in leaves) for i in range(len(leaves[0]))]

    def pad(a, n):
        a = jnp.asarray(a)
        if a.ndim == 0 or n == a.shape[0]:
            return a
        return jnp.concatenate([a, jnp.repeat(a[-1:], n - a.shape[0], axis=0)])

    return [
        jax.tree.unflatten(tree, [pad(a, n) for a, n in zip(ls, longest, strict=True)])
        for ls in leaves
    ]


def _batched_residuals(models, conds, offsets, tau, solved):
    """Unweighted residuals of conditions of one batch key (:func:`_batch_key`), from one
    ``vmap`` of the observation operators over the stacked models and padded observations:
    one copy of the flow's evaluation in the compiled program, not one per condition.
    ``solved`` is the stacked steady solution (or None); returns one vector per condition."""
    padded = _pad_rows([c.obs for c in conds])
    c0 = conds[0]
    static_offset = all(is_unturned(o) for o in offsets)
    offset = 0.0 if static_offset else jnp.stack([jnp.asarray(o, float) for o in offsets])
    dynamic, rest = (None, None) if solved is None else solved

    def one(model, obs, off, sol):
        sol = None if sol is None else eqx.combine(sol, rest)
        return condition_residuals(
            model,
            obs,
            options=c0.options,
            offset=off,
            tau=tau,
            solution=sol,
            delta_rule=c0.delta_rule,
            sampling=c0.sampling,
        )

    r = jax.vmap(one, in_axes=(0, 0, None if static_offset else 0, None if solved is None else 0))(
        stack_trees(models), stack_trees(padded), offset, dynamic
    )
    out = []
    for j, c in enumerate(conds):
        parts, start = [], 0
        for rows, prow in zip(c.obs.rows, padded[0].rows, strict=True):
            parts.append(r[j, start : start + rows.n])
            start += prow.n
        out.append(jnp.concatenate(parts))
    return out


def condition_predictions(
    model: DrumModel,
    obs: Observations,
    *,
    options: SegregationOptions = DEFAULT_OPTIONS,
    offset=0.0,
    solution=None,
    delta_rule=ANALYSIS_DELTA,
    sampling=DEFAULT_SAMPLING,
):
    """Model values at every observation of one condition, one array per kind of ``obs``, and
    whether the steady solve (if any) succeeded. ``solution``, when already solved (batched
    over conditions), replaces the solve. ``delta_rule`` reads the model's δ
    as the data's δ was read; ``sampling`` samples the model in the data's bins.

    With a repose-angle offset φ, velocity data are compared with the model velocity at the
    rotated point, projected back onto the analysis' x direction."""
    ctx = ObservationContext(model, obs, options, offset, delta_rule, sampling, solution)
    out = [rows.predict(ctx) for rows in obs.rows]
    return out, ctx.solve_ok


def condition_residuals(
    model: DrumModel,
    obs: Observations,
    *,
    options: SegregationOptions = DEFAULT_OPTIONS,
    offset=0.0,
    tau=None,
    solution=None,
    delta_rule=ANALYSIS_DELTA,
    sampling=DEFAULT_SAMPLING,
):
    """Weighted residuals (model − data)/σ_tot of one condition, in the order of
    ``obs.rows``; ``tau`` (one discrepancy per kind of ``KINDS``, default zero)."""
    tau = jnp.zeros(len(KINDS)) if tau is None else jnp.asarray(tau)
    pred, ok = condition_predictions(
        model,
        obs,
        options=options,
        offset=offset,
        solution=solution,
        delta_rule=delta_rule,
        sampling=sampling,
    )
    out = []
    for rows, p in zip(obs.rows, pred, strict=True):
        r = (p - jnp.asarray(rows.value)) / _total_sigma(rows.sigma, tau, rows.name)
        if rows.needs_solve:
            r = jnp.where(ok, r, FAILED_SOLVE_RESIDUAL)
        out.append(r)
    return jnp.concatenate(out)


class Problem(eqx.Module):
    """A fit problem: the parametrisation (static structure) and the conditions it is fitted
    to (their models and observations are traced leaves)."""

    par: Parametrisation = eqx.field(static=True)
    conditions: tuple

    def models(self, theta, fixed=None):
        """{condition name: its model at ``theta``}, compiled once per problem structure."""
        return _models(self, jnp.asarray(theta, float), fixed)

    def residuals(self, theta, fixed=None, tau=None):
        """All weighted residuals: each condition's data, then one per prior (compiled once
        per problem structure)."""
        return _compiled_residuals(jnp.asarray(theta, float), FitArgs.of(self, fixed, tau))

    def jacobian(self, theta, fixed=None, tau=None):
        """∂r/∂θ at ``theta`` (forward mode, compiled once per problem structure)."""
        return jacobian(residuals, jnp.asarray(theta, float), FitArgs.of(self, fixed, tau))

    def prediction_jacobians(self, theta, k: int, fixed=None, tau=None):
        """(:meth:`residuals`, :meth:`jacobian`, and ∂r/∂(Δrpm, Δfill, Δξ°) of condition
        ``k``'s measured inputs) at ``theta``, numpy, from one compiled function for every
        condition of a structure, traced without host callbacks (so the compilation cache can
        store it; a failed tangent solve gives non-finite entries: check them)."""
        from ..compile_cache import callback_free_checks

        args = FitArgs.of(self, fixed, tau)
        with callback_free_checks():
            out = residuals_and_jacobians(
                residuals, jnp.asarray(theta, float), args, self._which(k)
            )
        return tuple(np.asarray(a) for a in out)

    def _which(self, k: int):
        return jnp.zeros(len(self.conditions)).at[k].set(1.0)

    @property
    def n_data(self):
        """Data rows in the residual vector, of every condition (held-out ones included)."""
        return sum(c.obs.count() for c in self.conditions)

    @property
    def n_fitted(self):
        """Data rows that enter the fit: those of conditions with a non-zero weight."""
        return sum(c.obs.count() for c in self.conditions if c.fitted)

    def row_fitted(self):
        """Whether each data residual, in order, enters the fit (numpy booleans)."""
        parts = [np.full(c.obs.count(), c.fitted) for c in self.conditions]
        return np.concatenate(parts) if parts else np.zeros(0, bool)

    def labels(self):
        """(condition, kind) for each data residual, in order."""
        out = []
        for c in self.conditions:
            for rows in c.obs.rows:
                out += [(c.name, rows.name)] * rows.n
        return out

    def kinds(self):
        """The observation kinds present in any condition, in ``KINDS`` order (static)."""
        have = {k for c in self.conditions for k in c.obs.names()}
        return [k for k in KINDS if k in have]

    def sigmas(self):
        """Measurement errors of every data residual, in order (numpy)."""
        return np.concatenate([c.obs.sigmas() for c in self.conditions])

    def row_kinds(self):
        """The observation kind of every data residual, in order (numpy strings)."""
        return np.asarray([k for _, k in self.labels()])

    def sigma_total(self, tau):
        """σ_tot = √(σ² + τ_k²) of every data residual, in order, for ``tau`` per kind of
        ``KINDS`` (numpy)."""
        t = np.asarray(tau, float)[[KINDS.index(k) for k in self.row_kinds()]]
        return np.sqrt(self.sigmas() ** 2 + t**2)

    def physical(self, theta, fixed=None):
        """Physical values of the free parameters, as a vector (for the delta method)."""
        return _physical(self.par, theta, fixed)

    def physical_and_jacobian(self, theta, fixed=None):
        """(:meth:`physical`, its Jacobian in θ) as numpy arrays, from one compiled call."""
        fixed = self.par.fixed_values() if fixed is None else jnp.asarray(fixed, float)
        vals, G = _physical_and_jacobian(self.par, jnp.asarray(theta, float), fixed)
        return np.asarray(vals), np.asarray(G)


def _condition_models(par, vals, conditions, input_offsets=None):
    """Each condition's model at the physical values ``vals`` (its measured inputs moved by
    its row of ``input_offsets``, where given), the anchored layers resolved by one vmap."""
    made = []
    for i, c in enumerate(conditions):
        v, base = vals, c.base
        if input_offsets is not None:
            v, base = par.with_inputs(vals, c.base, c.name, input_offsets[i])
        made.append(par.apply(v, base, c.name, anchor=False)[0])
    return anchor_layers(made)


@eqx.filter_jit
def _models(problem, theta, fixed):
    # Dispatched op by op, the layer rheology's mid-chord roots took 1.5 s a call.
    models = _condition_models(problem.par, problem.par.values(theta, fixed), problem.conditions)
    return {c.name: m for c, m in zip(problem.conditions, models, strict=True)}


def _physical(par, theta, fixed):
    vals = par.values(theta, fixed)
    return jnp.stack([vals[n] for n in par.names()])


@eqx.filter_jit
def _physical_and_jacobian(par, theta, fixed):
    # Compiled: run eagerly, the map's few dozen scalar operations and their tangents each
    # compiled on their own, about 3 s of a cold fit.
    return _physical(par, theta, fixed), jax.jacfwd(lambda t: _physical(par, t, fixed))(theta)


class FitArgs(eqx.Module):
    """What the compiled objective takes besides θ: the problem (its data as leaves), the
    values of the fixed parameters, the discrepancy τ per observation kind (SI units of each
    kind), the priors' means and sds, for the joint discrepancy fit each kind's unit
    ``tau_scale`` and ``tau_free`` (1, or 0 for a discrepancy held at its bound τ = 0; a
    traced leaf, so holding one does not recompile), and ``input_offsets`` (zero; one row
    (Δrpm, Δfill, Δξ°) per condition, whose derivatives carry the measured inputs' errors)."""

    problem: Problem
    fixed: jax.Array
    tau: jax.Array
    prior_mean: jax.Array
    prior_sd: jax.Array
    tau_scale: jax.Array
    tau_free: jax.Array
    input_offsets: jax.Array

    @classmethod
    def of(cls, problem: Problem, fixed=None, tau=None):
        par = problem.par
        fixed = par.fixed_values() if fixed is None else jnp.asarray(fixed, float)
        tau = jnp.zeros(len(KINDS)) if tau is None else jnp.asarray(tau, float)
        _, mu, sd = par.priors()
        scale, free = tau_scales(problem), jnp.ones(len(KINDS))
        offsets = jnp.zeros((len(problem.conditions), 3))
        return cls(problem, fixed, tau, jnp.asarray(mu), jnp.asarray(sd), scale, free, offsets)


def tau_scales(problem: Problem):
    """The unit of each kind's discrepancy in the joint fit: the median measurement error of
    its rows (1 for kinds without rows)."""
    fitted = problem.row_fitted()
    sig, kind = problem.sigmas()[fitted], problem.row_kinds()[fitted]
    return jnp.asarray(
        [float(np.median(sig[kind == k])) if np.any(kind == k) else 1.0 for k in KINDS]
    )


def _shared_solves(models, conditions) -> dict:
    """{condition index: ((stacked solution leaves, the rest), its place in the stack)} for
    the conditions whose concentration solves share one model structure and one grid, two or
    more of them, solved as one ``lax.map``."""
    solves, where = {}, {}
    for i, c in enumerate(conditions):
        if c.obs.needs_solve():
            solves.setdefault((jax.tree.structure(models[i]), c.options), []).append(i)
    for idx in solves.values():
        if len(idx) > 1:
            stacked = _stacked_solves([models[i] for i in idx], conditions[idx[0]].options)
            where.update({i: (stacked, j) for j, i in enumerate(idx)})
    return where


def _batch_solution(idx, where):
    """The stacked solutions of a batch's conditions ``idx``, in their order, or None where
    the batch has no solve."""
    # A batch shares its model structure and grid, so where its conditions have a solve
    # they are all in one solve group of two or more.
    if idx[0] not in where:
        return None
    (dyn, rest), _ = where[idx[0]]
    pos = [where[i][1] for i in idx]
    if pos != list(range(len(jax.tree.leaves(dyn)[0]))):
        dyn = jax.tree.map(lambda a, pos=pos: a[np.asarray(pos)], dyn)
    return dyn, rest


def residuals(theta, args: FitArgs):
    """The objective's residual vector r(θ; args): data, then priors (dimensionless)."""
    problem = args.problem
    par = problem.par
    vals = par.values(theta, args.fixed)
    models = _condition_models(par, vals, problem.conditions, args.input_offsets)
    offsets = [par.repose_offset(vals, c.name) for c in problem.conditions]
    # Conditions with concentration data, one model structure and one grid share one
    # compiled solve (one lax.map); those that also share their observations' layout are
    # observed as one batch (one vmap).
    where = _shared_solves(models, problem.conditions)
    batches = {}
    for i, c in enumerate(problem.conditions):
        key = _batch_key(models[i], c)
        batches.setdefault(("alone", i) if key is None else key, []).append(i)
    unweighted = {}
    for idx in batches.values():
        if len(idx) == 1:
            i = idx[0]
            c = problem.conditions[i]
            sol = None
            if i in where:
                (dyn, rest), j = where[i]
                sol = eqx.combine(jax.tree.map(lambda a, j=j: a[j], dyn), rest)
            unweighted[i] = condition_residuals(
                models[i],
                c.obs,
                options=c.options,
                offset=offsets[i],
                tau=args.tau,
                solution=sol,
                delta_rule=c.delta_rule,
                sampling=c.sampling,
            )
            continue
        rs = _batched_residuals(
            [models[i] for i in idx],
            [problem.conditions[i] for i in idx],
            [offsets[i] for i in idx],
            args.tau,
            _batch_solution(idx, where),
        )
        unweighted.update(zip(idx, rs, strict=True))
    out = [_weighted(unweighted[i], c.weight) for i, c in enumerate(problem.conditions)]
    k, _, _ = par.priors()
    if k:
        p = jnp.stack([vals[par.params[i].name] for i in k])
        out.append((p - args.prior_mean) / args.prior_sd)
    return jnp.concatenate(out)


@eqx.filter_jit
def _compiled_residuals(theta, args):
    # Dispatched op by op, the flow's quadratures cost more than compiling them.
    return residuals(theta, args)


@eqx.filter_jit
def jacobian(fn, theta, args):
    """∂fn/∂θ of a residual function ``fn(θ, args)`` (forward mode), compiled once per
    function and problem structure."""
    TRACES["jacobian"] += 1
    return jax.jacfwd(fn)(theta, args)


def _residuals_and_jacobians(fn, theta, args, which):
    """(fn(θ, args), ∂fn/∂θ, ∂fn/∂(Δrpm, Δfill, Δξ°) of the conditions that ``which`` marks)
    from one compiled forward-mode pass over p + 3 tangents: one program, where the θ and the
    input Jacobians apart are two of about the same size."""
    TRACES["jacobian"] += 1
    p = theta.size

    def twice(z):
        offsets = which[:, None] * z[None, p:]
        r = fn(z[:p], eqx.tree_at(lambda a: a.input_offsets, args, offsets))
        return r, r

    J, r = jax.jacfwd(twice, has_aux=True)(jnp.concatenate([theta, jnp.zeros(3, theta.dtype)]))
    return r, J[:, :p], J[:, p:]


# Traced callback-free (its callers check for non-finite entries) and stored once traced, so
# that a later validate of the same structure loads it instead of tracing it again.
residuals_and_jacobians = StoredProgram(
    _residuals_and_jacobians, "residuals_and_jacobians", callback_free=True
)


def residuals_with_discrepancy(theta_aug, args: FitArgs):
    """The residuals of the joint maximum-likelihood fit of θ and the discrepancies:
    ``theta_aug`` = [θ, t_k for each kind of ``problem.kinds()``], τ_k = s_k |sinh t_k| with
    s_k the kind's median error (``tau_scale``). Returns r(θ; τ) (data, priors), then one
    signed ρ_i = ±√ln(1 + τ_k²/σ_i²) per datum, so that Σ r² + Σ ρ² = −2 ln L + const with
    σ_tot² = σ² + τ_k²: least squares on these residuals is maximum likelihood. Where τ ≫ s,
    t is ln τ, as well scaled as the other parameters; unlike ln τ, t has a finite optimum,
    t = 0, where the likelihood's is at τ = 0."""
    problem = args.problem
    p = len(problem.par.free)
    idx = jnp.asarray([KINDS.index(k) for k in problem.kinds()])
    unit = args.tau_scale[idx] * args.tau_free[idx]
    signed = jnp.zeros(len(KINDS)).at[idx].set(jnp.sinh(theta_aug[p:]) * unit)
    r = residuals(theta_aug[:p], eqx.tree_at(lambda a: a.tau, args, jnp.abs(signed)))
    rho = []
    for c in problem.conditions:
        for rows in c.obs.rows:
            z = signed[KINDS.index(rows.name)] / jnp.asarray(rows.sigma)
            q = z**2
            small = q < 1e-12
            safe = jnp.where(small, 1.0, q)
            # √(ln(1 + q)/q), smooth through q = 0, where it is 1 - q/4.
            rho_k = z * jnp.where(small, 1.0 - q / 4.0, jnp.sqrt(jnp.log1p(safe) / safe))
            rho.append(_weighted(rho_k, c.weight))
    return jnp.concatenate([r, *rho])
