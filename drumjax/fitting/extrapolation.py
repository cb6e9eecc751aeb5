"""A model discrepancy that grows as a prediction leaves the conditions a fit saw.

A drum condition is a point in the dimensionless groups that carry a calibration (:data:`GROUPS`:
ln Fr with Fr = ω²R/g, the fill over 0.1, ln(R/d) with d the mixture's volume-mean diameter,
ln(d_L/d_S)). The model's error that a fit cannot see at its own conditions is taken as a
Gaussian process over these points, squared-exponential of length ℓ, conditioned on the fitted
conditions (where the fit's τ already holds the misfit); its variance at a condition c is
v(c) = 1 − k*ᵀ K⁻¹ k*: 0 at a fitted condition, smaller between fitted conditions than beyond
them, 1 far from all. It widens the model part of a band (parameters, inputs, τ; not a datum's
σ) to sd_model √(1 + a_k² v), proportional, because the held-out misfit scales with the band
(concentration's floor cells, with their small bands, are not missed by more). The amplitude
a_k of each observation kind and the shared ℓ are fitted by maximum likelihood to
cross-validation's held-out rows, each fold's v taken from its own training conditions: the
left-out folds are the evidence.

The held-out misfit is heavier-tailed than a Gaussian of that sd: rows are missed by a scale
that differs from fold to fold and down the bed, a scale mixture. So each kind with enough rows
also gets tails: its rows standardised by the widened sd, r/s, are fitted by maximum likelihood
with c·t_ν (Student's t of ν degrees of freedom, scale c; ν = ∞ and c = 1 is the Gaussian), and
the band's claims are the central 68.27 % and 95.45 % intervals of that law, ±s c t_ν⁻¹(Φ(1))
and ±s c t_ν⁻¹(Φ(2)), the "1 sd" and "2 sd" a reader takes an error bar for. Plain numpy:
nothing here is differentiated.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from ..errors import InputError
from ..geometry import froude_number
from ..rheology import mixture_diameter

__all__ = [
    "GROUPS",
    "FILL_SCALE",
    "ExtrapolationDiscrepancy",
    "group_coordinates",
    "model_coordinates",
    "fitted_coordinates",
    "posterior_variance",
    "calibrate",
    "nested_calibrations",
    "nested_sd",
    "fit_tails",
    "interval_half_widths",
    "read_extrapolation",
]

#: The coordinates of a condition, in the order :func:`group_coordinates` returns them.
GROUPS = ("ln_froude", "fill_over_0p1", "ln_radius_over_d", "ln_size_ratio")
#: A change of fill by 0.1 counts as one unit, as a factor e in Fr, R/d or d_L/d_S does.
FILL_SCALE = 0.1
#: The kernel lengths the likelihood is profiled over (in the units above). Beyond about 4 the
#: fitted conditions all lie within a small fraction of ℓ, and only a_k²/ℓ² is identified.
LENGTHS = tuple(np.geomspace(0.2, 4.0, 27).tolist())
#: Held-out rows a kind needs before its tails are fitted; with fewer its band stays Gaussian.
MIN_TAIL_ROWS = 40
#: The degrees of freedom the tails are profiled over; past 300 a t is a Gaussian to < 0.3 %.
DOFS = tuple(np.geomspace(1.0, 300.0, 57).tolist())
#: The probability below +1 and +2 standard deviations of a normal variable, Φ(1) and Φ(2):
#: the central intervals the bands claim are 68.27 % and 95.45 %.
PROBABILITIES = {"68": 0.8413447460685429, "95": 0.9772498680518208}
#: Relative nugget of K: keeps the solve well posed for close conditions (v ≥ about 1e-6).
NUGGET = 1e-6


def group_coordinates(rpm, radius_m, fill, d_small_m, d_large_m, fines_fraction) -> np.ndarray:
    """The point (ln Fr, f/0.1, ln(R/d), ln(d_L/d_S)) of a drum condition (SI inputs, rpm in
    rev/min), Fr = ω²R/g and d = C_f d_S + (1 − C_f) d_L."""
    omega = float(rpm) * 2.0 * np.pi / 60.0
    d = float(mixture_diameter(float(d_small_m), float(d_large_m), float(fines_fraction)))
    return np.asarray(
        [
            np.log(froude_number(omega, float(radius_m))),
            float(fill) / FILL_SCALE,
            np.log(float(radius_m) / d),
            np.log(float(d_large_m) / float(d_small_m)),
        ]
    )


def model_coordinates(model) -> np.ndarray:
    """:func:`group_coordinates` of a :class:`~drumjax.model.DrumModel`."""
    geo, mat = model.geometry, model.material
    return group_coordinates(
        float(model.flow.omega) * 60.0 / (2.0 * np.pi),
        float(geo.radius),
        float(geo.fill),
        float(mat.d_small),
        float(mat.d_large),
        float(mat.fines_fraction),
    )


def _config_coordinates(cfg: dict) -> np.ndarray:
    d, m = cfg["drum"], cfg["material"]
    return group_coordinates(
        d["rpm"], d["radius_m"], d["fill"], m["d_small_m"], m["d_large_m"], m["fines_fraction"]
    )


def fitted_coordinates(rec: dict) -> tuple[list[str], np.ndarray]:
    """The names and points of the conditions a params.json ``rec`` was fitted on, from the
    config it records (a condition's own rpm, radius, fill and beads over the drum's; a
    validate fold's training conditions alone)."""
    from .config import _condition_cfg

    cfg = rec["config"]
    conds = (cfg.get("fit") or {}).get("conditions") or []
    fold = rec.get("validation_fold")
    if fold:
        conds = [c for c in conds if c["name"] in set(fold["trained_on"])]
    if not conds:
        return ["(the config's drum)"], _config_coordinates(cfg)[None, :]
    pts = [_config_coordinates(_condition_cfg(copy.deepcopy(cfg), c)) for c in conds]
    return [c["name"] for c in conds], np.asarray(pts)


def posterior_variance(points, fitted, length: float) -> np.ndarray:
    """v = 1 − k*ᵀ K⁻¹ k* (-) at ``points`` (m, 4) of a unit-variance squared-exponential
    process of length ``length`` observed without noise at ``fitted`` (n, 4)."""
    points = np.atleast_2d(np.asarray(points, float))
    fitted = np.atleast_2d(np.asarray(fitted, float))

    def kern(a, b):
        d2 = np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
        return np.exp(-0.5 * d2 / length**2)

    K = kern(fitted, fitted) + NUGGET * np.eye(len(fitted))
    ks = kern(points, fitted)
    L = np.linalg.cholesky(K)
    w = np.linalg.solve(L, ks.T)
    return np.clip(1.0 - np.sum(w**2, axis=0), 0.0, 1.0)


def _golden_max(f, a, b, iterations):
    """The midpoint of the bracket [a, b] after ``iterations`` golden-section steps towards a
    maximum of the unimodal ``f``."""
    g = (np.sqrt(5.0) - 1.0) / 2.0
    for _ in range(iterations):
        c, d = b - g * (b - a), a + g * (b - a)
        if f(c) >= f(d):
            b = d
        else:
            a = c
    return 0.5 * (a + b)


def _best_amplitude2(r2, sig2, m2, v):
    """The a² ≥ 0 that maximises Σ −½[ln s² + r²/s²], s² = σ² + m²(1 + a²v), and that
    maximum."""

    def ll(u):
        s = sig2 + m2 * (1.0 + u * v)
        return -0.5 * float(np.sum(np.log(s) + r2 / s))

    top = max(float(np.max(r2 / np.maximum(m2 * v, 1e-300))), 1e-6)
    grid = np.concatenate([[0.0], np.geomspace(top * 1e-8, top, 160)])
    sg = sig2[None, :] + m2[None, :] * (1.0 + grid[:, None] * v[None, :])
    vals = -0.5 * np.sum(np.log(sg) + r2[None, :] / sg, axis=1)
    i = int(np.argmax(vals))
    # Golden-section refinement inside the bracket the grid found.
    u = _golden_max(ll, grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)], 40)
    return (u, ll(u)) if ll(u) >= vals[i] else (float(grid[i]), float(vals[i]))


