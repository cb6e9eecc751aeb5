"""The part of a fit's misfit that every fitted condition shares, carried to a new condition.

A fit's residuals e = model − data are not white: at each fitted drum the model misses the same
way at the same place of the bed (the rows under the interface move faster than the rigid
passive region the model gives them, the deepest concentration cells hold fines the model
segregates out, u_s is low towards the chord ends). Taken as a Gaussian process over the
position in the bed in its own coordinates, s = x/2L and η = y/H_w (those a kind's rows carry),
squared-exponential of length ℓ_k and amplitude A_k, observed at the fitted rows with their
errors σ_tot (σ and the iid discrepancy τ), the shared misfit has a posterior mean μ and sd at
any position of any drum. A prediction is then model − μ, with the posterior sd added to its
band: the modular form of Kennedy & O'Hagan's model discrepancy (the fit's θ is not moved by
it). ℓ_k and A_k maximise the marginal likelihood of the kind's fitted residuals (A_k = 0, no
shared misfit, is a candidate). Plain numpy: nothing here is differentiated. Rows of one kind
make one dense covariance (hundreds of rows on the shipped fits).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = [
    "COORDINATES",
    "KindMisfit",
    "SharedDiscrepancy",
    "residual_rows",
    "read_shared",
]

#: The bed coordinates a kind's shared misfit may depend on (those its rows give, not NaN).
COORDINATES = ("x_over_2L", "y_over_Hw")
#: Kernel lengths tried, in units of s and η.
LENGTHS = tuple(np.geomspace(0.05, 2.0, 14).tolist())
#: Amplitudes tried, in units of the kind's median σ_tot (0 included: no shared misfit).
AMPLITUDES = (0.0, *np.geomspace(0.03, 10.0, 24).tolist())
#: Relative jitter on the kernel's diagonal, for rows at one position.
JITTER = 1e-9
#: Rows of one kind beyond which ℓ and A are chosen on an evenly spaced subset of this many
#: (the grid costs a factor of the rows' covariance per point); the posterior uses every row.
GRID_ROWS = 400


def _kernel(a, b, length):
    d2 = np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
    return np.exp(-0.5 * d2 / length**2)


@dataclass(frozen=True)
class KindMisfit:
    """The shared misfit of one observation kind: the fitted rows' positions ``points`` (n, d)
    in ``coordinates``, residuals ``residual`` (model − data, the kind's SI unit) and errors
    ``noise`` (σ_tot), and the kernel's ``length`` (-) and ``amplitude`` (the kind's unit)."""

    coordinates: tuple
    points: np.ndarray
    residual: np.ndarray
    noise: np.ndarray
    length: float
    amplitude: float
    log_likelihood: float

    def _factor(self):
        K = self.amplitude**2 * _kernel(self.points, self.points, self.length)
        K[np.diag_indices_from(K)] += self.noise**2 + JITTER * self.amplitude**2
        return np.linalg.cholesky(K)

    def mean_sd(self, points):
        """(μ, sd) of the shared misfit at ``points`` (m, d): the posterior of the process
        given the fitted rows (the kind's unit)."""
        points = np.atleast_2d(np.asarray(points, float))
        if self.amplitude == 0.0 or self.points.shape[0] == 0:
            return np.zeros(len(points)), np.zeros(len(points))
        L = self._factor()
        ks = self.amplitude**2 * _kernel(points, self.points, self.length)
        alpha = np.linalg.solve(L.T, np.linalg.solve(L, self.residual))
        w = np.linalg.solve(L, ks.T)
        var = self.amplitude**2 - np.sum(w**2, axis=0)
        return ks @ alpha, np.sqrt(np.clip(var, 0.0, None))

    def to_dict(self) -> dict:
        return {
            "coordinates": list(self.coordinates),
            "length": self.length,
            "amplitude": self.amplitude,
            "log_likelihood": self.log_likelihood,
            "rows": {
                **{c: self.points[:, i].tolist() for i, c in enumerate(self.coordinates)},
                "residual": self.residual.tolist(),
                "sigma_total": self.noise.tolist(),
            },
        }


def _log_likelihoods(base, e, noise, amplitudes):
    """The marginal log-likelihood of residuals ``e`` for each amplitude A of ``amplitudes``,
    covariance A² ``base`` + diag(noise²) (up to a constant). One batched Cholesky factor of
    the bordered matrix [[K, e], [eᵀ, c]] per A gives both terms: its last row is (L⁻¹e)ᵀ
    and √(c − eᵀK⁻¹e), with c above Σ e²/noise² ≥ eᵀK⁻¹e, so it stays positive definite."""
    n = e.size
    c = float(np.sum((e / noise) ** 2)) * (1.0 + 1e-6) + 1.0
    a2 = np.asarray(amplitudes, float) ** 2
    M = np.empty((a2.size, n + 1, n + 1))
    M[:, :n, :n] = a2[:, None, None] * base[None]
    idx = np.arange(n)
    M[:, idx, idx] += noise**2 + JITTER * a2[:, None]
    M[:, :n, n] = M[:, n, :n] = e
    M[:, n, n] = c
    L = np.linalg.cholesky(M)
    quad = c - L[:, n, n] ** 2
    logdet = np.sum(np.log(L[:, idx, idx]), axis=1)
    return -0.5 * quad - logdet


def _fit_kind(points, e, noise, coordinates) -> KindMisfit:
    """ℓ and A of one kind by maximum marginal likelihood over :data:`LENGTHS` ×
    :data:`AMPLITUDES` (the latter times the kind's median σ_tot), on at most
    :data:`GRID_ROWS` of its rows."""
    amps = np.asarray(AMPLITUDES) * float(np.median(noise))
    sub = np.unique(np.linspace(0, e.size - 1, min(e.size, GRID_ROWS)).round().astype(int))
    best = (-np.inf, LENGTHS[0], 0.0)
    for length in LENGTHS:
        base = _kernel(points[sub], points[sub], length)
        ll = _log_likelihoods(base, e[sub], noise[sub], amps)
        i = int(np.argmax(ll))
        if ll[i] > best[0]:
            best = (float(ll[i]), length, float(amps[i]))
    ll, length, amp = best
    return KindMisfit(tuple(coordinates), points, e, noise, float(length), float(amp), ll)


def _positions(rows, mask):
    """The coordinates of :data:`COORDINATES` that the masked rows all give, and the points."""
    names = [c for c in COORDINATES if c in rows and np.all(np.isfinite(np.asarray(rows[c])[mask]))]
    # A kind placed nowhere in the bed shares one offset: a process with no coordinates.
    cols = [np.asarray(rows[c], float)[mask] for c in names]
    return names, np.stack(cols, axis=1) if cols else np.zeros((int(np.sum(mask)), 0))


@dataclass(frozen=True)
class SharedDiscrepancy:
    """The shared misfit of each observation kind of a fit (:class:`KindMisfit` by kind)."""

    kinds: dict

    @classmethod
    def fit(cls, rows) -> SharedDiscrepancy:
        """Fit each kind's process to the fitted rows ``rows`` (:func:`residual_rows`)."""
        kinds = np.asarray(rows["kind"]).astype(str)
        out = {}
        for kind in sorted(set(kinds.tolist())):
            m = kinds == kind
            names, pts = _positions(rows, m)
            e = np.asarray(rows["residual"], float)[m]
            noise = np.asarray(rows["sigma_total"], float)[m]
            out[kind] = _fit_kind(pts, e, noise, names)
        return cls(out)

    def at(self, kind: str, rows, mask=None):
        """(μ, sd) of ``kind``'s shared misfit at ``rows`` (a mapping of position columns, as
        :data:`COORDINATES`; ``mask`` picks rows): zeros for a kind the fit has none of."""
        n = len(np.asarray(next(iter(rows.values()))))
        mask = np.ones(n, bool) if mask is None else np.asarray(mask, bool)
        k = self.kinds.get(kind)
        if k is None:
            return np.zeros(int(mask.sum())), np.zeros(int(mask.sum()))
        missing = [c for c in k.coordinates if c not in rows]
        present = [c for c in k.coordinates if c in rows]
        cols = [np.asarray(rows[c], float)[mask] for c in present]
        bad = [c for c, v in zip(present, cols, strict=True) if not np.all(np.isfinite(v))]
        if missing or bad:
            raise InputError(
                f"the shared {kind} misfit depends on {', '.join(k.coordinates)}, but the "
                f"positions it is asked at lack {', '.join(missing + bad)} (or it is not finite)"
            )
        pts = np.stack(cols, axis=1) if cols else np.zeros((int(mask.sum()), 0))
        return k.mean_sd(pts)

    def to_dict(self) -> dict:
        return {
            "kernel": "squared exponential in the bed coordinates, its length and amplitude "
            "by maximum marginal likelihood of the fitted rows' residuals (model - data), "
            "with their sigma_total as noise",
            "rule": "expected measurement = model - mu; sd_shared added to the band in "
            "quadrature (mu, sd_shared: the process' posterior at the predicted position)",
            "kinds": {k: v.to_dict() for k, v in self.kinds.items()},
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "<params>") -> SharedDiscrepancy:
        try:
            out = {}
            for kind, k in d["kinds"].items():
                coords = tuple(str(c) for c in k["coordinates"])
                rows = k["rows"]
                e = np.asarray(rows["residual"], float)
                cols = [np.asarray(rows[c], float) for c in coords]
                pts = np.stack(cols, axis=1) if cols else np.zeros((e.size, 0))
                noise = np.asarray(rows["sigma_total"], float)
                length, amp = float(k["length"]), float(k["amplitude"])
                if not (pts.shape[0] == e.size == noise.size):
                    raise ValueError(f"{kind}: rows of unequal length")
                if not (length > 0 and amp >= 0 and np.all(noise > 0)):
                    raise ValueError(
                        f"{kind}: length {length!r}, amplitude {amp!r} or a sigma_total ≤ 0"
                    )
                ll = float(k.get("log_likelihood", 0.0))
                out[str(kind)] = KindMisfit(coords, pts, e, noise, length, amp, ll)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(
                f"{source}: shared_discrepancy is not a shared misfit ({exc!r})"
            ) from None
        return cls(out)


def read_shared(rec: dict) -> SharedDiscrepancy | None:
    """The shared misfit a params.json ``rec`` records, or None (a fit without one)."""
    d = rec.get("shared_discrepancy")
    return None if d is None else SharedDiscrepancy.from_dict(d, str(rec.get("_path", "<params>")))


def residual_rows(problem, result) -> dict:
    """The rows the fit saw (conditions of non-zero weight): kind, x_over_2L, y_over_Hw (in
    each condition's measured geometry), residual = model − data (SI) and σ_tot."""
    from .diagnostics import sigma_total

    s_tot = sigma_total(result, problem.sigmas())
    r = np.asarray(result.residuals)[: s_tot.size]
    cols = {k: [] for k in ("kind", *COORDINATES, "residual", "sigma_total")}
    i = 0
    for c in problem.conditions:
        n = c.obs.count()
        if c.fitted:
            rc = c.obs.row_columns(c.base.geometry)
            w = float(np.asarray(c.weight))
            cols["kind"].append(rc["kind"])
            for k in COORDINATES:
                cols[k].append(np.asarray(rc[k], float))
            cols["residual"].append(r[i : i + n] * s_tot[i : i + n] / w)
            cols["sigma_total"].append(s_tot[i : i + n])
        i += n
    return {
        k: (np.concatenate(v) if v else np.zeros(0, str if k == "kind" else float))
        for k, v in cols.items()
    }
