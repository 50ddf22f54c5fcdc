"""The scene writer: a .mrml (and .mrb) that a fresh MRML scene imports with every node.

The user opens scene.mrml (or drags scene.mrb) into Slicer and must find every result of
the run, in one folder, with the docs/DESIGN.md colors, each node reading its file. Checked with
slicer-core's real MRML: a fresh vtkMRMLScene imports what we wrote. Data: the Seg3D head
(real T1 and masks), synthetic centerlines, a synthetic moved volume with a known rigid
transform, and the phantom demo scene once the phantom exists.
"""

import json
import re

import numpy as np
import pytest
import SimpleITK as sitk
import vtk
from vtk.util import numpy_support

from conftest import real_data

slicer = pytest.importorskip("slicer")

from BrainMeshLib.core import labels as label_table  # noqa: E402
from BrainMeshLib.io import markups  # noqa: E402
from BrainMeshLib.slicer.mrml import SceneBuilder, demo_scene, save_mrb
from BrainMeshLib.slicer.nodes import (curve_nodes_from_centerlines, image_from_volume_node,
                                       labels_from_segmentation_node, load_scene, model_node_from_polydata, new_scene,
                                       nodes_by_class, place_in_folder, polydata_from_model_node,
                                       segmentation_node_from_labels, table_node_from_table, volume_node_from_image)
from BrainMeshLib.io import segio
from BrainMeshLib.io import tables
from BrainMeshLib.io import vtkio
from BrainMeshLib.core.errors import InputError  # noqa: E402
from test_slicer_formats import BRANCH_ROWS, synthetic_centerlines, vtk_matrix  # noqa: E402

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0])
FOLDER = "BrainMesh test run"
#: the rigid transform of the moved volume: fixed (T1) points -> moving (MRA) points, LPS
ROTATION_RAD = (0.05, -0.08, 0.12)
TRANSLATION_MM = (4.0, -6.5, 3.0)


