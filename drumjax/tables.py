"""The tables `drumjax analyse` writes and `drumjax fit` reads: one schema for both sides.

Each :class:`Table` names its file and its columns, with units (SI; the unit is in the column
name too, as ``u_m_s``). The analysis checks every table against it before writing, and the
fit reads columns only through :meth:`Table.col`, so a column renamed on one side fails on the
other. docs/data_formats.md describes the same columns for users.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "Column",
    "Table",
    "VELOCITY_PROFILES",
    "SURFACE_VELOCITY",
    "LAYER_DEPTHS",
    "CONCENTRATION_PROFILES",
    "regularised_concentration",
    "OCCUPANCY_LAB",
    "VELOCITY_FIELD",
    "DISPERSION",
    "MSD",
    "PROFILE_TABLES",
    "ANALYSIS_TABLES",
]


@dataclass(frozen=True)
class Column:
    """One column: its name, its unit ("1" for a pure number, "" for text) and what it holds."""

    name: str
    unit: str
    meaning: str


@dataclass(frozen=True)
class Table:
    """One table: its key, its file name, its columns in the order written, and which of them
    the fit requires (the others are optional there: errors, counts, bin edges). A profile
    table also names its ``row_key`` (the columns that name a row whatever the data: the
    config's stations and bins) and its ``value`` and ``error`` columns."""

    key: str
    file: str
    columns: tuple[Column, ...]
    required: tuple[str, ...] = ()
    row_key: tuple[str, ...] = ()
    value: str | None = None
    error: str | None = None

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    def col(self, name: str) -> str:
        """``name``, checked to be one of the table's columns (a reader's typo or a writer's
        rename fails here, not as a silently missing column)."""
        if name not in self.names:
            raise KeyError(f"{self.file} has no column {name!r} in drumjax.tables")
        return name

    def cols(self, *names: str) -> tuple[str, ...]:
        return tuple(self.col(n) for n in names)

    def check_written(self, columns) -> None:
        """Raise if the columns a writer produced differ from the schema's (a bug in drumjax,
        not bad input)."""
        got = tuple(columns)
        if got != self.names:
            extra = [c for c in got if c not in self.names]
            missing = [c for c in self.names if c not in got]
            raise RuntimeError(
                f"{self.file}: written columns differ from drumjax.tables "
                f"(extra {extra}, missing {missing}, or another order)"
            )


def _c(spec: str, unit: str, meaning: str) -> tuple[Column, ...]:
    return tuple(Column(n.strip(), unit, meaning) for n in spec.split(","))


_BIN_M = _c("x_lo_m, x_hi_m, y_lo_m, y_hi_m", "m", "edges of the bin the row averages over")
_SMALL = _c("small_fraction", "1", "the small tracers' share of the bin's tracking time")

VELOCITY_PROFILES = Table(
    "velocity_profiles",
    "velocity_profiles.csv",
    (
        *_c("x_over_2L", "1", "profile position x/2L"),
        *_c("x_m", "m", "x of the profile"),
        *_c("y_m", "m", "depth of the bin centre below the free surface"),
        *_BIN_M,
        *_SMALL,
        *_c("species", "", "small, large or all (pooled)"),
        *_c("u_m_s, u_err_m_s", "m/s", "mean x-velocity and its error"),
        *_c("u_err_visits_m_s, u_std_m_s", "m/s", "counting error and spread of u"),
        *_c("v_m_s, v_err_m_s", "m/s", "mean y-velocity (into the bed) and its error"),
        *_c("visits, count, units", "1", "visits, locations and bootstrap units in the bin"),
    ),
    required=("x_m", "y_m", "u_m_s"),
    row_key=("x_over_2L", "y_m", "species"),
    value="u_m_s",
    error="u_err_m_s",
)

SURFACE_VELOCITY = Table(
    "surface_velocity",
    "surface_velocity.csv",
    (
        *_c("x_over_2L, x_over_L", "1", "bin centre along the chord"),
        *_c("x_m", "m", "bin centre along the chord"),
        *_BIN_M,
        *_SMALL,
        *_c("us_m_s, us_err_m_s", "m/s", "mean x-velocity above surface_layer_m, its error"),
        *_c("us_over_um", "1", "u_s/u_m, u_m being u_s at mid-chord"),
        *_c("vs_m_s, vs_err_m_s", "m/s", "mean y-velocity of those locations, its error"),
        *_c("visits", "1", "independent visits"),
    ),
    required=("x_m", "us_m_s"),
    row_key=("x_over_2L",),
    value="us_m_s",
    error="us_err_m_s",
)

LAYER_DEPTHS = Table(
    "layer_depths",
    "layer_depths.csv",
    (
        *_c("x_over_2L", "1", "profile position x/2L"),
        *_c("x_m", "m", "x of the profile"),
        *_c("delta_m, delta_err_m", "m", "active-layer depth and its statistical error"),
        *_c("delta_sys_m", "m", "δ's systematic from the departure threshold"),
        *_c("alpha_m, alpha_err_m", "m", "flow-reversal depth (u = 0) and its error"),
        *_c("Lambda, Lambda_err, Lambda_sys", "1", "α/δ, its error and its systematic"),
        *_c("delta_threshold", "1", "the departure threshold δ was read with"),
        *_c("bed_depth_m", "m", "H_w(x) of the measured geometry"),
    ),
    required=("x_m", "delta_m"),
    row_key=("x_over_2L",),
    value="delta_m",
    error="delta_err_m",
)

CONCENTRATION_PROFILES = Table(
    "concentration_profiles",
    "concentration_profiles.csv",
    (
        *_c("x_over_2L", "1", "profile position x/2L"),
        *_c("y_over_Hw", "1", "centre of the y/H_w bin"),
        *_c("x_lo_over_2L, x_hi_over_2L, y_lo_over_Hw, y_hi_over_Hw", "1", "the cell's edges"),
        *_c("occupancy_small, occupancy_large", "1", "each species' share of tracking time"),
        *_c("visits_small, visits_large", "1", "independent visits per species"),
        *_c("concentration, concentration_err", "1", "fines concentration C_f and its error"),
    ),
    required=("x_over_2L", "y_over_Hw", "concentration"),
    row_key=("x_over_2L", "y_over_Hw"),
    value="concentration",
    error="concentration_err",
)


def regularised_concentration(occ_small, occ_large, odds, visits_small, visits_large):
    """(C', n_s', n_L') of concentration cells: C' = w O_s' / (w O_s' + O_L') with
    w = C_f0/(1 − C_f0), and each species given half a visit, n' = n + ½ and O' = O + ½ ō (ō
    its mean occupancy per visit over all the cells given). This is the C the table's counting
    error C'(1 − C')√(1/n_s' + 1/n_L') is taken at, so that error is the binomial error of
    logit C'. NaN-free: C' is in (0, 1) wherever both species visited some cell."""
    import numpy as np

    o_s, o_l = np.asarray(occ_small, float), np.asarray(occ_large, float)
    n_s, n_l = np.asarray(visits_small, float), np.asarray(visits_large, float)
    per_s = np.sum(o_s) / max(float(np.sum(n_s)), 1.0)
    per_l = np.sum(o_l) / max(float(np.sum(n_l)), 1.0)
    num = odds * (o_s + 0.5 * per_s)
    return num / (num + o_l + 0.5 * per_l), n_s + 0.5, n_l + 0.5


OCCUPANCY_LAB = Table(
    "occupancy_lab",
    "occupancy_lab.csv",
    (
        *_c("X_m, Z_m", "m", "lab-plane cell centre, relative to the measured centre"),
        *_c("species", "", "small, large or all"),
        *_c("occupancy, visits", "1", "share of tracking time in the cell, and visits"),
    ),
)

VELOCITY_FIELD = Table(
    "velocity_field",
    "velocity_field.csv",
    (
        *_c("X_m, Z_m", "m", "lab-plane cell centre"),
        *_c("vX_m_s, vZ_m_s, vX_std_m_s, vZ_std_m_s", "m/s", "lab-frame velocity, its spread"),
        *_c("u_bed_m_s, v_bed_m_s", "m/s", "bed-frame velocity"),
        *_c("count, visits", "1", "locations and visits in the cell"),
    ),
)

DISPERSION = Table(
    "dispersion",
    "dispersion.csv",
    (
        *_c("tracer_id", "", "tracer"),
        *_c("species", "", "small or large"),
        *_c("Dz_m2_s, Dz_err_m2_s", "m^2/s", "axial dispersion coefficient (Eq. 12), its error"),
        *_c("intercept_m2", "m^2", "the MSD fit's intercept"),
        *_c("duration_s", "s", "the tracer's record length"),
    ),
)

MSD = Table(
    "msd",
    "msd.csv",
    (
        *_c("tracer_id", "", "tracer"),
        *_c("lag_s", "s", "lag"),
        *_c("msd_m2", "m^2", "mean squared axial displacement at the lag"),
        *_c("pairs", "1", "location pairs averaged"),
    ),
)

#: The tables the fit reads, by the key the analysis stores them under.
PROFILE_TABLES = {
    t.key: t for t in (VELOCITY_PROFILES, SURFACE_VELOCITY, LAYER_DEPTHS, CONCENTRATION_PROFILES)
}
#: Every table the analysis writes through the schema.
ANALYSIS_TABLES = {
    **PROFILE_TABLES,
    **{t.key: t for t in (OCCUPANCY_LAB, VELOCITY_FIELD, DISPERSION, MSD)},
}