def _t_logpdf(z, dof):
    """ln of Student's t density of ``dof`` degrees of freedom (None: the standard normal)."""
    z = np.asarray(z, float)
    if dof is None:
        return -0.5 * z**2 - 0.5 * math.log(2.0 * math.pi)
    c = math.lgamma(0.5 * (dof + 1.0)) - math.lgamma(0.5 * dof) - 0.5 * math.log(dof * math.pi)
    return c - 0.5 * (dof + 1.0) * np.log1p(z**2 / dof)


def _best_log_scale(z, dof):
    """The ln c that maximises Σ ln[t_ν(z/c)/c], by golden section on [−4, 4], and that
    maximum."""

    def ll(lc):
        return float(np.sum(_t_logpdf(z * math.exp(-lc), dof)) - z.size * lc)

    u = _golden_max(ll, -4.0, 4.0, 80)
    return u, ll(u)


def fit_tails(z, min_rows: int = MIN_TAIL_ROWS) -> dict:
    """The scale c and degrees of freedom ν (None: Gaussian) of c·t_ν fitted by maximum
    likelihood to standardised held-out misfits ``z`` (-), ν profiled over :data:`DOFS` and ∞,
    rows taken as independent; the Gaussian (c = 1) where there are fewer than ``min_rows``."""
    z = np.asarray(z, float)
    z = z[np.isfinite(z)]
    gauss = float(np.sum(_t_logpdf(z, None)))
    if z.size < min_rows:
        return {"scale": 1.0, "dof": None, "n": int(z.size), "log_likelihood_gain": 0.0}
    best = (None, *_best_log_scale(z, None))
    for dof in DOFS:
        lc, ll = _best_log_scale(z, dof)
        if ll > best[2]:
            best = (dof, lc, ll)
    dof, lc, ll = best
    return {
        "scale": math.exp(lc),
        "dof": dof,
        "n": int(z.size),
        "log_likelihood_gain": ll - gauss,
    }


