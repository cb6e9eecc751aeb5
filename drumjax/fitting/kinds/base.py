"""What an observation kind is: its rows as named arrays, how it is read from its table, how
the model is observed at its rows, and how it is reported; and the registry that orders the
kinds (a kind's index there is its index in the discrepancy vector τ)."""

from __future__ import annotations

import abc
from collections.abc import Iterator
from contextlib import contextmanager
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ...errors import InputError
from ...tables import Table
from ..sampling import is_unturned

__all__ = [
    "ObservationKind",
    "ObservationContext",
    "ObservationError",
    "KindRegistry",
    "KINDS",
    "register_kind",
    "default_sigma",
    "DepthBins",
    "CellBins",
    "column",
]


#: How a kind is observed without bins.
POINT_LABEL = "point values at the bin centres"


class ObservationError(InputError):
    """A profile table is missing, empty, or has the wrong columns or units."""


class DepthBins(eqx.Module):
    """Bins of a velocity table (m): the x band and depth range each row averages over, and the
    small tracers' share of its tracking time."""

    x_lo: np.ndarray
    x_hi: np.ndarray
    y_lo: np.ndarray
    y_hi: np.ndarray
    small_fraction: np.ndarray

    def astuple(self) -> tuple:
        return (self.x_lo, self.x_hi, self.y_lo, self.y_hi, self.small_fraction)


class CellBins(eqx.Module):
    """Cells of a concentration table: edges in x/2L and y/H_w (dimensionless)."""

    s_lo: np.ndarray
    s_hi: np.ndarray
    eta_lo: np.ndarray
    eta_hi: np.ndarray

    def astuple(self) -> tuple:
        return (self.s_lo, self.s_hi, self.eta_lo, self.eta_hi)


def bins_tuple(bins) -> tuple:
    """A kind's bins as the sampling takes them: their arrays in order, () for none."""
    return () if bins is None else bins.astuple()


class ObservationKind(eqx.Module):
    """One kind of measured profile: its rows (``value`` and ``sigma`` and the coordinates the
    subclass names, SI, as pytree leaves) and everything drumjax does with that kind.

    A subclass sets the class constants, implements :meth:`from_table`, :meth:`predict` and
    :meth:`positions`, and is registered with :func:`register_kind`; nothing else in the fit,
    the report or validate names it."""

    name: ClassVar[str]  # the key in configs, params.json and the output tables
    unit: ClassVar[str]  # SI unit of value and sigma ("1" for a pure number)
    display: ClassVar[str]  # what the report calls it
    table: ClassVar[Table | None] = None  # the analysis table it is read from
    needs_solve: ClassVar[bool] = False  # observed through the steady segregation solve
    # The direction in which a correlated discrepancy runs: "depth" (each station's profile,
    # rows grouped by x/2L and ordered by depth) or "chord" (a condition's rows ordered by x).
    correlated_along: ClassVar[str] = "chord"
    # The range a measured value lies in (a fraction, a depth), where an expected value that a
    # shared misfit moved is held; None: unbounded.
    value_range: ClassVar[tuple | None] = None

    # Every subclass has fields ``value`` and ``sigma`` (its rows' data and errors, SI); they
    # are not declared here, so that a subclass's own field order is its constructor's.

    def __check_init__(self):
        for f in ("value", "sigma"):
            if not hasattr(self, f):
                raise TypeError(f"observation kind {type(self).__name__} has no field {f!r}")

    @property
    def n(self) -> int:
        return int(np.shape(self.value)[0])

    @classmethod
    @abc.abstractmethod
    def from_table(cls, table, *, species: str = "all", delta_sys: bool = True):
        """The kind's rows from its analysis table (a dict or DataFrame of columns); rows with
        a missing value are dropped, missing errors get the kind's default."""

    @abc.abstractmethod
    def predict(self, ctx: ObservationContext):
        """The model's values at the rows, observed as the data were (traced)."""

    @abc.abstractmethod
    def positions(self, geometry) -> dict:
        """Numpy columns x_m, y_m, x_over_2L, y_over_Hw of the rows (NaN where a coordinate
        does not apply), for the prediction tables."""

    def depth_bins(self) -> tuple:
        """The rows' (x_lo, x_hi, y_lo, y_hi, small fraction) for a batched depth average of
        u, or () where the kind is not a velocity averaged over bins."""
        return ()

    def layer_positions(self):
        """The chord positions (m) at which :meth:`predict` reads the flow's layer
        (``FlowModel.layer``) through :meth:`ObservationContext.layer_at`, or None."""
        return None

    def fit_figure(self, table, model, condition):
        """(file stem, figure) of these rows measured and fitted, from the fit's prediction
        table's rows of this kind (``table``, a DataFrame) and the fitted ``model`` of
        ``condition``; None where the kind has no figure of its own."""
        return None

    def sampling_label(self, sampling) -> str | None:
        """How ``sampling`` observes the model at these rows, or None where it plays no part."""
        return None

    @classmethod
    def metrics(cls, rows: dict, mask, Jp, cov) -> dict:
        """Kind-specific prediction metrics for validate, from its rows (``mask`` selects this
        kind's rows of the columns in ``rows``; ``Jp`` the predictions' Jacobian, ``cov`` Σ_θ)."""
        return {}


