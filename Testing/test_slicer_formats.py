"""Slicer file formats, checked by reading our files with Slicer's own MRML storage nodes.

slicer-core (PyPI) is real MRML without Qt: what its storage nodes read here is what Slicer
shows the user. Data: the Seg3D tutorial head masks (real, MIT) on their own grid and on the
T1's flipped grid, an oblique synthetic grid, synthetic centerlines, and the phantom when
it is available.
"""

import json
import re

import numpy as np
import pytest
import SimpleITK as sitk
import vtk
from vtk.util import numpy_support

from conftest import ROOT, real_data

slicer = pytest.importorskip("slicer")

from BrainMeshLib.core import labels as label_table  # noqa: E402
from BrainMeshLib.io import markups  # noqa: E402
from BrainMeshLib.slicer.nodes import load_markups, new_scene
from BrainMeshLib.io import segio
from BrainMeshLib.io import tables
from BrainMeshLib.io import vtkio
from BrainMeshLib.core.errors import InputError  # noqa: E402

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0])


# ---------------------------------------------------------------- helpers

def vtk_matrix(m: vtk.vtkMatrix4x4) -> np.ndarray:
    return np.array([[m.GetElement(r, c) for c in range(4)] for r in range(4)])


def image_array(image_data) -> np.ndarray:
    """(k, j, i) array of a vtkImageData."""
    dims = image_data.GetDimensions()
    return numpy_support.vtk_to_numpy(image_data.GetPointData().GetScalars()).reshape(dims[::-1])


def slicer_segment_positions_lps(scene, seg_node, segment_id: str) -> np.ndarray:
    """LPS positions (mm) of every voxel Slicer holds in a segment (exported labelmap)."""
    labelmap = scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode")
    ids = vtk.vtkStringArray()
    ids.InsertNextValue(segment_id)
    assert slicer.vtkSlicerSegmentationsModuleLogic.ExportSegmentsToLabelmapNode(
        seg_node, ids, labelmap, None), f"Slicer could not export segment {segment_id}"
    kji = np.argwhere(image_array(labelmap.GetImageData()) > 0)
    ijk1 = np.c_[kji[:, ::-1], np.ones(len(kji))]
    m = vtk.vtkMatrix4x4()
    labelmap.GetIJKToRASMatrix(m)
    ras = (vtk_matrix(m) @ ijk1.T).T[:, :3]
    scene.RemoveNode(labelmap)
    return ras @ LPS_TO_RAS


def labels_at(image: sitk.Image, points_lps: np.ndarray) -> np.ndarray:
    """Label values of *image* at physical points (nearest voxel), -1 outside."""
    matrix = segio.ijk_to_lps(image)
    ijk = np.linalg.solve(matrix[:3, :3], (points_lps - matrix[:3, 3]).T).T
    idx = np.round(ijk).astype(int)
    arr = sitk.GetArrayViewFromImage(image)
    size = np.array(image.GetSize())
    inside = np.all((idx >= 0) & (idx < size), axis=1)
    out = np.full(len(points_lps), -1, dtype=int)
    out[inside] = arr[idx[inside, 2], idx[inside, 1], idx[inside, 0]]
    return out


def distance_to_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance (mm) from each point to the nearest segment of a polyline."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.clip(np.einsum("pnk,nk->pn", points[:, None, :] - a[None], ab)
                / np.maximum(np.einsum("nk,nk->n", ab, ab), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2).min(axis=1)


def read_with_slicer_segmentation_storage(scene, path):
    node = scene.AddNewNodeByClass("vtkMRMLSegmentationNode")
    storage = scene.AddNewNodeByClass("vtkMRMLSegmentationStorageNode")
    storage.SetFileName(str(path))
    assert storage.ReadData(node), f"Slicer's segmentation storage node could not read {path}"
    return node


# ---------------------------------------------------------------- data