def _quantile(p: float, dof) -> float:
    """The p-quantile (p > 1/2) of Student's t with ``dof`` degrees of freedom (None: normal)."""
    if dof is None:
        # Exact for the two claims, so that a Gaussian kind's intervals are sd and 2 sd.
        exact = {PROBABILITIES["68"]: 1.0, PROBABILITIES["95"]: 2.0}
        return exact[p] if p in exact else NormalDist().inv_cdf(p)
    from .repose import t_quantile

    return t_quantile(p, float(dof))


@dataclass(frozen=True)
class ExtrapolationDiscrepancy:
    """The widening of a prediction's model band at condition c: sd_model² (1 + a_k² v(c)).
    ``length`` is the kernel's ℓ (units of :data:`GROUPS`), ``amplitude`` each kind's a_k (-),
    and ``evidence`` the folds it was fitted on (left-out condition, v, each kind's mean excess
    of r² over its band). ``tails`` holds each kind's law of r/sd (:func:`fit_tails`); a kind
    without one is Gaussian."""

    length: float
    amplitude: dict
    log_likelihood: float = 0.0
    profile: dict = field(default_factory=dict)
    evidence: list = field(default_factory=list)
    tails: dict = field(default_factory=dict)

    def variance(self, point, fitted) -> float:
        """v(c) (-) of the point ``point`` given the fitted conditions' points ``fitted``."""
        return float(posterior_variance(point, fitted, self.length)[0])

    def sd(self, kind: str, v, sd_model):
        """The extrapolation part a_k √v sd_model of ``kind``'s band, where the posterior
        variance is ``v`` and the band's model part (parameters, inputs, τ) is ``sd_model``."""
        a = float(self.amplitude.get(kind, 0.0))
        return a * np.sqrt(np.clip(v, 0.0, None)) * np.asarray(sd_model, float)

    def half_widths(self, kind: str, sd):
        """The half-widths (h68, h95) of the central 68.27 % and 95.45 % predictive intervals of
        ``kind`` whose widened band is ``sd`` (same units): sd c t_ν⁻¹(Φ(1)) and
        sd c t_ν⁻¹(Φ(2)); sd and 2 sd for a Gaussian kind."""
        sd = np.asarray(sd, float)
        t = self.tails.get(kind) or {"scale": 1.0, "dof": None}
        c, dof = float(t["scale"]), t["dof"]
        return tuple(c * _quantile(PROBABILITIES[k], dof) * sd for k in ("68", "95"))

    @property
    def length_at_bound(self) -> bool:
        """Whether the profiled ℓ is the shortest or longest length tried."""
        ls = self.profile.get("length") or LENGTHS
        return bool(np.isclose(self.length, min(ls)) or np.isclose(self.length, max(ls)))

    def to_dict(self) -> dict:
        return {
            "groups": list(GROUPS),
            "fill_scale": FILL_SCALE,
            "kernel": "squared exponential, conditioned on the fitted conditions (noise-free)",
            "length": self.length,
            "length_at_bound": self.length_at_bound,
            "amplitude": dict(self.amplitude),
            "log_likelihood": self.log_likelihood,
            "profile": self.profile,
            "evidence": self.evidence,
            "tails": self.tails,
            "rule": "sd_model_extrapolating = sd_model * sqrt(1 + amplitude[kind]^2 v), "
            "v = 1 - k*' K^-1 k* at the predicted condition given the fitted ones; sd_model "
            "holds the parameters, the inputs and the fit's tau, not a datum's sigma",
            "tails_rule": "(predicted - observed)/sd ~ scale * t(dof) per kind (dof null: "
            "normal); the 68.27 % and 95.45 % intervals are +-sd * scale * t_dof^-1(0.8413) "
            "and +-sd * scale * t_dof^-1(0.9772)",
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "<extrapolation>") -> ExtrapolationDiscrepancy:
        try:
            if list(d["groups"]) != list(GROUPS) or float(d["fill_scale"]) != FILL_SCALE:
                raise InputError(
                    f"{source}: groups {d['groups']} (fill scale {d['fill_scale']}) are not "
                    f"this drumjax's {list(GROUPS)} (fill scale {FILL_SCALE})"
                )
            length = float(d["length"])
            amp = {str(k): float(v) for k, v in d["amplitude"].items()}
            tails = {
                str(k): {
                    **t,
                    "scale": float(t["scale"]),
                    "dof": None if t["dof"] is None else float(t["dof"]),
                }
                for k, t in (d.get("tails") or {}).items()
            }
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(f"{source}: not an extrapolation calibration ({exc!r})") from None
        if not (np.isfinite(length) and length > 0):
            raise InputError(f"{source}: length = {length!r}: must be a positive number")
        bad = {k: v for k, v in amp.items() if not (np.isfinite(v) and v >= 0)}
        if bad:
            raise InputError(f"{source}: amplitude {bad}: must be finite and ≥ 0")
        for k, t in tails.items():
            if not (np.isfinite(t["scale"]) and t["scale"] > 0):
                raise InputError(f"{source}: tails.{k}.scale = {t['scale']!r}: must be > 0")
            if t["dof"] is not None and not (np.isfinite(t["dof"]) and t["dof"] >= 1.0):
                raise InputError(f"{source}: tails.{k}.dof = {t['dof']!r}: must be ≥ 1 or null")
        return cls(
            length,
            amp,
            float(d.get("log_likelihood", 0.0)),
            d.get("profile", {}),
            d.get("evidence", []),
            tails,
        )


