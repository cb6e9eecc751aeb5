"""An ``analyse`` config as typed, frozen settings: one object per section, with one attribute
per key of :data:`~drumjax.schema.ANALYSIS_SCHEMA` (SI, as the keys' names say), built once
from the validated config. Nothing changes it after: a changed copy comes from ``replace``."""

from __future__ import annotations

from dataclasses import dataclass

from ..schema import (
    ANALYSIS_SCHEMA,
    RUN_SCHEMA,
    SectionsConfig,
    file_units,
    section_class,
    single_run,
)

__all__ = [
    "DataSettings",
    "DrumSettings",
    "SpeciesSettings",
    "AnalysisSettings",
    "RunSettings",
    "AnalysisConfig",
]


DataSettings = section_class(
    "DataSettings",
    ANALYSIS_SCHEMA["data"],
    "[data]: the files, their format, columns and units.",
    __name__,
)
DrumSettings = section_class(
    "DrumSettings",
    ANALYSIS_SCHEMA["drum"],
    "[drum]: the drum's radius, axes, speed and frame.",
    __name__,
)
SpeciesSettings = section_class(
    "SpeciesSettings",
    ANALYSIS_SCHEMA["species"],
    "[species]: how the species are told apart.",
    __name__,
)
AnalysisSettings = section_class(
    "AnalysisSettings",
    ANALYSIS_SCHEMA["analysis"],
    "[analysis]: the bins, windows, thresholds and the bootstrap of the tables.",
    __name__,
)
RunSettings = section_class(
    "RunSettings",
    RUN_SCHEMA,
    "One record ([[data.run]]): its files, species and tracer size.",
    __name__,
)


@dataclass(frozen=True, eq=True)
class AnalysisConfig(SectionsConfig):
    """A validated ``analyse`` config: its sections, its records (``runs``, one per
    [[data.run]] or one made of [data] files) and the file it was read from (None when built
    in memory)."""

    data: DataSettings
    drum: DrumSettings
    species: SpeciesSettings
    analysis: AnalysisSettings
    runs: tuple
    source: str | None = None

    __hash__ = None

    @classmethod
    def of(cls, cfg) -> AnalysisConfig:
        """``cfg`` itself, or the settings of a validated config table
        (:func:`~drumjax.schema.validate_analysis`; one built by hand takes the schema's
        defaults, and its [data] files are its one record)."""
        if isinstance(cfg, cls):
            return cfg
        data = DataSettings.of(cfg["data"])
        units = file_units(data.format, data.time_unit, data.length_unit)
        data = data.replace(time_unit=units[0], length_unit=units[1])
        files = list(data.files or [])
        runs = cfg.get("runs") or [single_run(files, data.species, data.tracer_diameter_m)]
        return cls(
            data,
            DrumSettings.of(cfg["drum"]),
            SpeciesSettings.of(cfg.get("species")),
            AnalysisSettings.of(cfg.get("analysis")),
            tuple(RunSettings.of(r) for r in runs),
            cfg.get("source"),
        )

    def to_dict(self) -> dict:
        """The config as plain tables (what summary.json records), without the source."""
        out = {k: getattr(self, k).to_dict() for k in ("data", "drum", "species", "analysis")}
        out["runs"] = [r.to_dict() for r in self.runs]
        return out
