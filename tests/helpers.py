"""Shared test inputs: the paper's model, the shipped examples, the synthetic analysis config."""

import copy
import functools

_SYNTH_ANALYSIS = {
    "data": {"t_end_s": None, "t_start_s": 0.0, "max_gap_s": 0.02},
    "drum": {
        "radius_m": 0.12,
        "axis": "y",
        "vertical": "z",
        "rpm": 9.6,
        "centre_m": None,
        "fill": None,
        "repose_angle_deg": None,
    },
    "species": {"split_diameter_m": None, "small_ids": [], "fines_fraction": 0.2},
    "analysis": {
        "velocity_window": 9,
        "velocity_degree": 2,
        "cell_m": 0.005,
        "occupancy_mode": "point",
        "tracer_radius_m": 0.0,
        "profile_positions": [0.3, 0.5, 0.7],
        "profile_half_width": 0.05,
        "profile_dy_m": 0.003,
        "min_visits": 5,
        "delta_threshold": 0.1,
        "surface_layer_m": 0.005,
        "dz_tau_min_s": 0.5,
        "dz_tau_max_s": 2.0,
        "turnover_min_dwell_s": 0.2,
        "rpm_tolerance": 0.05,
        "bootstrap_replicates": 100,
        "bootstrap_block_revolutions": None,
        "bootstrap_seed": 0,
    },
}


def synthetic_analysis_config(n_small, **analysis):
    """The validated-config dict with which the tests analyse trajectories from
    ``drumjax.synth`` (the paper's drum, 9.6 rpm, y the axis, z up): tracer ids 1..n_small
    are the small species, and ``analysis`` overrides keys of its [analysis] table."""
    cfg = copy.deepcopy(_SYNTH_ANALYSIS)
    cfg["species"]["small_ids"] = list(range(1, n_small + 1))
    unknown = set(analysis) - set(cfg["analysis"])
    if unknown:
        raise KeyError(f"not [analysis] keys: {sorted(unknown)}")
    cfg["analysis"].update(analysis)
    return cfg


ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "data" / "examples"
#: The paper's drum and mixture at 9.6 rpm (Table 1), the model most tests start from.
PAPER_TOML = EXAMPLES / "ding2002_9p6rpm.toml"


@functools.cache
def paper_model():
    """The model of ``PAPER_TOML`` (read once per test process; a DrumModel is immutable)."""
    import drumjax as dj

    return dj.load_model(PAPER_TOML)[0]


def count_layer_reads(monkeypatch) -> list:
    """The shapes of the positions at which ``FlowModel.layer`` is read from now on (each read
    copies the rheology's roots into a compiled program), appended as they happen."""
    import jax.numpy as jnp

    from drumjax.flow import FlowModel

    calls = []
    layer = FlowModel.layer

    def counted(self, x):
        calls.append(jnp.shape(x))
        return layer(self, x)

    monkeypatch.setattr(FlowModel, "layer", counted)
    return calls
