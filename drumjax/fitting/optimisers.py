"""The optimisers of a fit, as objects: Levenberg-Marquardt (the default), L-BFGS and Adam,
all through optimistix (``optx.LevenbergMarquardt``, ``optx.minimise`` with ``optx.LBFGS`` and
``optx.OptaxMinimiser``).

Levenberg-Marquardt is driven step by step from Python, each step one compiled function of
(θ, solver state, args) whose model Jacobian is materialised once by a vmapped forward pass;
the minimisers run as one compiled loop of (θ₀, args). Either way a new data set, start point
or error-model update of the same problem structure reuses the compilation.
"""

from __future__ import annotations

import functools
import math
import sys
import time
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..compile_cache import StoredProgram, callback_free_checks
from ..errors import choice as registry_choice
from .objective import TRACES

__all__ = [
    "Optimizer",
    "LevenbergMarquardt",
    "LBFGS",
    "Adam",
    "OPTIMIZERS",
    "make_optimizer",
    "newton_decrement",
    "say",
]


def say(progress, label, msg):
    """One progress line on stderr, when ``progress``."""
    if progress:
        print(f"  [{label}] {msg}", file=sys.stderr, flush=True)


def _print_loss(step, chi2):
    if step % 50 == 0:
        print(
            f"    step {int(step):4d}  chi2 {float(chi2):.6g}  {time.strftime('%H:%M:%S')}",
            file=sys.stderr,
            flush=True,
        )


def _verbose_min(**kw):
    step = kw["num_steps"][1] if "num_steps" in kw else 0
    jax.debug.callback(_print_loss, step, 2.0 * kw["loss_this_step"][1])


def _dense_forward(fn, args):
    """``fn(·, args)`` whose JVP materialises ∂r/∂θ once, by one vmapped forward pass, and
    applies it as a matrix: LM's linearisation, its QR solve, its gradient (a transpose) and
    the final Jacobian then reuse that matrix, instead of each tracing the model's tangent
    (and, for the gradient, its transpose through the implicit solves) again."""

    @jax.custom_jvp
    def f(theta):
        return fn(theta, args)

    @f.defjvp
    def f_jvp(primals, tangents):
        (theta,), (dtheta,) = primals, tangents

        def both(t):
            r = fn(t, args)
            return r, r

        J, r = jax.jacfwd(both, has_aux=True)(theta)
        return r, J @ dtheta

    return f


class _NoAux(eqx.Module):
    """``fn(θ, args)`` as optimistix's solvers call it, (residuals, aux = None), with the model's
    Jacobian materialised once per step (:func:`_dense_forward`)."""

    fn: object = eqx.field(static=True)

    def __call__(self, theta, args):
        return _dense_forward(self.fn, args)(theta), None


_TAGS = frozenset()


class _Placeholder(eqx.Module):
    """Zeros of the residuals' shape, as a function of θ: a stand-in for the model when only
    the structure of the solver's state is wanted."""

    struct: jax.ShapeDtypeStruct = eqx.field(static=True)

    def __call__(self, theta, args):
        return jnp.zeros(self.struct.shape, self.struct.dtype) + 0.0 * jnp.sum(theta)


@eqx.filter_jit
def _lm_init(fn, theta0, args, solver, size=None):
    # ``size``, the residual vector's length where the error model knows it, spares tracing
    # the whole model once more for its shape (3 s of the main job, cold or warm).
    if size is None:
        f_struct = jax.eval_shape(fn, theta0, args)
    else:
        f_struct = jax.ShapeDtypeStruct((size,), jnp.result_type(theta0))
    # optimistix's init linearises its function only to learn the structure of the state.
    # Through _dense_forward every linearisation is one (n, p) matrix product, whatever the
    # model, so a stand-in with the residuals' shape gives the same state without tracing the
    # model's forward-mode Jacobian once more (4.5 of a cold fit's 25 s).
    state = solver.init(_NoAux(_Placeholder(f_struct)), theta0, args, {}, f_struct, None, _TAGS)
    # The steps return their state with strong types; so does the init, so that the first
    # step and the rest share one stored program (StoredProgram keys on weak types).
    return jax.tree.map(lambda x: x.astype(x.dtype) if eqx.is_array(x) else x, state)