@pytest.fixture(scope="module")
def seg3d_mask_grid_labels() -> sitk.Image:
    """Seg3D masks as a label map on their own grid: skull -> skull, brain -> grey_matter
    (the format tests need real shapes and two labels, not the anatomy of the brain mask)."""
    brain = sitk.ReadImage(str(real_data("seg3d_mit", "Brain.nrrd")))
    skull = sitk.ReadImage(str(real_data("seg3d_mit", "Skull.nrrd")))
    arr = np.zeros(sitk.GetArrayViewFromImage(brain).shape, dtype=np.uint8)
    arr[sitk.GetArrayViewFromImage(brain) > 0] = label_table.GREY_MATTER
    arr[sitk.GetArrayViewFromImage(skull) > 0] = label_table.SKULL
    image = sitk.GetImageFromArray(arr)
    image.CopyInformation(brain)
    return image


@pytest.fixture(scope="module")
def seg3d_t1_grid_labels(seg3d_mask_grid_labels) -> sitk.Image:
    """The same labels on the T1's grid, whose direction flips x and y (RAS-stored NIfTI)."""
    t1 = sitk.ReadImage(str(real_data("seg3d_mit", "MR_T1_wholehead.nii.gz")))
    return sitk.Resample(seg3d_mask_grid_labels, t1, sitk.Transform(), sitk.sitkNearestNeighbor,
                         0, sitk.sitkUInt8)


@pytest.fixture(scope="module")
def oblique_labels() -> sitk.Image:
    """A small synthetic label map on an oblique, anisotropic grid (rotated 20 and 35 degrees)."""
    size = (40, 32, 24)
    zz, yy, xx = np.mgrid[:size[2], :size[1], :size[0]]
    arr = np.zeros(size[::-1], dtype=np.uint8)
    arr[((xx - 20) ** 2 + (yy - 16) ** 2 + 4 * (zz - 12) ** 2) < 120] = label_table.CSF
    arr[((xx - 14) ** 2 + (yy - 12) ** 2 + 4 * (zz - 10) ** 2) < 30] = label_table.THIRD_VENTRICLE
    arr[(xx > 30) & (yy < 8)] = label_table.ARTERIES
    image = sitk.GetImageFromArray(arr)
    rot = sitk.Euler3DTransform((0, 0, 0), np.deg2rad(20), np.deg2rad(-10), np.deg2rad(35))
    image.SetDirection(rot.GetMatrix())
    image.SetSpacing((0.7, 0.9, 1.6))
    image.SetOrigin((-31.5, 12.25, 48.0))
    return image


@pytest.fixture(scope="module", params=["seg3d mask grid", "seg3d T1 grid", "oblique grid"])
def label_map(request):
    # only the grid asked for is built: without the real data the oblique grid still runs
    return request.getfixturevalue({"seg3d mask grid": "seg3d_mask_grid_labels",
                                    "seg3d T1 grid": "seg3d_t1_grid_labels",
                                    "oblique grid": "oblique_labels"}[request.param])


@pytest.fixture(scope="module")
def written_seg(label_map, tmp_path_factory):
    path = tmp_path_factory.mktemp("seg") / "labels.seg.nrrd"
    segio.write_label_seg_nrrd(label_map, path)
    return path


def synthetic_centerlines() -> vtk.vtkPolyData:
    """Three smooth branches (helix arcs) with radii tapering along each, arteries and a vein."""
    points = vtk.vtkPoints()
    lines = vtk.vtkCellArray()
    radius = vtk.vtkDoubleArray()
    radius.SetName("Radius")
    types = vtk.vtkIntArray()
    types.SetName("Type")
    branch_ids = vtk.vtkIntArray()
    branch_ids.SetName("BranchId")
    for branch, (system, n, r0) in enumerate([(0, 120, 2.5), (0, 45, 1.2), (1, 80, 3.0)]):
        t = np.linspace(0, 2.5, n)
        xyz = np.c_[20 * np.cos(t) + 15 * branch, 20 * np.sin(t) - 30, 12 * t + 5 * branch]
        lines.InsertNextCell(n)
        for k in range(n):
            lines.InsertCellPoint(points.InsertNextPoint(*xyz[k]))
            radius.InsertNextValue(r0 * (1 - 0.5 * k / n))
        types.InsertNextValue(system)
        branch_ids.InsertNextValue(10 + branch)
    polydata = vtk.vtkPolyData()
    polydata.SetPoints(points)
    polydata.SetLines(lines)
    polydata.GetPointData().AddArray(radius)
    polydata.GetCellData().AddArray(types)
    polydata.GetCellData().AddArray(branch_ids)
    return polydata