class ObservationContext:
    """What the observation operators of one condition read in one model evaluation: the
    model, the condition's observations, the repose-angle offset, how δ is read and the model
    sampled, and the steady solve, evaluated once and shared by every kind that needs it."""

    def __init__(self, model, obs, options, offset, delta_rule, sampling, solution=None):
        self.model, self.obs, self.options = model, obs, options
        self.offset, self.delta_rule, self.sampling = offset, delta_rule, sampling
        self._solution = solution
        self._binned = None
        self._layers = None
        self.solve_ok = jnp.asarray(True)

    def _binned_members(self):
        return [r for r in self.obs.rows if self.sampling.reads(r.depth_bins())]

    def _joined_bins(self):
        parts = [r.depth_bins() for r in self._binned_members()]
        if not parts:
            return None
        return tuple(
            jnp.concatenate([jnp.asarray(p[i]) for p in parts]) for i in range(len(parts[0]))
        )

    def layer_at(self, key):
        """The flow's layer read for ``key`` (a kind's name, or ``"bins"`` for the bin
        averages), from one read at every position the condition's kinds ask for: each read
        copies the rheology's roots into the compiled program. None where ``key`` asked for
        none."""
        if self._layers is None:
            wanted = {}
            joined = self._joined_bins()
            if (
                joined is not None
                and is_unturned(self.offset)
                and hasattr(self.sampling, "layer_positions")
            ):
                wanted["bins"] = self.sampling.layer_positions(joined)
            for r in self.obs.rows:
                x = r.layer_positions()
                if x is not None:
                    wanted[r.name] = jnp.ravel(jnp.asarray(x, float))
            self._layers = {}
            if wanted:
                read = self.model.flow.layers(*wanted.values())
                self._layers = dict(zip(wanted, read, strict=True))
        return self._layers.get(key)

    def steady(self):
        """The steady solve of Eq. 1 for the condition's model (solved on first use)."""
        import optimistix as optx

        from ...segregation import solve_steady

        if self._solution is None:
            self._solution = solve_steady(self.model, self.options, throw=False)
        self.solve_ok = self._solution.result == optx.RESULTS.successful
        return self._solution

    def depth_average(self, rows: ObservationKind):
        """``rows``' bin averages of u, from one batch of flow evaluations shared by every kind
        of the condition that the sampling averages over bins (each batch is a copy of the flow
        in the compiled objective)."""
        if self._binned is None:
            members = self._binned_members()
            vals = self.sampling.depth_average(
                self.model,
                self._joined_bins(),
                self.offset,
                self.obs.location_noise,
                layer=self.layer_at("bins"),
            )
            stops = np.cumsum([r.n for r in members])[:-1]
            self._binned = dict(zip([r.name for r in members], jnp.split(vals, stops), strict=True))
        return self._binned[rows.name]