def surface_of(labels: sitk.Image, value: int) -> vtk.vtkPolyData:
    """Discrete surface of one label in LPS (the label map's direction is the identity)."""
    assert np.allclose(labels.GetDirection(), np.eye(3).ravel())
    image = vtk.vtkImageData()
    image.SetDimensions(labels.GetSize())
    image.SetSpacing(labels.GetSpacing())
    image.SetOrigin(labels.GetOrigin())
    image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(sitk.GetArrayFromImage(labels).ravel(), deep=True))
    surface = vtk.vtkDiscreteFlyingEdges3D()
    surface.SetInputData(image)
    surface.SetValue(0, value)
    surface.Update()
    return surface.GetOutput()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run folder as the pipeline leaves it, with a scene written over it."""
    out = tmp_path_factory.mktemp("run")
    t1_path = real_data("seg3d_mit", "MR_T1_wholehead.nii.gz")
    t1 = sitk.ReadImage(str(t1_path))
    brain = sitk.ReadImage(str(real_data("seg3d_mit", "Brain.nrrd")))
    skull = sitk.ReadImage(str(real_data("seg3d_mit", "Skull.nrrd")))
    arr = np.zeros(sitk.GetArrayViewFromImage(brain).shape, dtype=np.uint8)
    arr[sitk.GetArrayViewFromImage(brain) > 0] = label_table.GREY_MATTER
    arr[sitk.GetArrayViewFromImage(skull) > 0] = label_table.SKULL
    mask_grid = sitk.GetImageFromArray(arr)
    mask_grid.CopyInformation(brain)
    labels = sitk.Resample(mask_grid, t1, sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    sitk.WriteImage(labels, str(out / "labels.nii.gz"), True)
    segio.write_label_seg_nrrd(labels, out / "compartments.seg.nrrd")
    (out / "surfaces").mkdir()
    for name in ("skull", "grey_matter"):
        vtkio.write_mesh(surface_of(mask_grid, label_table.BY_NAME[name].value), out / "surfaces" / f"{name}.vtp")
    markups.write_centerlines_mrk_json(synthetic_centerlines(), out / "centerlines.mrk.json")
    tables.write_table_tsv(BRANCH_ROWS, out / "branches.tsv")
    # a small "MRA" on its own grid and the rigid transform that registers it
    mra = sitk.Image(24, 20, 16, sitk.sitkFloat32) + 1.0
    mra.SetSpacing((0.8, 0.8, 1.2))
    mra.SetOrigin((-10.0, 20.0, 30.0))
    (out / "registration").mkdir()
    sitk.WriteImage(mra, str(out / "registration" / "MRA.nii.gz"))
    transform = sitk.Euler3DTransform((0, 0, 0), *ROTATION_RAD, TRANSLATION_MM)
    sitk.WriteTransform(transform, str(out / "registration" / "MRA_to_T1.tfm"))

    builder = (SceneBuilder(FOLDER)
               .add_volume("T1", t1_path)
               .add_volume("MRA", out / "registration" / "MRA.nii.gz")
               .add_volume("labels", out / "labels.nii.gz", labelmap=True)
               .add_segmentation("compartments", out / "compartments.seg.nrrd", reference_volume="T1")
               .add_model("skull", out / "surfaces" / "skull.vtp", folder="surfaces")
               .add_model("grey_matter", out / "surfaces" / "grey_matter.vtp", folder="surfaces")
               .add_curves("centerlines", out / "centerlines.mrk.json")
               .add_table("branches", out / "branches.tsv")
               .add_transform("MRA to T1", out / "registration" / "MRA_to_T1.tfm", applies_to=["MRA"]))
    builder.write(out / "scene.mrml", out / "scene.mrb")
    return out


@pytest.fixture(scope="module")
def imported(run_dir):
    return load_scene(run_dir / "scene.mrml")


@pytest.fixture(scope="module")
def imported_bundle(run_dir):
    return load_scene(run_dir / "scene.mrb")


EXPECTED_CLASSES = {
    "vtkMRMLScalarVolumeNode": ["T1", "MRA"],
    "vtkMRMLLabelMapVolumeNode": ["labels"],
    "vtkMRMLSegmentationNode": ["compartments"],
    "vtkMRMLModelNode": ["skull", "grey_matter"],
    "vtkMRMLMarkupsCurveNode": ["artery_010", "artery_011", "vein_012"],
    "vtkMRMLTableNode": ["branches"],
    "vtkMRMLLinearTransformNode": ["MRA to T1"],
    "vtkMRMLColorTableNode": ["BrainMeshColors"],
}


def check_nodes_and_colors(scene, where: str) -> None:
    for class_name, names in EXPECTED_CLASSES.items():
        found = [n.GetName() for n in nodes_by_class(scene, class_name)]
        assert sorted(found) == sorted(names), f"{where}: {class_name} nodes {found}, expected {names}"
    for model in nodes_by_class(scene, "vtkMRMLModelNode"):
        color = model.GetDisplayNode().GetColor()
        assert np.allclose(color, label_table.BY_NAME[model.GetName()].color_float, atol=1e-4), \
            f"{where}: model {model.GetName()} shows color {color}"
    for curve in nodes_by_class(scene, "vtkMRMLMarkupsCurveNode"):
        label = label_table.ARTERIES if curve.GetName().startswith("artery") else label_table.VEINS
        assert np.allclose(curve.GetDisplayNode().GetColor(), label_table.BY_VALUE[label].color_float, atol=1e-4), \
            f"{where}: curve {curve.GetName()} has the wrong color"
    segmentation = nodes_by_class(scene, "vtkMRMLSegmentationNode")[0].GetSegmentation()
    for name in ("skull", "grey_matter"):
        segment = segmentation.GetSegment(name)
        assert segment is not None, f"{where}: segment {name} missing"
        assert np.allclose(segment.GetColor(), label_table.BY_NAME[name].color_float, atol=1e-5), \
            f"{where}: segment {name} color"


def test_a_fresh_scene_imports_every_node_with_its_colors(imported):
    """Opening scene.mrml shows every result: right classes, names and docs/DESIGN.md colors."""
    check_nodes_and_colors(imported, "scene.mrml")


def test_every_node_reads_its_file(imported, run_dir):
    """A node without data is an empty entry in the data tree: each storage node must read."""
    t1 = nodes_by_class(imported, "vtkMRMLScalarVolumeNode")[0]
    assert t1.GetImageData() is not None and t1.GetImageData().GetDimensions() == (160, 232, 160), \
        "the T1 volume did not load"
    labels = nodes_by_class(imported, "vtkMRMLLabelMapVolumeNode")[0]
    assert labels.GetImageData() is not None, "the label map did not load"
    color_node = labels.GetDisplayNode().GetColorNode()
    assert color_node is not None and color_node.GetName() == "BrainMeshColors", "label map not colored by BrainMeshColors"
    assert color_node.GetColorName(label_table.SKULL) == "skull", "color table did not load"
    for model in nodes_by_class(imported, "vtkMRMLModelNode"):
        written = vtkio.read_mesh(run_dir / "surfaces" / f"{model.GetName()}.vtp")
        ras = numpy_support.vtk_to_numpy(model.GetPolyData().GetPoints().GetData())
        lps = numpy_support.vtk_to_numpy(written.GetPoints().GetData())
        assert np.allclose(ras @ LPS_TO_RAS, lps, atol=1e-4), f"model {model.GetName()} is not where it was written"
    seg = nodes_by_class(imported, "vtkMRMLSegmentationNode")[0]
    assert seg.GetSegmentation().GetNumberOfSegments() == 2, "segmentation did not load"
    for curve in nodes_by_class(imported, "vtkMRMLMarkupsCurveNode"):
        assert curve.GetNumberOfControlPoints() >= 2, f"curve {curve.GetName()} has no points"
        assert curve.GetMeasurement("Radius") is not None, f"curve {curve.GetName()} lost its radius"
    table = nodes_by_class(imported, "vtkMRMLTableNode")[0]
    assert table.GetNumberOfRows() == len(BRANCH_ROWS), "table did not load"
    assert table.GetColumnUnitLabel("length_mm") == "mm", "table units did not load"


def test_every_node_sits_in_the_run_folder(imported):
    """One subject-hierarchy folder per run keeps runs apart in the data tree."""
    sh = slicer.vtkMRMLSubjectHierarchyNode.GetSubjectHierarchyNode(imported)
    assert sh is not None, "the scene has no subject hierarchy"
    folder = sh.GetItemChildWithName(sh.GetSceneItemID(), FOLDER)
    assert folder, f"no folder {FOLDER!r} at the top of the data tree"
    for class_name, names in EXPECTED_CLASSES.items():
        if class_name == "vtkMRMLColorTableNode":
            continue
        for node in nodes_by_class(imported, class_name):
            item = sh.GetItemByDataNode(node)
            assert item, f"{node.GetName()} is not in the data tree"
            ancestors = []
            parent = sh.GetItemParent(item)
            while parent and parent != sh.GetSceneItemID():
                ancestors.append(parent)
                parent = sh.GetItemParent(parent)
            assert folder in ancestors, f"{node.GetName()} is outside the run folder"
    curves_folder = sh.GetItemChildWithName(folder, "centerlines")
    assert curves_folder and sh.GetNumberOfItemChildren(curves_folder) == 3, "curves not grouped in 'centerlines'"


def test_the_transform_brings_the_moving_volume_onto_the_fixed_one(imported):
    """The registration transform (fixed -> moving points, ITK convention) must, applied to
    the moving volume in Slicer, show each moving voxel where its fixed point is."""
    mra = next(n for n in nodes_by_class(imported, "vtkMRMLScalarVolumeNode") if n.GetName() == "MRA")
    transform = mra.GetParentTransformNode()
    assert transform is not None and transform.GetName() == "MRA to T1", "MRA is not under its transform"
    m = vtk.vtkMatrix4x4()
    transform.GetMatrixTransformToParent(m)
    itk = sitk.Euler3DTransform((0, 0, 0), *ROTATION_RAD, TRANSLATION_MM)
    for p in ([0.0, 0.0, 0.0], [30.0, -20.0, 55.0], [-70.0, 40.0, -10.0]):
        q = np.array(itk.TransformPoint(p))
        shown = (vtk_matrix(m) @ np.r_[LPS_TO_RAS @ q, 1.0])[:3]
        assert np.allclose(shown, LPS_TO_RAS @ np.array(p), atol=1e-4), \
            f"the moving point of {p} is shown {np.linalg.norm(shown - LPS_TO_RAS @ np.array(p)):.2f} mm off"


def test_the_segmentation_keeps_its_reference_volume(imported):
    """The Segment Editor paints on the reference volume's grid: the reference must survive."""
    seg = nodes_by_class(imported, "vtkMRMLSegmentationNode")[0]
    reference = seg.GetNodeReference(seg.GetReferenceImageGeometryReferenceRole())
    assert reference is not None and reference.GetName() == "T1", "segmentation lost its reference volume"