def _lm_step_traced(fn, theta, state, args, solver):
    """One Levenberg-Marquardt step of optimistix's solver, then its termination test on the
    step's start point (as ``optx.least_squares`` runs them), the accepted point's χ², whether
    this step was accepted, and the Jacobian and residuals there."""
    TRACES["lm"] += 1
    g = _NoAux(fn)
    new, state, _ = solver.step(g, theta, args, {}, state, _TAGS)
    done, result = solver.terminate(g, theta, args, {}, state, _TAGS)
    result = optx.RESULTS.where(jnp.all(jnp.isfinite(theta)), result, optx.RESULTS.nonfinite)
    f_info = state.f_info
    chi2 = jnp.sum(f_info.residual**2)
    accepted = state.num_steps_since_acceptance == 0
    return new, state, done, result, chi2, accepted, f_info.jac.as_matrix(), f_info.residual


# Stored once traced: a later process with the same structure loads the step instead of
# tracing the model's Jacobian through the implicit solves again (the main job: 9 s).
_lm_step = StoredProgram(
    _lm_step_traced,
    "lm_step",
    outputs=(1, 2, None, optx.RESULTS.successful, None, None, None, None),
    callback_free=True,
)


#: Levenberg-Marquardt stops as converged where Σ r² (χ², or −2 ln L + const) has fallen by
#: no more than STALL_FALL over the last STALL_STEPS steps while a full Gauss-Newton step
#: predicts a fall of at most DECREMENT_WARN: the optimum then lies within about 0.1 standard
#: errors along every direction, and further steps only crawl along the kinks of a piecewise
#: smooth objective (docs/fitting.md).
STALL_STEPS = 10
STALL_FALL = 0.01


#: An accepted Levenberg-Marquardt point whose Gauss-Newton decrement is at most this is the
#: optimum: a full Gauss-Newton step would lower Σ r² by less than the objective resolves (θ
#: within about 1e-5 standard errors), so the steps after it only trade round-off, which the
#: Cauchy test on θ (rtol 1e-8) can take many steps to see.
DECREMENT_ROUNDOFF = 1e-10


class _Stop(NamedTuple):
    """How an LM loop ended: the optimistix result, whether its Cauchy test passed, the fall
    of Σ r² over the last STALL_STEPS steps where it stopped as stalled (else None), the
    decrement where it stopped at round-off (else None), and whether ``watch`` ended it."""

    result: object
    done: bool
    stalled: float | None
    roundoff: float | None = None
    watched: bool = False


def _lm_run(fn, theta0, args, solver, max_steps, progress, watch=None, size=None):
    """optimistix's Levenberg-Marquardt driven step by step from Python: each step is one
    compiled call (without host callbacks, so the compilation cache can store it), and the
    progress line is printed between them. ``watch(θ, r)``, asked at each accepted point
    within a Gauss-Newton decrement of DECREMENT_WARN, ends the run where it returns True.
    Returns (θ, steps, J, r, :class:`_Stop`)."""
    with callback_free_checks():
        state = _lm_init(fn, theta0, args, solver, size)
    theta, steps, rejected = theta0, 0, 0
    result, done, stalled, roundoff, watched = optx.RESULTS.successful, False, None, None, False
    J = r = None
    history = []
    while steps < max_steps:
        # Traced (once) callback-free, whichever call traces it.
        theta, state, done, result, chi2, accepted, J, r = _lm_step(fn, theta, state, args, solver)
        steps += 1
        rejected += not bool(accepted)
        history.append(float(chi2))
        if progress and bool(accepted):
            print(
                f"    step {steps - 1:4d}  chi2 {float(chi2):.6g}  ({rejected} rejected so far)"
                f"  {time.strftime('%H:%M:%S')}",
                file=sys.stderr,
                flush=True,
            )
        if bool(done) or result != optx.RESULTS.successful:
            break
        if not bool(accepted):
            continue
        # J and r are those of the accepted point the next step would start from, which
        # is the θ that the solver returns once its search has settled; asked of them.
        dec = newton_decrement(J, r)
        if dec <= DECREMENT_ROUNDOFF:
            roundoff = dec
            break
        if watch is not None and dec <= DECREMENT_WARN and watch(theta, r):
            watched = True
            break
        if len(history) > STALL_STEPS:
            fall = history[-1 - STALL_STEPS] - history[-1]
            if fall <= STALL_FALL and dec <= DECREMENT_WARN:
                stalled = fall
                break
    if (
        result == optx.RESULTS.successful
        and not bool(done)
        and stalled is None
        and roundoff is None
        and not watched
    ):
        result = optx.RESULTS.nonlinear_max_steps_reached
    return theta, steps, J, r, _Stop(result, bool(done), stalled, roundoff, watched)