def interval_half_widths(cal, kind: str | None, sd):
    """(h68, h95) of a band ``sd``: :meth:`ExtrapolationDiscrepancy.half_widths` of the
    calibration ``cal``, or sd and 2 sd without one."""
    if cal is None:
        sd = np.asarray(sd, float)
        return sd, 2.0 * sd
    return cal.half_widths(kind, sd)


def _rows(f, kind):
    m = np.asarray(f["kind"]) == kind
    return tuple(np.asarray(f[k], float)[m] for k in ("residual", "sigma", "sd_model"))


def calibrate(evidence, lengths=LENGTHS) -> ExtrapolationDiscrepancy:
    """Fit ℓ (shared) and a_k (per kind) by maximum likelihood to held-out rows.

    ``evidence`` holds one dict per fold: ``point`` (its left-out condition), ``training``
    (the points it was fitted on), and its rows' ``kind``, ``residual`` (predicted − observed),
    ``sigma`` (measurement sd) and ``sd_model`` (the band's other parts). Rows are taken as
    independent given their sds, r ~ N(0, σ² + sd_model² (1 + a_k² v)); a_k is profiled out
    for each ℓ on ``lengths``, and ℓ is picked by the profile summed over kinds. Then each
    kind's rows standardised by that sd give its tails (:func:`fit_tails`)."""
    if not evidence:
        raise ValueError("calibrate needs one or more folds of held-out rows")
    kinds = sorted({str(k) for f in evidence for k in f["kind"]})

    def pooled(length):
        v = [float(posterior_variance(f["point"], f["training"], length)[0]) for f in evidence]
        total, amp = 0.0, {}
        for kind in kinds:
            rows = [_rows(f, kind) for f in evidence]
            r, sig, m = (np.concatenate(c) for c in zip(*rows, strict=True))
            vv = np.concatenate([np.full(rk[0].size, vf) for rk, vf in zip(rows, v, strict=True)])
            u, ll = _best_amplitude2(r**2, sig**2, m**2, vv)
            amp[kind] = float(np.sqrt(u))
            total += ll
        return total, amp, v

    scores = [pooled(ell) for ell in lengths]
    i = int(np.argmax([s[0] for s in scores]))
    total, amp, v = scores[i]
    ev = []
    for f, vf in zip(evidence, v, strict=True):
        excess = {}
        for k in kinds:
            r, sig, m = _rows(f, k)
            if r.size:
                excess[k] = float(np.mean(r**2 - sig**2 - m**2) / np.mean(m**2))
        ev.append({"left_out": f.get("name"), "v": vf, "mean_excess_over_model_variance": excess})
    tails = {}
    for k in kinds:
        z = []
        for f, vf in zip(evidence, v, strict=True):
            r, sig, m = _rows(f, k)
            z.append(r / np.sqrt(sig**2 + m**2 * (1.0 + amp[k] ** 2 * vf)))
        tails[k] = fit_tails(np.concatenate(z))
    profile = {"length": list(lengths), "log_likelihood": [s[0] for s in scores]}
    return ExtrapolationDiscrepancy(float(lengths[i]), amp, float(total), profile, ev, tails)