def test_the_bundle_opens_with_every_node_and_its_data(imported_bundle):
    """scene.mrb is what a user mails to a colleague: self-contained, opened by Slicer's
    bundle reader, every node present and loaded."""
    check_nodes_and_colors(imported_bundle, "scene.mrb")
    t1 = next(n for n in nodes_by_class(imported_bundle, "vtkMRMLScalarVolumeNode") if n.GetName() == "T1")
    assert t1.GetImageData() is not None and t1.GetImageData().GetDimensions() == (160, 232, 160), \
        "the T1 inside the bundle did not load"
    for i in range(imported_bundle.GetNumberOfNodes()):
        node = imported_bundle.GetNthNode(i)
        if node.IsA("vtkMRMLStorageNode") and node.GetFileName():
            assert "brainmesh-mrb-" in node.GetFileName(), f"{node.GetFileName()}: the bundle points outside itself"


def test_the_scene_file_carries_no_date(run_dir):
    """Runs are compared file by file: a date in the scene would make equal runs differ."""
    text = (run_dir / "scene.mrml").read_text(encoding="utf-8")
    assert not re.search(r"\d{4}-\d{2}-\d{2}", text), "scene.mrml carries a date"
    assert 'version="Slicer4.4.0"' in text, "scene.mrml does not carry Slicer's MRML version"