@eqx.filter_jit
def _min_solve(fn, theta0, args, solver, max_steps):
    TRACES["minimise"] += 1

    def loss(theta, args):
        return 0.5 * jnp.sum(fn(theta, args) ** 2)

    sol = optx.minimise(loss, solver, theta0, args=args, max_steps=max_steps, throw=False)
    return sol.value, sol.result, sol.stats["num_steps"]


@eqx.filter_jit
def _residuals(fn, theta, args):
    TRACES["residuals"] += 1
    return fn(theta, args)


@functools.lru_cache(maxsize=8)
def _adam(learning_rate):
    # One transformation object per learning rate: optax builds closures, and a new closure
    # would make the compiled minimiser a new function.
    import optax

    return optax.adam(learning_rate)


def _why(result, max_steps, method):
    if result == optx.RESULTS.successful:
        return True, f"converged ({method}: optimistix Cauchy test on θ and χ²)"
    if result == optx.RESULTS.nonlinear_max_steps_reached:
        return False, f"hit the iteration limit (max_steps = {max_steps})"
    return False, f"stopped: {optx.RESULTS[result]!s}"


#: A Levenberg-Marquardt run that reaches its step limit counts as converged if a full
#: Gauss-Newton step from there would lower Σ r² by no more than this (θ within about 0.01
#: standard errors of the optimum along every direction).
DECREMENT_TOL = 1e-4
#: A converged fit whose Gauss-Newton decrement is above this gets a warning.
DECREMENT_WARN = 1.0


def newton_decrement(J, r):
    """rᵀJ (JᵀJ)⁺ Jᵀr: the decrease of Σ r² that a full Gauss-Newton step predicts; inf where
    the Jacobian or the residuals are not finite (no step can be predicted there)."""
    J, r = np.asarray(J), np.asarray(r)
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(r))):
        return math.inf
    g = J.T @ r
    return float(g @ np.linalg.lstsq(J.T @ J, g, rcond=None)[0])


class Run(NamedTuple):
    """One optimiser run: θ at the stop, steps, model evaluations, whether it converged and
    why, and (LM only; None and NaN for the minimisers) the Jacobian and residuals of its last
    linearisation, at θ, with their Gauss-Newton decrement."""

    theta: np.ndarray
    steps: int
    evaluations: int
    converged: bool
    why: str
    jacobian: np.ndarray | None
    residuals: np.ndarray
    decrement: float = float("nan")


@dataclass(frozen=True)
class Optimizer:
    """How the fit's least-squares objective is minimised: ``run`` one optimisation of
    ``fn(θ, args)`` from θ₀ at fixed args, returning a :class:`Run`."""

    name: ClassVar[str]
    rtol: float = 1e-8
    atol: float = 1e-10

    def run(self, fn, args, theta0, max_steps, progress, watch=None, size=None) -> Run:
        """``watch(θ, r)``, where the optimiser supports it, may end the run early at an
        accepted point near the optimum (:func:`_lm_run`); the run is then not converged.
        ``size``: the length of ``fn``'s residual vector, where known (else it is traced)."""
        raise NotImplementedError