@pytest.fixture(scope="module")
def centerlines():
    return synthetic_centerlines()


# ---------------------------------------------------------------- .seg.nrrd

def test_every_label_becomes_a_named_colored_segment_with_its_label_value(label_map, written_seg):
    """The user opens the file in Slicer and sees 'skull', white, with value 2 and the SNOMED
    code; slicerio (the format's reference reader) agrees."""
    import slicerio
    present = sorted(int(v) for v in np.unique(sitk.GetArrayViewFromImage(label_map)) if v)
    seg = slicerio.read_segmentation(str(written_seg))
    assert [s["labelValue"] for s in seg["segments"]] == present, "one segment per present label"
    scene = new_scene()
    node = read_with_slicer_segmentation_storage(scene, written_seg)
    segmentation = node.GetSegmentation()
    assert segmentation.GetNumberOfSegments() == len(present), "Slicer sees a different number of segments"
    for value in present:
        lab = label_table.BY_VALUE[value]
        segment = segmentation.GetSegment(lab.name)
        assert segment is not None, f"Slicer finds no segment {lab.name}"
        assert segment.GetName() == lab.name
        assert segment.GetLabelValue() == value, f"{lab.name}: Slicer reads LabelValue {segment.GetLabelValue()}"
        assert np.allclose(segment.GetColor(), lab.color_float, atol=1e-5), f"{lab.name}: wrong color in Slicer"
        tag = vtk.mutable("")
        assert segment.GetTag("TerminologyEntry", tag), f"{lab.name}: no terminology in Slicer"
        assert str(tag) == lab.terminology, f"{lab.name}: terminology changed on the way"


def test_slicer_holds_each_segment_at_the_same_physical_voxels(label_map, written_seg):
    """A segment that Slicer draws one voxel off (or mirrored) misleads every later edit and
    measurement: each voxel Slicer holds must sit where the label map has that label, and
    the counts must match, on a plain, a flipped and an oblique grid."""
    scene = new_scene()
    node = read_with_slicer_segmentation_storage(scene, written_seg)
    arr = sitk.GetArrayViewFromImage(label_map)
    voxel_mm3 = float(np.prod(label_map.GetSpacing()))
    for value in sorted(int(v) for v in np.unique(arr) if v):
        name = label_table.BY_VALUE[value].name
        positions = slicer_segment_positions_lps(scene, node, name)
        expected = int(np.count_nonzero(arr == value))
        assert len(positions) == expected, (f"{name}: Slicer holds {len(positions) * voxel_mm3:.0f} mm3, "
                                            f"the label map {expected * voxel_mm3:.0f} mm3")
        found = labels_at(label_map, positions)
        wrong = np.count_nonzero(found != value)
        assert wrong == 0, f"{name}: {wrong} of Slicer's voxels are not at a {name} voxel of the label map"


def test_the_label_map_reads_back_unchanged(label_map, written_seg):
    """The review loop reads the segmentation back: same voxels, same grid."""
    back, segments = segio.read_seg_nrrd(written_seg)
    assert back.GetSize() == label_map.GetSize(), "grid size changed"
    assert np.allclose(back.GetOrigin(), label_map.GetOrigin(), atol=1e-6), "origin moved"
    assert np.allclose(back.GetSpacing(), label_map.GetSpacing(), atol=1e-9), "spacing changed"
    assert np.allclose(back.GetDirection(), label_map.GetDirection(), atol=1e-9), "axes changed"
    differ = np.count_nonzero(sitk.GetArrayViewFromImage(back) != sitk.GetArrayViewFromImage(label_map))
    assert differ == 0, f"{differ} voxels changed label"