def test_a_missing_file_is_refused_before_any_scene_is_written(tmp_path):
    """A scene pointing at a missing file opens with holes: refuse it and write nothing."""
    builder = SceneBuilder().add_model("skull", tmp_path / "nowhere.vtp")
    with pytest.raises(InputError, match="nowhere.vtp"):
        builder.write(tmp_path / "scene.mrml", tmp_path / "scene.mrb")
    assert not any(tmp_path.iterdir()), "a refused scene left files behind"


# ---------------------------------------------------------------- the demo scene

@pytest.fixture(scope="module")
def phantom(request):
    pytest.importorskip("BrainMeshLib.phantom.writer", reason="the phantom has not landed yet")
    return request.getfixturevalue("phantom_dir")


def test_the_demo_scene_shows_the_phantom_truth(phantom, tmp_path):
    """The README's demo ends with a scene: the four volumes, the truth labels as a
    segmentation referenced to the T1, and the true centerlines as curves."""
    written = demo_scene(phantom, tmp_path, mrb=False)
    scene = load_scene(written["mrml"])
    volumes = sorted(n.GetName() for n in nodes_by_class(scene, "vtkMRMLScalarVolumeNode"))
    assert volumes == ["MRA", "MRV", "T1", "T2"], f"demo volumes: {volumes}"
    seg = nodes_by_class(scene, "vtkMRMLSegmentationNode")[0]
    names = sorted(seg.GetSegmentation().GetNthSegment(i).GetName()
                   for i in range(seg.GetSegmentation().GetNumberOfSegments()))
    assert names == sorted(lab.name for lab in label_table.LABELS), f"demo segments: {names}"
    curves = nodes_by_class(scene, "vtkMRMLMarkupsCurveNode")
    assert curves and all(c.GetMeasurement("Radius") is not None for c in curves), "demo curves lack radius"
    truth = json.loads((phantom / "truth" / "transforms.json").read_text(encoding="utf-8"))
    for volume in nodes_by_class(scene, "vtkMRMLScalarVolumeNode"):
        matrix = np.array(truth[volume.GetName()]["matrix"])
        if volume.GetName() == "T1":
            assert volume.GetParentTransformNode() is None, "the T1 is the reference, not transformed"
            continue
        transform = volume.GetParentTransformNode()
        assert transform is not None, f"{volume.GetName()} is not under its true transform"
        m = vtk.vtkMatrix4x4()
        transform.GetMatrixTransformToParent(m)
        p = np.array([10.0, -25.0, 40.0])  # a T1 point (LPS mm)
        q = matrix[:3, :3] @ p + matrix[:3, 3]  # where the modality sees it
        shown = (vtk_matrix(m) @ np.r_[LPS_TO_RAS @ q, 1.0])[:3]
        assert np.allclose(shown, LPS_TO_RAS @ p, atol=1e-3), f"{volume.GetName()} is not shown aligned with the T1"


# ---------------------------------------------------------------- in memory: results <-> nodes

@pytest.fixture(scope="module")
def oblique_image():
    """A small float volume on an oblique, anisotropic grid (a real test of axis handling)."""
    rng = np.random.default_rng(3)
    image = sitk.GetImageFromArray(rng.normal(100, 20, size=(9, 11, 13)).astype(np.float32))
    image.SetDirection(sitk.Euler3DTransform((0, 0, 0), 0.3, -0.2, 0.6).GetMatrix())
    image.SetSpacing((0.6, 0.9, 1.7))
    image.SetOrigin((12.0, -40.5, 7.25))
    return image


