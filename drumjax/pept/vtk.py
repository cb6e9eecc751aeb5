"""Fields for ParaView: the lab-plane occupancy, velocity and concentration maps as VTK image
data (``.vti``, VTK's XML format, values in base64), which ParaView, VisIt and pyvista read
as they are. The format is a short XML file, so it is written here, not through a library."""

from __future__ import annotations

import base64
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

__all__ = ["VTK_FILE", "lab_fields", "write_image_data"]

#: The file ``analyse --export vtk`` writes.
VTK_FILE = "fields.vti"


def lab_fields(result, fines_fraction) -> dict:
    """Cell fields on the lab occupancy grid (nb × nb cells of the transverse plane, X then
    Z): occupancy per group (fraction of tracking time), lab velocity (vX, 0, vZ) and
    bed-frame (u, v) in m/s, visits, and with both species the concentration from the two
    occupancies (Section 3)."""
    edges = np.asarray(result.arrays["lab_edges_m"], float)
    nb = edges.size - 1
    out = {f"occupancy_{k}": np.asarray(v, float) for k, v in result.arrays["occupancy"].items()}
    vf = result.tables["velocity_field"]

    def grid(col):
        return np.asarray(vf[col], float).reshape(nb, nb)

    out["velocity_m_s"] = np.stack([grid("vX_m_s"), np.zeros((nb, nb)), grid("vZ_m_s")], -1)
    out["u_bed_m_s"] = grid("u_bed_m_s")
    out["v_bed_m_s"] = grid("v_bed_m_s")
    out["visits"] = grid("visits")
    occ = result.arrays["occupancy"]
    if "small" in occ and "large" in occ and fines_fraction is not None:
        num = fines_fraction * np.asarray(occ["small"], float)
        den = num + (1.0 - fines_fraction) * np.asarray(occ["large"], float)
        with np.errstate(invalid="ignore", divide="ignore"):
            out["concentration"] = np.where(den > 0, num / den, np.nan)
    return {"edges_m": edges, "fields": out}


def write_image_data(path, edges, fields: dict) -> None:
    """Write cell fields (nb, nb) or vectors (nb, nb, 3), indexed [X, Z], on square cells with
    the given edges (m) as a VTK XML ImageData file: X along the image's x, Z along its y."""
    edges = np.asarray(edges, float)
    nb, h = edges.size - 1, float(edges[1] - edges[0])
    lines = [
        '<?xml version="1.0"?>',
        '<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian">',
        f'  <ImageData WholeExtent="0 {nb} 0 {nb} 0 0" Origin="{edges[0]:.9g} {edges[0]:.9g} 0"'
        f' Spacing="{h:.9g} {h:.9g} 1">',
        f'    <Piece Extent="0 {nb} 0 {nb} 0 0">',
        "      <CellData>",
    ]
    for name, arr in fields.items():
        a = np.asarray(arr, float)
        comps = a.shape[2] if a.ndim == 3 else 1
        # VTK runs x fastest: cell (i, j) is at i + nb j, so the [X, Z] array goes Z-major.
        raw = np.ascontiguousarray(np.swapaxes(a, 0, 1).reshape(-1, comps), "<f8").tobytes()
        # format="binary": base64 of a UInt32 byte count and the raw values (NaN kept).
        body = base64.b64encode(np.uint32(len(raw)).tobytes() + raw).decode("ascii")
        lines += [
            f'        <DataArray type="Float64" Name={quoteattr(name)} '
            f'NumberOfComponents="{comps}" format="binary">',
            body,
            "        </DataArray>",
        ]
    lines += ["      </CellData>", "    </Piece>", "  </ImageData>", "</VTKFile>", ""]
    Path(path).write_text("\n".join(lines))