@dataclass(frozen=True)
class LevenbergMarquardt(Optimizer):
    """optimistix's Levenberg-Marquardt; its Jacobian comes from its own last step, so the
    covariance and the report need no second compiled function."""

    name: ClassVar[str] = "lm"

    def run(self, fn, args, theta0, max_steps, progress, watch=None, size=None):
        solver = optx.LevenbergMarquardt(rtol=self.rtol, atol=self.atol)
        th, steps, J, r, stop = _lm_run(fn, theta0, args, solver, max_steps, progress, watch, size)
        res = stop.result
        ok, why = _why(res, max_steps, "Levenberg-Marquardt")
        dec = newton_decrement(J, r)
        bad = ~np.all(np.isfinite(np.asarray(J)), axis=1) | ~np.isfinite(np.asarray(r))
        if bad.any():
            # The model is singular there (a layer that vanishes with an unbounded u_s at a
            # chord end has been seen): no answer, whatever the stopping test said.
            ok = False
            why = (
                f"stopped after {steps} steps at θ = {np.round(np.asarray(th), 4).tolist()}, where "
                f"{int(bad.sum())} residual row(s) {np.flatnonzero(bad)[:8].tolist()} have a "
                "non-finite value or gradient: the model is singular there"
            )
        if stop.stalled is not None:
            why = (
                f"converged (Levenberg-Marquardt: chi2 fell by {stop.stalled:.2g} <= "
                f"{STALL_FALL:g} over the last {STALL_STEPS} steps, Gauss-Newton decrement "
                f"{dec:.2g} <= {DECREMENT_WARN:g})"
            )
        if stop.roundoff is not None:
            why = (
                f"converged (Levenberg-Marquardt: Gauss-Newton decrement {dec:.2g} <= "
                f"{DECREMENT_ROUNDOFF:g}, the objective's round-off)"
            )
        if stop.watched:
            ok, why = False, "stopped by its watch near the optimum"
        if res == optx.RESULTS.nonlinear_max_steps_reached and dec <= DECREMENT_TOL:
            # The last steps fell below the objective's round-off (χ² resolves θ to about
            # 1e-8), where the per-residual Cauchy test cannot pass; the decrement says the
            # stop is the optimum all the same.
            ok, why = (
                True,
                (
                    f"converged (Levenberg-Marquardt: Gauss-Newton decrement {dec:.2g} <= "
                    f"{DECREMENT_TOL:g} at the step limit, where the Cauchy test is below the "
                    "objective's round-off)"
                ),
            )
        return Run(np.asarray(th), steps, steps + 1, ok, why, np.asarray(J), np.asarray(r), dec)


class _Minimiser(Optimizer):
    """A scalar minimiser of ½ Σ r², run as one compiled optimistix loop."""

    def solver(self, verbose):
        raise NotImplementedError

    def run(self, fn, args, theta0, max_steps, progress, watch=None, size=None):
        verbose = _verbose_min if progress else False
        th, res, steps = _min_solve(fn, theta0, args, self.solver(verbose), max_steps)
        ok, why = _why(res, max_steps, self.name)
        r = np.asarray(_residuals(fn, th, args))
        return Run(np.asarray(th), int(steps), int(steps) + 1, ok, why, None, r)


@dataclass(frozen=True)
class LBFGS(_Minimiser):
    """optimistix's L-BFGS."""

    name: ClassVar[str] = "lbfgs"

    def solver(self, verbose):
        return optx.LBFGS(rtol=self.rtol, atol=self.atol, verbose=verbose)


@dataclass(frozen=True)
class Adam(_Minimiser):
    """Adam (optax) through ``optx.OptaxMinimiser``, at ``learning_rate``."""

    name: ClassVar[str] = "adam"
    learning_rate: float = 0.02

    def solver(self, verbose):
        return optx.OptaxMinimiser(
            _adam(float(self.learning_rate)), self.rtol, self.atol, verbose=verbose
        )


#: The optimisers by their config name ([fit] optimizer).
OPTIMIZERS = {c.name: c for c in (LevenbergMarquardt, LBFGS, Adam)}


def make_optimizer(choice, rtol=1e-8, atol=1e-10, learning_rate=0.02) -> Optimizer:
    """An :class:`Optimizer` from its config name and tolerances (or ``choice`` itself)."""
    if isinstance(choice, Optimizer):
        return choice
    cls = registry_choice(OPTIMIZERS, choice, "optimizer")
    if cls is Adam:
        return Adam(rtol, atol, learning_rate)
    return cls(rtol, atol)