class KindRegistry:
    """The observation kinds, in the order of the residuals and of τ."""

    def __init__(self):
        self._kinds: dict[str, type[ObservationKind]] = {}

    def register(self, cls):
        """Register a kind class (a decorator); its place is after those already there."""
        if not (isinstance(cls, type) and issubclass(cls, ObservationKind)):
            raise TypeError(f"{cls!r} is not an ObservationKind")
        if cls.name in self._kinds and self._kinds[cls.name] is not cls:
            raise ValueError(f"an observation kind named {cls.name!r} is already registered")
        self._kinds[cls.name] = cls
        return cls

    def unregister(self, name: str):
        self._kinds.pop(name, None)

    @contextmanager
    def registered(self, cls):
        """``cls`` registered for the duration of a ``with`` block (for a kind defined in a
        notebook or a test)."""
        self.register(cls)
        try:
            yield cls
        finally:
            self.unregister(cls.name)

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._kinds))

    def __len__(self) -> int:
        return len(self._kinds)

    def __contains__(self, name) -> bool:
        return name in self._kinds

    def __getitem__(self, name: str) -> type[ObservationKind]:
        return self._kinds[name]

    def index(self, name: str) -> int:
        return list(self._kinds).index(name)

    def names(self) -> tuple[str, ...]:
        return tuple(self._kinds)

    def units(self) -> dict[str, str]:
        return {k: c.unit for k, c in self._kinds.items()}

    def with_tables(self) -> dict[str, type[ObservationKind]]:
        """The kinds read from an analysis table, by name."""
        return {k: c for k, c in self._kinds.items() if c.table is not None}


KINDS = KindRegistry()
register_kind = KINDS.register


def default_sigma(value, err, rel=0.05, floor=1e-4):
    """Given errors where finite and positive; else rel·|value|, never below ``floor``."""
    value = np.asarray(value, float)
    err = np.asarray(err, float) if err is not None else np.full(value.shape, np.nan)
    out = np.where(np.isfinite(err) & (err > 0), err, rel * np.abs(value))
    return np.maximum(out, floor)


def column(table, schema: Table, name: str, default=None):
    """Column ``name`` of ``table`` (checked against the schema) as floats; where the table
    lacks it, ``default`` in every row (None: None)."""
    name = schema.col(name)
    if name in table:
        return np.asarray(table[name], float)
    if default is None:
        return None
    return np.full(len(table[next(iter(table))]), default, dtype=float)


#: A pooled row's share of small-tracer time where the table does not give it.
SMALL_FRACTION_DEFAULT = 0.5


def read_bins(table, schema: Table, edge_columns, rows, small=None):
    """The rows' bin edges (with, for velocities, the small tracers' time fraction), or ()
    for a table without all of the edge columns."""
    cols = schema.cols(*edge_columns)
    if not all(c in table for c in cols):
        return ()
    edges = []
    for c in cols:
        try:
            edges.append(np.asarray(table[c], float)[rows])
        except (TypeError, ValueError):
            raise ObservationError(
                f"{schema.file}: column {c!r} holds values that are not numbers"
            ) from None
    lo, hi = edges[::2], edges[1::2]
    bad = ~np.all([np.isfinite(a) for a in edges], axis=0)
    bad |= np.any([h <= a for a, h in zip(lo, hi, strict=True)], axis=0)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        line = int(np.flatnonzero(rows)[k]) + 2
        raise ObservationError(
            f"{schema.file}: line {line}: bin edges {', '.join(cols)} = "
            f"{', '.join(f'{a[k]:g}' for a in edges)}: need finite edges with lo < hi"
        )
    if small is None:
        return tuple(edges)
    f = np.asarray(small, float)
    return (*edges, np.where(np.isfinite(f), np.clip(f, 0.0, 1.0), SMALL_FRACTION_DEFAULT))


def small_fraction(table, schema: Table, rows, species):
    """The rows' small-tracer time fraction: 1 or 0 for one species' rows, else the table's."""
    if species == "small":
        return np.ones(int(np.sum(rows)))
    if species == "large":
        return np.zeros(int(np.sum(rows)))
    return column(table, schema, "small_fraction", np.nan)[rows]


def chord_positions(geometry, x, y=None):
    """x_m, y_m, x_over_2L, y_over_Hw of points at chord position x and depth y (m)."""
    L = float(geometry.half_chord)
    x = np.asarray(x, float)
    nan = np.full(x.shape, np.nan)
    if y is None:
        return {"x_m": x, "y_m": nan, "x_over_2L": x / (2 * L), "y_over_Hw": nan}
    y = np.asarray(y, float)
    return {
        "x_m": x,
        "y_m": y,
        "x_over_2L": x / (2 * L),
        "y_over_Hw": y / np.asarray(geometry.bed_depth(x)),
    }
