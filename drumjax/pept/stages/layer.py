"""Active-layer depth δ, flow-reversal depth α and Λ = α/δ at the stations, from the pooled
u(y), with the systematic of the departure threshold."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .. import structure
from ..bootstrap import replicate_spread
from ..settings import AnalysisSettings
from .bed import (
    Bed,
)

#: Departure thresholds, relative to the configured one, over which the δ systematic is taken.
THRESHOLD_SCAN = (0.5, 1.0, 2.0)


def layer_depth_table(bed: Bed, prof: dict, a: AnalysisSettings) -> pd.DataFrame:
    """δ, α and Λ = α/δ per station from the pooled u(y) (m): bootstrap errors, and the
    systematic of δ and Λ from the threshold choice (half the range of δ over the
    configured threshold × 0.5, 1, 2)."""
    pooled = prof["all"]
    centre = a.delta_at_centre
    u_of, boot_of = ("u_centre", "u_centre_boot") if centre else ("u", "u_boot")
    pos_s = np.asarray(a.profile_positions, float)
    L, geo, thr = bed.half_chord, bed.geometry, a.delta_threshold
    rows = []
    for k, sk in enumerate(pos_s):
        Hw = float(geo.bed_depth(2 * L * sk))

        def depths(u, threshold=thr, k=k, Hw=Hw):
            return structure.layer_depths(
                pooled["y"],
                u,
                pooled["u_err"][k],
                bed.frame.rigid_u,
                threshold=threshold,
                min_visits=a.min_visits,
                visits_=pooled["visits"][k],
                bed_depth=Hw,
            )

        dlt, sd, alp, sa = depths(pooled[u_of][k])
        lam = alp / dlt
        lam_err = abs(lam) * np.hypot(sa / alp, sd / dlt)
        scan = np.array([depths(pooled[u_of][k], f * thr)[0] for f in THRESHOLD_SCAN])
        d_sys = 0.5 * float(np.ptp(scan)) if np.all(np.isfinite(scan)) else np.nan
        l_sys = 0.5 * float(np.ptp(alp / scan)) if np.all(np.isfinite(scan)) else np.nan
        if bed.resampler is not None:
            reps = np.array([depths(ub)[::2] for ub in pooled[boot_of][:, k]])
            sd_b = replicate_spread(reps[:, 0])
            sa_b = replicate_spread(reps[:, 1])
            sl_b = replicate_spread(reps[:, 1] / reps[:, 0])
            sd = float(np.fmax(sd_b, sd)) if np.isfinite(sd_b) else sd
            sa = float(np.fmax(sa_b, sa)) if np.isfinite(sa_b) else sa
            lam_err = float(np.fmax(sl_b, lam_err)) if np.isfinite(sl_b) else lam_err
        rows.append(
            {
                "x_over_2L": float(sk),
                "x_m": 2 * L * float(sk),
                "delta_m": float(dlt),
                "delta_err_m": float(sd),
                "delta_sys_m": d_sys,
                "alpha_m": float(alp),
                "alpha_err_m": float(sa),
                "Lambda": float(lam),
                "Lambda_err": float(lam_err),
                "Lambda_sys": l_sys,
                "delta_threshold": float(thr),
                "bed_depth_m": Hw,
            }
        )
    return pd.DataFrame(rows)
