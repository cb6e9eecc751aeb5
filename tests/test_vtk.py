"""The VTK export: image data that VTK's own reader reads back cell for cell."""

import base64
import json
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest
from helpers import ROOT

from drumjax.cli import main
from drumjax.pept.vtk import write_image_data


def _fields():
    rng = np.random.default_rng(0)
    occ = rng.random((6, 6))
    occ[2, 3] = np.nan
    vel = np.stack([np.arange(36.0).reshape(6, 6), np.zeros((6, 6)), -np.ones((6, 6))], -1)
    return np.linspace(-0.03, 0.03, 7), {"occupancy": occ, "velocity_m_s": vel}


def _decode(text):
    raw = base64.b64decode(text.strip())
    n = int(np.frombuffer(raw[:4], "<u4")[0])
    return np.frombuffer(raw[4 : 4 + n], "<f8")


def test_image_data_round_trips_through_its_xml(tmp_path):
    edges, fields = _fields()
    write_image_data(tmp_path / "f.vti", edges, fields)
    root = ET.parse(tmp_path / "f.vti").getroot()
    img = root.find("ImageData")
    assert img.get("WholeExtent") == "0 6 0 6 0 0"
    assert [float(v) for v in img.get("Origin").split()] == [-0.03, -0.03, 0.0]
    arrays = {a.get("Name"): a for a in root.iter("DataArray")}
    occ = _decode(arrays["occupancy"].text).reshape(6, 6)  # [Z, X]: x runs fastest
    np.testing.assert_array_equal(occ.T, fields["occupancy"])
    vel = _decode(arrays["velocity_m_s"].text).reshape(6, 6, 3)
    np.testing.assert_array_equal(np.swapaxes(vel, 0, 1), fields["velocity_m_s"])
    assert arrays["velocity_m_s"].get("NumberOfComponents") == "3"


def test_vtk_reads_the_cells_where_they_are(tmp_path):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    edges, fields = _fields()
    write_image_data(tmp_path / "f.vti", edges, fields)
    r = vtk.vtkXMLImageDataReader()
    r.SetFileName(str(tmp_path / "f.vti"))
    r.Update()
    img = r.GetOutput()
    assert img.GetNumberOfCells() == 36
    occ = vtk_to_numpy(img.GetCellData().GetArray("occupancy"))
    # Cell (i, j) holds X bin i and Z bin j; its centre is where VTK puts it.
    for i, j in ((0, 0), (4, 1), (2, 3)):
        cell = i + 6 * j
        bounds = img.GetCell(cell).GetBounds()
        assert bounds[0] == pytest.approx(edges[i]) and bounds[2] == pytest.approx(edges[j])
        np.testing.assert_equal(occ[cell], fields["occupancy"][i, j])


def test_analyse_exports_the_fields_for_paraview(tmp_path):
    dem = pd.read_csv(ROOT / "data" / "dem_14p87rpm" / "tracers_50hz.csv")
    dem[dem.tracer_id.isin([1, 2, 831, 832])].to_csv(tmp_path / "t.csv", index=False)
    (tmp_path / "a.toml").write_text(
        '[data]\nfiles = ["t.csv"]\nid_column = "tracer_id"\ndiameter_column = "diameter"\n'
        't_start_s = 8.0\n[drum]\nradius_m = 0.05\naxis = "y"\nvertical = "z"\n'
        "[species]\nsplit_diameter_m = 2.25e-3\nfines_fraction = 0.2\n"
        "[analysis]\nvelocity_window = 5\nbootstrap_replicates = 20\nstationarity = false\n"
    )
    out = tmp_path / "out"
    assert main(["analyse", str(tmp_path / "a.toml"), "--out", str(out), "--export", "vtk"]) == 0
    names = {a.get("Name") for a in ET.parse(out / "fields.vti").getroot().iter("DataArray")}
    assert {"occupancy_small", "occupancy_large", "velocity_m_s", "concentration"} <= names
    assert "fields.vti" in json.loads((out / ".drumjax-manifest.json").read_text())["files"]
