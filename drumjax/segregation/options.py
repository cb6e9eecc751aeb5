"""Solver options of the segregation solve: grid, stretching, face scheme, surface boundary and
Newton tolerances. One definition with one default, used by every verb and notebook."""

from __future__ import annotations

import equinox as eqx

from ..errors import InputError
from .boundaries import BOUNDARIES, AbstractBoundary, ZeroFlux
from .grid import InterfaceClustering, StreamlineClustering, Uniform
from .schemes import SCHEMES, AbstractScheme, Kappa

__all__ = ["SegregationOptions", "DEFAULT_OPTIONS", "STRETCHINGS", "as_options"]

STRETCHINGS = {
    "uniform": Uniform,
    "interface": InterfaceClustering,
    "streamline": StreamlineClustering,
}


#: Bound on the memory of the block factor (Schur inverses and their products with the upper
#: blocks): 16 p nx ny² bytes for a stencil of half-width p.
MAX_FACTOR_BYTES = 4 << 30


class SegregationOptions(eqx.Module):
    """How Eq. 1 is discretised and solved. Every field is static: a change recompiles."""

    nx: int = eqx.field(static=True, default=48)
    n_active: int = eqx.field(static=True, default=32)
    n_passive: int = eqx.field(static=True, default=12)
    scheme: AbstractScheme = eqx.field(static=True, default=Kappa())
    boundary: AbstractBoundary = eqx.field(static=True, default=ZeroFlux())
    stretching: Uniform | InterfaceClustering | StreamlineClustering = eqx.field(
        static=True, default=StreamlineClustering()
    )
    rtol: float = eqx.field(static=True, default=1e-10)
    atol: float = eqx.field(static=True, default=1e-12)
    max_steps: int = eqx.field(static=True, default=40)
    #: Fractions of k_p solved in turn, inside the compiled solve, when Newton fails from the
    #: start. Empty by default: the fallback doubles the compile time (22 s -> 43 s measured
    #: on 32x(8+8)), and Newton from the well-mixed bed converges on every shipped case.
    continuation: tuple = eqx.field(static=True, default=())

    def __check_init__(self):
        for key in ("nx", "n_active", "n_passive"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 2:
                raise InputError(f"segregation option {key} = {v!r}: need an integer >= 2")
        if not isinstance(self.scheme, AbstractScheme):
            raise InputError(f"segregation option scheme = {self.scheme!r}: not a scheme")
        ny = self.n_active + self.n_passive
        need = 16 * self.scheme.halfwidth * self.nx * ny**2
        if need > MAX_FACTOR_BYTES:
            raise InputError(
                f"segregation options nx = {self.nx}, n_active = {self.n_active}, n_passive = "
                f"{self.n_passive}: the block factor would need {need / 2**30:.1f} GiB, more "
                f"than {MAX_FACTOR_BYTES / 2**30:.0f} GiB (it grows as nx × (n_active + "
                "n_passive)²: use fewer rows)"
            )
        if not isinstance(self.boundary, AbstractBoundary):
            raise InputError(f"segregation option boundary = {self.boundary!r}: not a boundary")

    @property
    def ny(self) -> int:
        return self.n_active + self.n_passive

    @property
    def shape(self) -> tuple:
        return (self.nx, self.ny)

    @property
    def label(self) -> str:
        """e.g. ``"48x(32+12)"``."""
        return f"{self.nx}x({self.n_active}+{self.n_passive})"

    def replace(self, **changes) -> SegregationOptions:
        """A copy with some fields changed; names of schemes, boundaries and stretchings
        (``scheme="kappa"``) are turned into their objects."""
        d = {f: getattr(self, f) for f in self.__dataclass_fields__}
        for key, value in changes.items():
            if key not in d:
                raise InputError(
                    f"unknown segregation option {key!r}; expected one of {', '.join(d)}"
                )
            d[key] = _as_object(key, value)
        return SegregationOptions(**d)

    def refined(self, factor: int = 2) -> SegregationOptions:
        """The same options on a grid with ``factor`` times the cells in each direction."""
        return self.replace(
            nx=self.nx * factor,
            n_active=self.n_active * factor,
            n_passive=self.n_passive * factor,
        )

    def to_dict(self) -> dict:
        """Plain-data description (recorded in params.json and summary.json)."""
        return {
            "nx": self.nx,
            "n_active": self.n_active,
            "n_passive": self.n_passive,
            "scheme": self.scheme.name,
            "boundary": self.boundary.name,
            "stretching": self.stretching.to_dict()["kind"],
            "rtol": self.rtol,
            "atol": self.atol,
            "max_steps": self.max_steps,
            "continuation": list(self.continuation),
        }

    @classmethod
    def from_dict(cls, d: dict | None) -> SegregationOptions:
        """Inverse of :meth:`to_dict`; missing keys take the defaults."""
        d = dict(d or {})
        if "continuation" in d:
            d["continuation"] = tuple(d["continuation"])
        return DEFAULT_OPTIONS.replace(**d)


def _as_object(key, value):
    table = {"scheme": SCHEMES, "boundary": BOUNDARIES, "stretching": STRETCHINGS}.get(key)
    if table is None or not isinstance(value, str):
        return value
    if value not in table:
        raise InputError(f"{key} must be one of {', '.join(table)}; got {value!r}")
    return table[value]()


#: The one default. Its error against a 4x finer reference is in docs/segregation.md.
DEFAULT_OPTIONS = SegregationOptions()


def as_options(options=None) -> SegregationOptions:
    """Solver options from None (the default), a dict of changes, or options themselves."""
    if options is None:
        return DEFAULT_OPTIONS
    if isinstance(options, SegregationOptions):
        return options
    return DEFAULT_OPTIONS.replace(**dict(options))
