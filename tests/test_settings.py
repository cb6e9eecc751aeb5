"""Typed settings: a config's sections as frozen objects with one attribute per schema key."""

import copy
import dataclasses
import json

import pytest
from helpers import EXAMPLES, synthetic_analysis_config

from drumjax.fitting.settings import FitSettings
from drumjax.fitting.surfaces import LawSurface, NoSurface
from drumjax.pept.pipeline import load_analysis_config
from drumjax.pept.settings import (
    AnalysisConfig,
    AnalysisSettings,
    DataSettings,
    DrumSettings,
    RunSettings,
    SpeciesSettings,
)
from drumjax.schema import ANALYSIS_SCHEMA, FIT_SCHEMA, RUN_SCHEMA


def test_every_schema_key_is_an_attribute():
    for cls, keys in (
        (DataSettings, ANALYSIS_SCHEMA["data"]),
        (DrumSettings, ANALYSIS_SCHEMA["drum"]),
        (SpeciesSettings, ANALYSIS_SCHEMA["species"]),
        (AnalysisSettings, ANALYSIS_SCHEMA["analysis"]),
        (RunSettings, RUN_SCHEMA),
    ):
        assert tuple(f.name for f in dataclasses.fields(cls)) == tuple(keys)


def test_a_read_config_becomes_frozen_settings_and_back():
    doc = load_analysis_config(EXAMPLES / "dem_7p4rpm_analyse.toml")
    before = copy.deepcopy(doc)
    cfg = AnalysisConfig.of(doc)
    assert AnalysisConfig.of(cfg) is cfg
    assert cfg.analysis.cell_m == doc["analysis"]["cell_m"] == cfg["analysis"]["cell_m"]
    assert cfg.drum.radius_m == doc["drum"]["radius_m"]
    assert cfg.runs[0].files == doc["runs"][0]["files"] and cfg.source == doc["source"]
    out = cfg.to_dict()
    assert out == {k: v for k, v in doc.items() if k != "source"}
    json.dumps(out)
    assert doc == before
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.analysis.cell_m = 0.01
    with pytest.raises(TypeError):
        cfg.analysis["cell_m"] = 0.01
    later = cfg.replace(data=cfg.data.replace(t_start_s=3.0))
    assert (later.data.t_start_s, cfg.data.t_start_s) == (3.0, doc["data"]["t_start_s"])
    assert later.analysis is cfg.analysis


def test_a_table_built_by_hand_takes_the_schema_defaults():
    cfg = AnalysisConfig.of(synthetic_analysis_config(5))
    assert cfg.analysis.stationarity is True and cfg.analysis.target_rel_error == 0.05
    assert (cfg.data.time_unit, cfg.data.length_unit) == ("s", "m")
    assert cfg.runs == (RunSettings(files=[], species=None, tracer_diameter_m=None, name="run1"),)
    assert cfg.species.small_ids == [1, 2, 3, 4, 5]
    pept = AnalysisConfig.of({"data": {"format": "pept"}, "drum": {"radius_m": 0.1}})
    assert (pept.data.time_unit, pept.data.length_unit) == ("ms", "mm")
    with pytest.raises(KeyError, match="lacks the required key radius_m"):
        AnalysisConfig.of({"data": {}, "drum": {"rpm": 10.0}})
    with pytest.raises(KeyError, match=r"AnalysisSettings: unknown keys \['cell'\]"):
        AnalysisSettings.of({"cell": 0.01})


def test_fit_settings_hold_the_parametrisation_choices_as_objects():
    section = {k: key.default for k, key in FIT_SCHEMA.items()}
    before = copy.deepcopy(section)
    st = FitSettings.from_section({**section, "surface_velocity": "law"})
    assert isinstance(st.surface, LawSurface)
    assert st.free == ("Lambda", "u_s") and st.fixed == ()
    kw = st.parametrisation_kwargs()
    assert kw["surface"] is st.surface and kw["creep_decay"].name == "diameters"
    conc = FitSettings.from_section(
        {**section, "surface_velocity": "none", "use": ["concentration"]}
    )
    assert isinstance(conc.surface, NoSurface)
    assert conc.free == ("Lambda", "diffusion_prefactor", "percolation_prefactor")
    assert section == before


def test_a_model_config_is_frozen_sections_and_builds_the_same_model():
    import numpy as np

    from drumjax.config import MODEL_SECTIONS, ModelConfig, load_config, model_from_config
    from drumjax.schema import CONFIG_SCHEMA

    for name, cls in MODEL_SECTIONS.items():
        assert tuple(f.name for f in dataclasses.fields(cls)) == tuple(CONFIG_SCHEMA[name])
    doc = load_config(EXAMPLES / "ding2002_9p6rpm.toml")
    cfg = ModelConfig.of(doc)
    assert cfg.drum.rpm == doc["drum"]["rpm"] and cfg.flow.profile == doc["flow"]["profile"]
    assert cfg.to_dict() == doc
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.drum.rpm = 3.0
    faster = cfg.replace(drum=cfg.drum.replace(rpm=19.2))
    a, b = model_from_config(doc), model_from_config(faster)
    assert float(b.flow.omega) == pytest.approx(2 * float(a.flow.omega), rel=1e-12)
    x = np.linspace(0.1, 0.9, 5) * float(a.geometry.half_chord) * 2
    np.testing.assert_array_equal(a.flow.delta(x), model_from_config(cfg).flow.delta(x))
