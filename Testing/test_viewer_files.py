"""The report viewer's data files (BrainMeshLib.workflow.viewer), read back by the field's readers."""

import numpy as np
import SimpleITK as sitk
import vtk

from BrainMeshLib.workflow.viewer import MAX_TRIANGLES, _stl, _t1_for_viewer, _trk


def _lines(points, cells, flows):
    poly = vtk.vtkPolyData()
    pts = vtk.vtkPoints()
    for p in points:
        pts.InsertNextPoint(*p)
    poly.SetPoints(pts)
    lines = vtk.vtkCellArray()
    for cell in cells:
        lines.InsertNextCell(len(cell), cell)
    poly.SetLines(lines)
    flow = vtk.vtkDoubleArray()
    flow.SetName("Flow_mL_min")
    for f in flows:
        flow.InsertNextValue(f)
    poly.GetCellData().AddArray(flow)
    return poly


def test_the_flow_centerlines_are_a_trackvis_file_nibabel_reads_in_ras(tmp_path):
    """The viewer draws the centerlines as tracts coloured by flow: nibabel (the field's reader
    of .trk) reads them back with their points in RAS mm (LPS x and y negated) and each
    streamline's flow magnitude (the sign is only the polyline's direction)."""
    import nibabel as nib
    points = [(10.0, 20.0, 30.0), (12.0, 21.0, 33.0), (15.0, 25.0, 31.0), (-4.0, 2.0, 0.0), (-6.0, 3.0, 1.0)]
    path = _trk(_lines(points, [(0, 1, 2), (3, 4)], [120.5, -37.25]), "Flow_mL_min", tmp_path / "flow.trk")
    trk = nib.streamlines.load(str(path))
    assert len(trk.streamlines) == 2
    lps = np.array(points)
    ras = lps * np.array([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(trk.streamlines[0], ras[:3], atol=1e-4)
    np.testing.assert_allclose(trk.streamlines[1], ras[3:], atol=1e-4)
    np.testing.assert_allclose(trk.tractogram.data_per_streamline["Flow_mL_min"].ravel(), [120.5, 37.25])


def test_a_surface_is_decimated_to_the_viewer_budget_and_stays_closed(tmp_path):
    """A laptop draws the surfaces at ease when each has at most MAX_TRIANGLES triangles; the
    decimated surface is still closed (no boundary edges)."""
    sphere = vtk.vtkSphereSource()
    sphere.SetThetaResolution(400)
    sphere.SetPhiResolution(400)
    sphere.SetRadius(80.0)
    sphere.Update()
    assert sphere.GetOutput().GetNumberOfPolys() > MAX_TRIANGLES
    reader = vtk.vtkSTLReader()
    reader.SetFileName(str(_stl(sphere.GetOutput(), tmp_path / "s.stl")))
    reader.Update()
    out = reader.GetOutput()
    assert 0.5 * MAX_TRIANGLES <= out.GetNumberOfPolys() <= MAX_TRIANGLES
    edges = vtk.vtkFeatureEdges()
    edges.SetInputData(out)
    edges.BoundaryEdgesOn()
    edges.FeatureEdgesOff()
    edges.NonManifoldEdgesOff()
    edges.ManifoldEdgesOff()
    edges.Update()
    assert edges.GetOutput().GetNumberOfCells() == 0


def test_a_large_t1_is_shown_coarser_and_as_8_bit():
    """A 0.7 mm T1 of 300^3 voxels goes into the viewer at about 1.5 mm, 8-bit, same extent."""
    t1 = sitk.Image([300, 300, 300], sitk.sitkFloat32) + 100.0
    t1.SetSpacing((0.7, 0.7, 0.7))
    small = _t1_for_viewer(t1)
    assert small.GetPixelID() == sitk.sitkUInt8 and np.prod(small.GetSize()) < 12_000_000
    extent = lambda im: np.array(im.GetSize()) * np.array(im.GetSpacing())  # noqa: E731
    np.testing.assert_allclose(extent(small), extent(t1), rtol=0.02)