def test_a_segmentation_saved_by_slicer_reads_back_into_the_same_labels(seg3d_t1_grid_labels, tmp_path):
    """After a review in Slicer the file is Slicer's (its writer, its layout, possibly new
    label values): reading it back onto the T1 grid must give the same compartments."""
    ours = segio.write_label_seg_nrrd(seg3d_t1_grid_labels, tmp_path / "ours.seg.nrrd")
    scene = new_scene()
    node = read_with_slicer_segmentation_storage(scene, ours)
    # a reviewer reorders the segment list; Slicer then writes the segments in its own order
    node.GetSegmentation().SetSegmentIndex("grey_matter", 0)
    theirs = tmp_path / "slicer_saved.seg.nrrd"
    writer = scene.AddNewNodeByClass("vtkMRMLSegmentationStorageNode")
    writer.SetFileName(str(theirs))
    assert writer.WriteData(node), "Slicer's storage node could not write the segmentation"
    back, _ = segio.read_seg_nrrd(theirs, reference=seg3d_t1_grid_labels)
    differ = np.count_nonzero(sitk.GetArrayViewFromImage(back) != sitk.GetArrayViewFromImage(seg3d_t1_grid_labels))
    assert differ == 0, f"{differ} voxels changed compartment after a save by Slicer"


def test_the_same_labels_give_byte_identical_seg_nrrd(oblique_labels, tmp_path):
    """Outputs are compared and cached by content: no date may slip into the header."""
    a = segio.write_label_seg_nrrd(oblique_labels, tmp_path / "a.seg.nrrd").read_bytes()
    b = segio.write_label_seg_nrrd(oblique_labels, tmp_path / "b.seg.nrrd").read_bytes()
    header = a.split(b"\n\n")[0].decode("ascii")
    assert not re.search(r"\d{4}-\d{2}-\d{2}", header), "the .seg.nrrd header carries a date"
    assert a == b, "two writes of the same labels differ"


def test_a_label_outside_the_table_is_refused_and_nothing_is_written(oblique_labels, tmp_path):
    """A value the table does not know would become a nameless segment: refuse it in one line."""
    bad = sitk.Cast(oblique_labels, sitk.sitkUInt8) + 0
    bad[3, 3, 3] = 42
    out = tmp_path / "bad.seg.nrrd"
    with pytest.raises(InputError, match="42"):
        segio.write_label_seg_nrrd(bad, out)
    assert not any(tmp_path.iterdir()), "a refused label map left a file behind"


# ---------------------------------------------------------------- models

def lps_surface(labels: sitk.Image, value: int) -> vtk.vtkPolyData:
    """Discrete surface of one label in LPS mm, for any grid direction: built on the voxel
    index grid, then mapped by the image's index-to-LPS matrix."""
    image = vtk.vtkImageData()
    image.SetDimensions(labels.GetSize())
    image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(sitk.GetArrayFromImage(labels).ravel(), deep=True))
    surface = vtk.vtkDiscreteFlyingEdges3D()
    surface.SetInputData(image)
    surface.SetValue(0, value)
    surface.Update()
    transform = vtk.vtkTransform()
    matrix = vtk.vtkMatrix4x4()
    for r, row in enumerate(segio.ijk_to_lps(labels)):
        for c, v in enumerate(row):
            matrix.SetElement(r, c, v)
    transform.SetMatrix(matrix)
    to_lps = vtk.vtkTransformPolyDataFilter()
    to_lps.SetTransform(transform)
    to_lps.SetInputData(surface.GetOutput())
    to_lps.Update()
    return to_lps.GetOutput()


@pytest.fixture(params=["seg3d mask grid", "seg3d T1 grid", "phantom"])
def skull_labels(request):
    if request.param == "phantom":
        pytest.importorskip("BrainMeshLib.phantom.writer", reason="the phantom has not landed yet")
        return sitk.ReadImage(str(request.getfixturevalue("phantom_dir") / "truth" / "labels.nii.gz"), sitk.sitkUInt8)
    return request.getfixturevalue("seg3d_mask_grid_labels" if request.param == "seg3d mask grid"
                                   else "seg3d_t1_grid_labels")


