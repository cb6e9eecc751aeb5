"""Axial dispersion D_z per tracer from the mean-squared displacement (Eq. 12)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .. import dispersion
from ..settings import AnalysisSettings
from .bed import (
    Bed,
)


def dispersion_table(bed: Bed, a: AnalysisSettings):
    """Axial dispersion D_z (Eq. 12) per tracer from the MSD over a lag window of one to five
    revolutions: the table, the per-species summary and the MSD curves."""
    tr, warnings = bed.tr, bed.warnings
    period = 2.0 * math.pi / bed.frame.omega
    longest = max(float(np.ptp(tr.t[tr.tracer == k])) for k in tr.tracer_ids)
    tau = dispersion.lag_window(period, longest, a.dz_tau_min_s, a.dz_tau_max_s)
    if tau[1] <= 1.5 * tau[0]:
        warnings.append(
            f"the longest record ({longest:.3g} s) is too short for an MSD lag window of one to "
            f"five revolutions ({period:.3g} s each); D_z uses τ = {tau[0]:.3g}-"
            f"{max(tau[1], 1.5 * tau[0]):.3g} s and may be biased"
        )
        tau = (tau[0], max(tau[1], 1.5 * tau[0]))
    disp = dispersion.dispersion_per_tracer(tr.t, bed.z, tr.tracer, tau[0], tau[1])
    first = {int(t): i for t, i in zip(*np.unique(tr.tracer, return_index=True), strict=True)}
    species_of = {t: next(name for name, m in bed.groups.items() if m[first[t]]) for t in disp}
    table = pd.DataFrame(
        {
            "tracer_id": list(disp),
            "species": [species_of[t] for t in disp],
            "Dz_m2_s": [disp[t]["Dz_m2_s"] for t in disp],
            "Dz_err_m2_s": [disp[t]["Dz_se_m2_s"] for t in disp],
            "intercept_m2": [disp[t]["intercept_m2"] for t in disp],
            "duration_s": [disp[t]["duration_s"] for t in disp],
        }
    )
    summary = {}
    for name in bed.groups:
        ids = [t for t in disp if species_of[t] == name]
        vals = np.asarray([disp[t]["Dz_m2_s"] for t in ids])
        vals = vals[np.isfinite(vals)]
        if not vals.size:
            warnings.append(
                f"D_z of the {name} tracers could not be computed: none of its {len(ids)} "
                f"tracers has two locations τ = {tau[0]:.3g}-{tau[1]:.3g} s apart at two or "
                "more lags (records too short, or [analysis] dz_tau_max_s too long)"
            )
            continue
        if vals.size > 1:
            err = float(np.std(vals, ddof=1) / np.sqrt(vals.size))
        else:
            err = float(disp[ids[0]]["Dz_se_m2_s"])
        lag, mean_msd, _ = dispersion.species_msd(disp, ids)
        ratio = dispersion.linearity(lag, mean_msd)
        summary[name] = {
            "value": float(np.mean(vals)),
            "err": err,
            "n_tracers": int(vals.size),
            "slope_ratio_second_to_first_half": None if np.isnan(ratio) else ratio,
        }
        if np.isfinite(ratio) and not 2.0 / 3.0 <= ratio <= 1.5:
            warnings.append(
                f"the {name} tracers' MSD is not linear over τ = {tau[0]:.3g}-{tau[1]:.3g} s "
                f"(the slope of the second half is {ratio:.2f}× the first): D_z (Eq. 12) "
                "assumes diffusive spreading; set [analysis] dz_tau_min_s/dz_tau_max_s"
            )
    return table, summary, disp, tau
