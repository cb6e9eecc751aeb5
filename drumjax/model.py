"""The assembled forward model of one drum condition, and its headline scalar outputs."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import turnover
from .closures import (
    DingDiffusion,
    FanDiffusion,
    Material,
    SavageLunPercolation,
    SchlickPercolation,
)
from .flow import FlowModel

__all__ = ["DrumModel", "forward_summary"]


class DrumModel(eqx.Module):
    """One drum condition: the flow, the mixture and the two closures.

    ``repose_angle`` ξ and ``friction_angle`` β are in radians; β may be None when unknown
    (it only enters the Eq. 6 residual).
    """

    flow: FlowModel
    material: Material
    percolation: SavageLunPercolation | SchlickPercolation
    diffusion: DingDiffusion | FanDiffusion
    repose_angle: jax.Array
    friction_angle: jax.Array | None = None

    @property
    def geometry(self):
        return self.flow.geometry

    def percolation_velocity(self, x, y):
        """v_p(x, y) (m/s, into the bed), zero in the passive region."""
        return self.percolation(self.flow.shear_rate(x, y))

    def diffusivity(self, x, y):
        """D_y(x, y) (m²/s), zero in the passive region."""
        return self.diffusion(self.flow.shear_rate(x, y))


@eqx.filter_jit
def forward_summary(model: DrumModel, n_profile: int = 101) -> dict:
    """Headline scalar outputs of the flow model as a dict of JAX scalars (SI units); compiled,
    as its few dozen flow evaluations dispatched op by op take longer than compiling them."""
    flow, geo = model.flow, model.geometry
    L = geo.half_chord
    # The mid-chord quantities from one reading of the layer: each reading is a copy of the
    # rheology's roots in the compiled program (and of their tangents in predict's bands).
    mid = flow.layer(L)
    dm = mid[0]
    # The layer's own shear at every depth, y = δ included: where y = δ fell below δ or not by
    # round-off, a creep's shear entered the mean there or not (0.5 % of the mean).
    shear = flow.layer_shear_rate(L, jnp.linspace(0.0, 1.0, n_profile), layer=mid)
    out = {
        "radius_m": geo.radius,
        "fill": geo.fill,
        "omega_rad_s": flow.omega,
        "central_angle_rad": geo.central_angle,
        "half_chord_m": L,
        "h_m": geo.h,
        "bed_area_m2": geo.bed_area,
        "loading_kg_per_m": geo.loading(model.material.bulk_density),
        "bulk_density_kg_m3": model.material.bulk_density,
        "solids_fraction": model.material.solids_fraction,
        "froude": geo.froude(flow.omega),
        "delta_mid_m": dm,
        "alpha_mid_m": flow.alpha(L, layer=mid),
        "Lambda_mid": flow.Lambda_at(L),
        "surface_velocity_mid_m_s": flow.surface_velocity_at(L, layer=mid),
        "active_flux_mid_m2_s": flow.active_flux(L, layer=mid),
        "bed_depth_mid_m": geo.bed_depth(L),
        "turnover_mono_s": turnover.turnover_mono(flow, layer_mid=mid),
        "shear_rate_mid_mean_1_s": jnp.mean(shear),
        "percolation_coefficient_m": model.percolation.coefficient(),
        "diffusion_coefficient_m2": model.diffusion.coefficient(),
        "percolation_velocity_mid_mean_m_s": jnp.mean(model.percolation(shear)),
        "diffusivity_mid_mean_m2_s": jnp.mean(model.diffusion(shear)),
    }
    if model.friction_angle is not None:
        s = jnp.linspace(0.05, 0.95, 19)
        res = flow.momentum_residual(s * 2.0 * L, model.repose_angle, model.friction_angle)
        out["momentum_residual_rms_m2_s2"] = jnp.sqrt(jnp.mean(res**2))
    return out