def test_slicer_places_a_surface_model_on_the_skull_it_came_from(skull_labels, tmp_path):
    """A surface written in LPS must land on the same anatomy in Slicer's RAS world: each
    sampled model point, as Slicer has it, must lie between a skull and a non-skull voxel
    of the segmentation Slicer loaded from the same labels (a mirror or a one-voxel shift
    fails this)."""
    labels = skull_labels
    surface = lps_surface(labels, label_table.SKULL)
    path = vtkio.write_mesh(surface, tmp_path / "skull.vtp")

    scene = new_scene()
    model = scene.AddNewNodeByClass("vtkMRMLModelNode", "skull")
    storage = scene.AddNewNodeByClass("vtkMRMLModelStorageNode")
    storage.SetFileName(str(path))
    assert storage.ReadData(model), "Slicer's model storage node could not read the .vtp"
    ras = numpy_support.vtk_to_numpy(model.GetPolyData().GetPoints().GetData()).astype(float)
    lps_written = numpy_support.vtk_to_numpy(surface.GetPoints().GetData()).astype(float)
    assert np.allclose(ras @ LPS_TO_RAS, lps_written, atol=1e-4), "Slicer did not read the surface as LPS"

    seg_path = segio.write_label_seg_nrrd(labels, tmp_path / "labels.seg.nrrd")
    seg = read_with_slicer_segmentation_storage(scene, seg_path)
    skull_lm = seg.GetSegmentation().GetSegment("skull").GetRepresentation("Binary labelmap")
    m = vtk.vtkMatrix4x4()
    skull_lm.GetWorldToImageMatrix(m)
    sample = ras[:: max(1, len(ras) // 3000)]
    ijk = (vtk_matrix(m) @ np.c_[sample, np.ones(len(sample))].T).T[:, :3]
    extent = np.array(skull_lm.GetExtent()[::2])
    skull = image_array(skull_lm) == label_table.SKULL
    # a vertex of the discrete surface sits half-way between a skull voxel and its neighbour
    any_skull = np.zeros(len(ijk), dtype=bool)
    any_other = np.zeros(len(ijk), dtype=bool)
    for offset in np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5])).T.reshape(-1, 3):
        idx = np.round(ijk + offset * 0.999).astype(int) - extent
        ok = np.all((idx >= 0) & (idx < skull.shape[::-1]), axis=1)
        value = np.zeros(len(ijk), dtype=bool)
        value[ok] = skull[idx[ok, 2], idx[ok, 1], idx[ok, 0]]
        any_skull |= value
        any_other |= ~value
    off = np.count_nonzero(~(any_skull & any_other))
    assert off == 0, f"{off} of {len(ijk)} model points are not on the skull boundary in Slicer"


# ---------------------------------------------------------------- markups curves

def test_slicer_reads_every_branch_as_a_curve_with_its_radius(centerlines, tmp_path):
    """The vessel tree reaches the user as curves (one per branch) with a Radius measurement,
    at the right place in Slicer's RAS world, following the full centerline closely."""
    path = markups.write_centerlines_mrk_json(centerlines, tmp_path / "centerlines.mrk.json",
                                              control_point_spacing_mm=2.0)
    scene = new_scene()
    curves = load_markups(scene, path)
    assert len(curves) == centerlines.GetNumberOfCells(), "not one curve per branch"
    points = numpy_support.vtk_to_numpy(centerlines.GetPoints().GetData())
    radius = numpy_support.vtk_to_numpy(centerlines.GetPointData().GetArray("Radius"))
    types = numpy_support.vtk_to_numpy(centerlines.GetCellData().GetArray("Type"))
    ids = vtk.vtkIdList()
    for cell, curve in enumerate(curves):
        centerlines.GetCellPoints(cell, ids)
        branch = np.array([ids.GetId(k) for k in range(ids.GetNumberOfIds())])
        expected_name = markups.curve_name(types[cell], 10 + cell)
        assert curve.GetName() == expected_name, f"curve {cell} is named {curve.GetName()}"
        n = curve.GetNumberOfControlPoints()
        assert 2 <= n < len(branch) or len(branch) <= 2, f"{expected_name}: long branch not subsampled"
        ras = np.array([curve.GetNthControlPointPosition(k) for k in range(n)])
        lps = ras @ LPS_TO_RAS
        # every control point is a centerline point of this branch, in order, ends kept
        nearest = np.array([np.argmin(np.linalg.norm(points[branch] - p, axis=1)) for p in lps])
        assert np.allclose(points[branch][nearest], lps, atol=1e-3), f"{expected_name}: control point off the centerline"
        assert nearest[0] == 0 and nearest[-1] == len(branch) - 1, f"{expected_name}: branch ends lost"
        assert np.all(np.diff(nearest) > 0), f"{expected_name}: control points out of order"
        measurement = curve.GetMeasurement("Radius")
        assert measurement is not None, f"{expected_name}: the curve carries no radius"
        values = numpy_support.vtk_to_numpy(measurement.GetControlPointValues())
        assert np.allclose(values, radius[branch][nearest], atol=1e-4), f"{expected_name}: radius values changed"
        assert measurement.GetUnits() == "mm", f"{expected_name}: radius not in mm"
        dense = numpy_support.vtk_to_numpy(curve.GetCurvePointsWorld().GetData()) @ LPS_TO_RAS
        gap = distance_to_polyline(points[branch], dense).max()
        assert gap < 0.1, f"{expected_name}: Slicer's curve strays {gap:.2f} mm from the centerline"


