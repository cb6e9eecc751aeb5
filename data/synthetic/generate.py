"""Regenerate data/synthetic/profiles/ and truth.json: `python data/synthetic/generate.py`."""

import json
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import pandas as pd

import drumjax as dj
from drumjax.config import model_from_config, read_toml, validate_config
from drumjax.pept.synthetic import synthetic_profiles

HERE = Path(__file__).resolve().parent
TRUTH = {
    "Lambda_knots": [0.1, 0.3, 0.5, 0.7, 0.9],
    "Lambda_values": [0.72, 0.78, 0.82, 0.80, 0.75],
    "u_m_m_s": 0.2,
    "diffusion_prefactor": 1.5,
    "percolation_prefactor": 0.7,
    # Made on the default grid refined twice in each direction, so that a fit on the default
    # grid would show a grid-dependent bias.
    "segregation_options": dj.DEFAULT_OPTIONS.refined(2).to_dict(),
    "seed": 0,
}


def main():
    path = HERE.parent / "examples" / "synthetic_fit.toml"
    raw = read_toml(path)
    raw.pop("fit")
    base = model_from_config(validate_config(raw, str(path)), str(path))
    flow = dj.make_flow(
        base.geometry,
        base.flow.omega,
        (TRUTH["Lambda_knots"], TRUTH["Lambda_values"]),
        dj.PaperSurfaceVelocity(TRUTH["u_m_m_s"]),
        # The fit's model keeps the velocity maximum at the surface; so must the truth.
        base.flow.surface_floor,
    )
    m = eqx.tree_at(lambda m: m.flow, base, flow)
    m = eqx.tree_at(
        lambda m: (m.diffusion.prefactor, m.percolation.prefactor),
        m,
        (jnp.asarray(TRUTH["diffusion_prefactor"]), jnp.asarray(TRUTH["percolation_prefactor"])),
    )
    tables = synthetic_profiles(
        m, seed=TRUTH["seed"], concentration_options=TRUTH["segregation_options"]
    )
    out = HERE / "profiles"
    out.mkdir(exist_ok=True)
    names = {
        "velocity": "velocity_profiles.csv",
        "surface": "surface_velocity.csv",
        "delta": "layer_depths.csv",
        "concentration": "concentration_profiles.csv",
    }
    for k, t in tables.items():
        pd.DataFrame(t).to_csv(out / names[k], index=False)
    (HERE / "truth.json").write_text(json.dumps(TRUTH, indent=1) + "\n")


if __name__ == "__main__":
    main()