def test_a_volume_node_holds_the_image_at_its_physical_place(oblique_image):
    """The Logic hands volumes to Slicer in memory: voxels and geometry must survive, and a
    voxel's RAS position in Slicer must be its LPS position with x and y negated."""
    scene = new_scene()
    node = volume_node_from_image(scene, oblique_image, "T1")
    back = image_from_volume_node(node)
    assert np.array_equal(sitk.GetArrayViewFromImage(back), sitk.GetArrayViewFromImage(oblique_image)), "voxels changed"
    for attr in ("GetOrigin", "GetSpacing", "GetDirection"):
        assert np.allclose(getattr(back, attr)(), getattr(oblique_image, attr)(), atol=1e-9), f"{attr[3:]} changed"
    m = vtk.vtkMatrix4x4()
    node.GetIJKToRASMatrix(m)
    for index in ((0, 0, 0), (12, 10, 8), (5, 3, 7)):
        ras = (vtk_matrix(m) @ np.r_[index, 1.0])[:3]
        lps = np.array(oblique_image.TransformIndexToPhysicalPoint(index))
        assert np.allclose(ras, LPS_TO_RAS @ lps, atol=1e-9), f"voxel {index} is misplaced in Slicer"


def test_a_segmentation_node_holds_the_labels_and_gives_them_back(run_dir):
    """The review loop: labels -> segmentation node (what the user edits) -> labels, on the
    T1 grid, with the docs/DESIGN.md names and colors."""
    labels = sitk.ReadImage(str(run_dir / "labels.nii.gz"), sitk.sitkUInt8)
    scene = new_scene()
    node = segmentation_node_from_labels(scene, labels, "compartments")
    segmentation = node.GetSegmentation()
    for name in ("skull", "grey_matter"):
        segment = segmentation.GetSegment(name)
        assert segment is not None, f"no segment {name}"
        assert np.allclose(segment.GetColor(), label_table.BY_NAME[name].color_float, atol=1e-5), f"{name} color"
    segment = segmentation.GetSegment("skull")
    segment.SetName("Skull")  # a reviewer renames a segment: it must still map to skull
    back = labels_from_segmentation_node(node, labels)
    differ = np.count_nonzero(sitk.GetArrayViewFromImage(back) != sitk.GetArrayViewFromImage(labels))
    assert differ == 0, f"{differ} voxels changed label through the segmentation node"
    assert scene.GetNumberOfNodesByClass("vtkMRMLLabelMapVolumeNode") == 0, "temporary nodes left in the scene"


def test_models_and_curves_land_in_ras_and_come_back_in_lps(tmp_path):
    """Surfaces and centerlines handed to Slicer in memory keep their physical place and the
    docs/DESIGN.md colors; curves carry the radius."""
    scene = new_scene()
    sphere = vtk.vtkSphereSource()
    sphere.SetCenter(30.0, -12.0, 55.0)
    sphere.SetRadius(8.0)
    sphere.Update()
    model = model_node_from_polydata(scene, sphere.GetOutput(), "fourth_ventricle")
    center_ras = np.mean(numpy_support.vtk_to_numpy(model.GetPolyData().GetPoints().GetData()), axis=0)
    assert np.allclose(center_ras, [-30.0, 12.0, 55.0], atol=1e-3), "the model is not at its RAS position"
    assert np.allclose(model.GetDisplayNode().GetColor(), label_table.BY_NAME["fourth_ventricle"].color_float), \
        "model color is not the label color"
    back = polydata_from_model_node(model)
    assert np.allclose(numpy_support.vtk_to_numpy(back.GetPoints().GetData()),
                       numpy_support.vtk_to_numpy(sphere.GetOutput().GetPoints().GetData()), atol=1e-5), \
        "the model does not come back in LPS"
    centerlines = synthetic_centerlines()
    curves = curve_nodes_from_centerlines(scene, centerlines)
    assert [c.GetName() for c in curves] == ["artery_010", "artery_011", "vein_012"], "curve names"
    assert all(c.GetMeasurement("Radius") is not None and c.GetStorageNode() is None for c in curves), \
        "curves lack radius or point at a temporary file"
    first = np.array(curves[0].GetNthControlPointPosition(0))
    start = np.array(centerlines.GetPoint(0))
    assert np.allclose(first, LPS_TO_RAS @ start, atol=1e-3), "the first curve does not start where the branch does"
    folder = place_in_folder(scene, curves + [model], "BrainMesh run")
    sh = slicer.vtkMRMLSubjectHierarchyNode.GetSubjectHierarchyNode(scene)
    assert sh.GetNumberOfItemChildren(folder) == 4, "nodes not in the run folder"