def test_curves_read_back_into_centerlines(centerlines, tmp_path):
    """Curves edited in Slicer come back to the vessel stage as centerline polydata."""
    path = markups.write_centerlines_mrk_json(centerlines, tmp_path / "c.mrk.json", 0)
    back = markups.read_centerlines_mrk_json(path)
    assert back.GetNumberOfCells() == centerlines.GetNumberOfCells(), "branches lost"
    assert back.GetNumberOfPoints() == centerlines.GetNumberOfPoints(), "points lost"
    assert np.allclose(numpy_support.vtk_to_numpy(back.GetPoints().GetData()),
                       numpy_support.vtk_to_numpy(centerlines.GetPoints().GetData()), atol=1e-4), "points moved"
    for array, data in (("Radius", "point"), ("Type", "cell"), ("BranchId", "cell")):
        get = (lambda pd: pd.GetPointData()) if data == "point" else (lambda pd: pd.GetCellData())
        assert np.allclose(numpy_support.vtk_to_numpy(get(back).GetArray(array)),
                           numpy_support.vtk_to_numpy(get(centerlines).GetArray(array)), atol=1e-4), \
            f"{array} changed on the way back"


def test_the_same_centerlines_give_byte_identical_mrk_json(centerlines, tmp_path):
    """Deterministic outputs: the same tree, the same file."""
    a = markups.write_centerlines_mrk_json(centerlines, tmp_path / "a.mrk.json").read_bytes()
    b = markups.write_centerlines_mrk_json(centerlines, tmp_path / "b.mrk.json").read_bytes()
    assert a == b, "two writes of the same centerlines differ"
    assert json.loads(a)["markups"][0]["coordinateSystem"] == "LPS", "curves must say they are LPS"


def test_a_centerline_without_radius_is_refused(centerlines, tmp_path):
    """Curves without radius would silently lose what the flow model needs."""
    copy = vtk.vtkPolyData()
    copy.DeepCopy(centerlines)
    copy.GetPointData().RemoveArray("Radius")
    with pytest.raises(InputError, match="radius"):
        markups.write_centerlines_mrk_json(copy, tmp_path / "x.mrk.json")
    assert not any(tmp_path.iterdir()), "a refused centerline left a file behind"


# ---------------------------------------------------------------- tables

BRANCH_ROWS = [
    {"branch_id": 0, "system": "artery", "start_node": 0, "end_node": 1,
     "kind": "bifurcation-terminal", "length_mm": 12.3456789, "mean_radius_mm": 1.25,
     "min_radius_mm": 0.5, "tortuosity": 1.0312},
    {"branch_id": 1, "system": "vein", "start_node": 1, "end_node": 2,
     "kind": "terminal-terminal", "length_mm": 40.0, "mean_radius_mm": 2.0 / 3.0,
     "min_radius_mm": 0.25, "tortuosity": 1.5},
]