def nested_calibrations(evidence, lengths=LENGTHS) -> list:
    """Per fold, the calibration on the other folds alone (None where there is no other
    fold), so that a fold's coverage is measured on rows its calibration did not see."""
    return [
        calibrate([g for j, g in enumerate(evidence) if j != i], lengths)
        if len(evidence) > 1
        else None
        for i in range(len(evidence))
    ]


def nested_sd(evidence, lengths=LENGTHS, calibrations=None) -> list[np.ndarray]:
    """Per fold, its rows' extrapolation part a_k √v sd_model from a calibration on the other
    folds alone (``calibrations``, from :func:`nested_calibrations` when not given; zeros
    where there is no other fold)."""
    if calibrations is None:
        calibrations = nested_calibrations(evidence, lengths)
    out = []
    for f, cal in zip(evidence, calibrations, strict=True):
        if cal is None:
            out.append(np.zeros(len(f["kind"])))
            continue
        v = cal.variance(f["point"], f["training"])
        kinds = np.asarray(f["kind"]).astype(str)
        m = np.asarray(f["sd_model"], float)
        out.append(np.asarray([cal.sd(k, v, mk) for k, mk in zip(kinds, m, strict=True)]))
    return out


def read_extrapolation(path) -> ExtrapolationDiscrepancy:
    """The calibration in an extrapolation.json written by ``drumjax validate``."""
    import json
    from pathlib import Path

    from ..errors import read_text

    text = read_text(Path(path), "extrapolation.json")
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(d, dict):
        raise InputError(f"{path}: not an extrapolation calibration (a {type(d).__name__})")
    return ExtrapolationDiscrepancy.from_dict(d, str(path))