def test_a_table_node_has_typed_columns_with_units():
    """Tables shown in Slicer from memory: numbers as numbers, with units."""
    scene = new_scene()
    node = table_node_from_table(scene, BRANCH_ROWS, "branches")
    assert node.GetNumberOfRows() == len(BRANCH_ROWS), "rows lost"
    assert node.GetTable().GetColumnByName("length_mm").IsA("vtkDoubleArray"), "length_mm not a number"
    assert node.GetColumnUnitLabel("mean_radius_mm") == "mm", "unit lost"
    assert node.GetStorageNode() is None, "the table points at a temporary file"


def test_a_scene_built_in_memory_saves_to_a_bundle_that_reopens_whole(oblique_image, tmp_path):
    """The Slicer module's results live in memory; "save as .mrb" (Slicer's own bundle
    writer) must reopen with every node, its data and colors, and leave the live scene as
    it was."""
    scene = new_scene()
    t1 = volume_node_from_image(scene, oblique_image, "T1")
    labels = sitk.Cast(sitk.BinaryThreshold(oblique_image, 100, 1e9, label_table.WHITE_MATTER, 0), sitk.sitkUInt8)
    seg = segmentation_node_from_labels(scene, labels, "compartments", reference_volume_node=t1)
    sphere = vtk.vtkSphereSource()
    sphere.SetCenter(5.0, -30.0, 12.0)
    sphere.Update()
    model = model_node_from_polydata(scene, sphere.GetOutput(), "white_matter")
    curves = curve_nodes_from_centerlines(scene, synthetic_centerlines())
    table = table_node_from_table(scene, BRANCH_ROWS, "branches")
    place_in_folder(scene, [t1, seg, model, table] + curves, FOLDER)
    n_nodes = scene.GetNumberOfNodes()

    path = save_mrb(scene, tmp_path / "review.mrb")
    assert scene.GetNumberOfNodes() == n_nodes, "saving the bundle changed the live scene"
    assert t1.GetStorageNode() is None and model.GetStorageNode() is None, "live nodes now point into a deleted folder"

    reopened = load_scene(path)
    names = {cls: sorted(n.GetName() for n in nodes_by_class(reopened, cls)) for cls in
             ("vtkMRMLScalarVolumeNode", "vtkMRMLSegmentationNode", "vtkMRMLModelNode",
              "vtkMRMLMarkupsCurveNode", "vtkMRMLTableNode")}
    assert names == {"vtkMRMLScalarVolumeNode": ["T1"], "vtkMRMLSegmentationNode": ["compartments"],
                     "vtkMRMLModelNode": ["white_matter"],
                     "vtkMRMLMarkupsCurveNode": ["artery_010", "artery_011", "vein_012"],
                     "vtkMRMLTableNode": ["branches"]}, f"bundle reopened with {names}"
    back = image_from_volume_node(nodes_by_class(reopened, "vtkMRMLScalarVolumeNode")[0])
    assert np.allclose(sitk.GetArrayViewFromImage(back), sitk.GetArrayViewFromImage(oblique_image)), "T1 voxels changed"
    assert np.allclose(back.GetDirection(), oblique_image.GetDirection(), atol=1e-6), "T1 axes changed"
    model_back = nodes_by_class(reopened, "vtkMRMLModelNode")[0]
    assert np.allclose(model_back.GetDisplayNode().GetColor(), label_table.BY_NAME["white_matter"].color_float), \
        "model color lost"
    center = np.mean(numpy_support.vtk_to_numpy(polydata_from_model_node(model_back).GetPoints().GetData()), axis=0)
    assert np.allclose(center, [5.0, -30.0, 12.0], atol=1e-3), "model moved"
    seg_back = nodes_by_class(reopened, "vtkMRMLSegmentationNode")[0]
    relabelled = labels_from_segmentation_node(seg_back, labels)
    assert np.array_equal(sitk.GetArrayViewFromImage(relabelled), sitk.GetArrayViewFromImage(labels)), \
        "segmentation voxels changed"
    assert all(c.GetMeasurement("Radius") is not None for c in nodes_by_class(reopened, "vtkMRMLMarkupsCurveNode")), \
        "curves lost their radius"