def test_slicer_reads_the_table_with_column_types_and_units(tmp_path):
    """In Slicer's table view the user must see numbers as numbers, with their units."""
    path = tables.write_table_tsv(BRANCH_ROWS, tmp_path / "branches.tsv",
                                  descriptions={"tortuosity": "path length / chord length"})
    scene = new_scene()
    node = scene.AddNewNodeByClass("vtkMRMLTableNode", "branches")
    storage = scene.AddNewNodeByClass("vtkMRMLTableStorageNode")
    storage.SetFileName(str(path))
    assert storage.ReadData(node), "Slicer's table storage node could not read the .tsv"
    table = node.GetTable()
    assert table.GetNumberOfRows() == len(BRANCH_ROWS), "rows lost"
    assert [table.GetColumnName(i) for i in range(table.GetNumberOfColumns())] == list(BRANCH_ROWS[0]), \
        "column order changed"
    assert table.GetColumnByName("length_mm").IsA("vtkDoubleArray"), "length_mm is not read as a number"
    assert table.GetColumnByName("branch_id").IsA("vtkIntArray"), "branch_id is not read as an integer"
    assert table.GetColumnByName("system").IsA("vtkStringArray"), "system is not read as text"
    for column, unit in (("length_mm", "mm"), ("mean_radius_mm", "mm"), ("min_radius_mm", "mm")):
        assert node.GetColumnUnitLabel(column) == unit, f"{column}: Slicer shows unit {node.GetColumnUnitLabel(column)!r}"
    assert node.GetColumnDescription("tortuosity") == "path length / chord length", "description lost"
    lengths = numpy_support.vtk_to_numpy(table.GetColumnByName("length_mm"))
    assert np.allclose(lengths, [r["length_mm"] for r in BRANCH_ROWS], atol=1e-6), "values changed"


def test_a_table_reads_back_with_its_units_and_the_same_bytes_twice(tmp_path):
    """Tables are compared between runs: fixed number formatting, same bytes, units kept."""
    a = tables.write_table_tsv(BRANCH_ROWS, tmp_path / "a.tsv", units={"tortuosity": "1"})
    as_numpy = [{k: (np.float32(v) if isinstance(v, float) and v in (40.0, 1.5, 0.25)
                     else np.int64(v) if isinstance(v, int) else v) for k, v in row.items()}
                for row in BRANCH_ROWS]  # stages hand numpy scalars: same text
    b = tables.write_table_tsv(as_numpy, tmp_path / "b.tsv", units={"tortuosity": "1"})
    assert a.read_bytes() == b.read_bytes(), "two writes of the same table differ"
    back = tables.read_table_tsv(a)
    assert back.units["length_mm"] == "mm" and back.units["tortuosity"] == "1", "units lost"
    assert back.types["branch_id"] == "int" and back.types["length_mm"] == "double", "column types lost"
    for row_in, row_out in zip(BRANCH_ROWS, back.rows()):
        for key, value in row_in.items():
            if isinstance(value, float):
                assert abs(row_out[key] - value) <= 5e-7, f"{key}: {row_out[key]} for {value}"
            else:
                assert row_out[key] == value, f"{key}: {row_out[key]!r} for {value!r}"


# ---------------------------------------------------------------- color table and terminology

def test_the_color_table_agrees_with_the_label_table():
    """Resources/BrainMeshColors.ctbl is what Slicer colors label maps with: it must say what
    labels.py says, and Slicer's color storage node must read it so."""
    path = ROOT / "Resources" / "BrainMeshColors.ctbl"
    assert path.read_text(encoding="utf-8") == segio.color_table_text(), \
        "Resources/BrainMeshColors.ctbl is stale: regenerate it with segio.write_color_table"
    scene = new_scene()
    node = scene.AddNewNodeByClass("vtkMRMLColorTableNode", "BrainMeshColors")
    storage = scene.AddNewNodeByClass("vtkMRMLColorTableStorageNode")
    storage.SetFileName(str(path))
    assert storage.ReadData(node), "Slicer could not read the color table"
    for lab in label_table.LABELS:
        # .ctbl has no spaces in names; Slicer reads "_" as a space ("grey matter")
        shown = node.GetColorName(lab.value)
        assert shown.replace(" ", "_") == lab.name, f"value {lab.value}: Slicer names it {shown}"
        rgba = [0.0] * 4
        node.GetColor(lab.value, rgba)
        assert np.allclose(rgba[:3], lab.color_float, atol=1 / 255), f"{lab.name}: Slicer shows another color"


def test_every_label_has_the_terminology_code_slicer_lists():
    """Slicer recognises a segment by its SNOMED CT code. Resources/BrainMeshTerminology.json
    holds the codes checked against Slicer's General Anatomy list (scalp and third ventricle,
    absent there, keep their SNOMED CT body-structure codes); Slicer's terminology logic must
    load it and labels.py must use the same codes."""
    path = ROOT / "Resources" / "BrainMeshTerminology.json"
    logic = slicer.vtkSlicerTerminologiesModuleLogic()
    assert logic.LoadTerminologyFromFile(str(path)) == "BrainMesh head compartments", \
        "Slicer's terminology logic does not load BrainMeshTerminology.json"
    document = json.loads(path.read_text(encoding="utf-8"))
    listed = {(c["CodeValue"], t["CodeValue"]): t["3dSlicerLabel"]
              for c in document["SegmentationCodes"]["Category"] for t in c["Type"]}
    wrong = []
    for lab in label_table.LABELS:
        code = (lab.category.split("^")[1], lab.type.split("^")[1])
        if listed.get(code) != lab.name:
            right = next((k for k, v in listed.items() if v == lab.name), None)
            wrong.append(f"{lab.name}: labels.py has {lab.category}/{lab.type}, Slicer lists "
                         f"category {right[0]} type {right[1]}")
    assert not wrong, "terminology codes in labels.py differ from Slicer's: " + "; ".join(wrong)


# ---------------------------------------------------------------- the phantom

@pytest.fixture(scope="module")
def phantom(request):
    pytest.importorskip("BrainMeshLib.phantom.writer", reason="the phantom has not landed yet")
    return request.getfixturevalue("phantom_dir")


def test_the_phantom_truth_labels_survive_the_trip_through_slicer(phantom, tmp_path):
    """The demo shows the phantom's truth as a segmentation: Slicer must hold every label at
    the same voxels."""
    truth = sitk.ReadImage(str(phantom / "truth" / "labels.nii.gz"), sitk.sitkUInt8)
    path = segio.write_label_seg_nrrd(truth, tmp_path / "truth.seg.nrrd")
    scene = new_scene()
    node = read_with_slicer_segmentation_storage(scene, path)
    arr = sitk.GetArrayViewFromImage(truth)
    present = sorted(int(v) for v in np.unique(arr) if v)
    assert present == [lab.value for lab in label_table.LABELS], f"phantom labels present: {present}"
    for value in present:
        name = label_table.BY_VALUE[value].name
        positions = slicer_segment_positions_lps(scene, node, name)
        assert len(positions) == np.count_nonzero(arr == value), f"{name}: voxel count differs in Slicer"
        assert np.all(labels_at(truth, positions) == value), f"{name}: Slicer's voxels are displaced"


def test_the_phantom_centerlines_become_curves_with_true_radii(phantom, tmp_path):
    """True centerlines as curves: every branch present, radii equal to the truth."""
    truth = vtkio.read_mesh(phantom / "truth" / "centerlines.vtp")
    path = markups.write_centerlines_mrk_json(truth, tmp_path / "centerlines.mrk.json")
    scene = new_scene()
    curves = load_markups(scene, path)
    n_branches = sum(1 for c in range(truth.GetNumberOfCells()) if truth.GetCell(c).GetNumberOfPoints() >= 2)
    assert len(curves) == n_branches, f"{len(curves)} curves for {n_branches} branches"
    points = numpy_support.vtk_to_numpy(truth.GetPoints().GetData())
    radius = numpy_support.vtk_to_numpy(truth.GetPointData().GetArray("Radius"))
    for curve in curves[:: max(1, len(curves) // 20)]:
        lps = np.array([curve.GetNthControlPointPosition(k) for k in range(curve.GetNumberOfControlPoints())]) @ LPS_TO_RAS
        values = numpy_support.vtk_to_numpy(curve.GetMeasurement("Radius").GetControlPointValues())
        nearest = [np.argmin(np.linalg.norm(points - p, axis=1)) for p in lps]
        assert np.allclose(points[nearest], lps, atol=1e-3), f"{curve.GetName()}: control points moved"
        assert np.allclose(radius[nearest], values, atol=1e-4), f"{curve.GetName()}: radius differs from truth"
