"""The Slicer modules' Logic classes, headless on real MRML (slicer-core), on the 4 mm digital phantom.

What the user gets in the scene after a run of each module, checked node by node: the classes,
names, colors, references and folders Slicer's own modules would give, the physical place of the
results (a surface on its label's boundary, a centerline on the true vessel), and a scene that
survives saving to .mrb and reopening. The Logic runs the same calls the Apply button makes
(BrainMeshModuleLogic.process / VesselModuleLogic.process with the stages the parameter node
switches on), compiled from the module files against slicer-core (see slicer_harness.py).
"""


import numpy as np
import pytest
import SimpleITK as sitk
import vtk

slicer = pytest.importorskip("slicer")

import slicer_harness as harness  # noqa: E402 (after the skip: the harness needs slicer-core)
from BrainMeshLib.io import markups  # noqa: E402

#: share of sampled surface points that must lie within one voxel (4 mm) of their label's boundary
ON_BOUNDARY = 0.95
#: share of centerline control points within 1.5 voxels (6 mm) of the phantom's true centerlines
ON_TRUTH = 0.9


@pytest.fixture(scope="module")
def brainmesh(tmp_path_factory):
    return harness.brainmesh_run(tmp_path_factory)


@pytest.fixture(scope="module")
def vessels(tmp_path_factory):
    return harness.vessel_run(tmp_path_factory)


def _added(run, class_name):
    return {n.GetName(): n for n in run["added"] if n.IsA(class_name)}


def _color_of(node):
    return tuple(node.GetDisplayNode().GetColor())


# ------------------------------------------------------------------ BrainMeshModuleLogic

def test_the_brainmesh_run_made_the_stages_the_parameter_node_asked_for(brainmesh):
    """With a T1 and a T2 chosen, Apply runs registration, compartments and surfaces (with the tetrahedral
    mesh); the Logic must have run exactly these, so the user knows what the scene shows."""
    stages = [stage for stage, _seconds in brainmesh["logic"].stageLog]
    assert stages == ["registration", "compartments", "surfaces"], f"the Logic ran {stages}"


def test_the_t2_comes_back_under_its_registration_transform(brainmesh):
    """Registration results are a transform node with the moved volume under it (as Slicer's registration
    modules show them), and the user's own T2 is left where it was."""
    transforms = _added(brainmesh, "vtkMRMLLinearTransformNode")
    volumes = _added(brainmesh, "vtkMRMLScalarVolumeNode")
    assert sorted(transforms) == ["T2 to T1"], f"the transform nodes are {sorted(transforms)}"
    moved = volumes.get("T2 moved")
    assert moved is not None, f"no moved T2 reached the scene (new volumes: {sorted(volumes)})"
    assert moved.GetParentTransformNode() is transforms["T2 to T1"], "'T2 moved' is not under 'T2 to T1'"
    assert moved.GetImageData() is not None and moved.GetImageData().GetNumberOfPoints() > 0, "'T2 moved' is empty"
    assert brainmesh["volumes"]["T2"].GetParentTransformNode() is None, "the user's own T2 was moved"
    matrix = vtk.vtkMatrix4x4()
    transforms["T2 to T1"].GetMatrixTransformToParent(matrix)
    identity = np.allclose([[matrix.GetElement(r, c) for c in range(4)] for r in range(4)], np.eye(4), atol=1e-3)
    assert not identity, "the T2 transform is the identity: the phantom's T2 is rotated and shifted"


def test_one_segmentation_referenced_to_the_t1_with_named_colored_tagged_segments(brainmesh):
    """The compartments reach the user as one segmentation on the T1's grid (so the Segment Editor edits on
    it), its segments named and colored as the label table says and tagged with their terminology (so
    Slicer's terminology-aware tools know what each segment is)."""
    from BrainMeshLib.core import labels as label_table
    segmentations = _added(brainmesh, "vtkMRMLSegmentationNode")
    assert len(segmentations) == 1, f"expected one segmentation, got {sorted(segmentations)}"
    node = next(iter(segmentations.values()))
    assert brainmesh["parameters"].outputSegmentation is node, "the parameter node does not hold the segmentation"
    t1 = brainmesh["volumes"]["T1"]
    reference = node.GetNodeReference(node.GetReferenceImageGeometryReferenceRole())
    assert reference is t1, f"the segmentation is referenced to {reference.GetName() if reference else None}, not T1"
    names = harness.segment_names(node)
    for must in ("scalp", "skull", "csf", "grey_matter", "white_matter"):
        assert must in names, f"the segmentation has no '{must}' segment (segments: {names})"
    segmentation = node.GetSegmentation()
    for name in names:
        label = label_table.BY_NAME.get(name)
        assert label is not None, f"segment '{name}' is not a label of the table"
        segment = segmentation.GetSegment(segmentation.GetSegmentIdBySegmentName(name))
        assert segment.GetColor() == pytest.approx(label.color_float, abs=1e-3), f"'{name}' is not in its table color"
        tag = vtk.mutable("")
        assert segment.GetTag("TerminologyEntry", tag) and label.type in str(tag), \
            f"'{name}' carries no terminology of {label.type} (tag {str(tag)!r})"


def test_the_user_sees_the_t1_the_moved_t2_and_the_segmentation_in_every_view(brainmesh):
    """Results that reach the scene but not the views look like an empty run: every slice view must show the
    T1 with the moved T2 over it, the segmentation must have its 3D surface shown, and the 3D camera must look
    at the head (its focal point within 10 mm of the T1's centre, the head in front of it)."""
    scene, volumes = brainmesh["scene"], brainmesh["volumes"]
    moved = _added(brainmesh, "vtkMRMLScalarVolumeNode")["T2 moved"]
    composites = harness.nodes(scene, "vtkMRMLSliceCompositeNode")
    assert len(composites) == 3, "the harness scene lacks Slicer's three slice views"
    for composite in composites:
        assert composite.GetBackgroundVolumeID() == volumes["T1"].GetID(), \
            f"the {composite.GetLayoutName()} view does not show the T1"
        assert composite.GetForegroundVolumeID() == moved.GetID() and 0 < composite.GetForegroundOpacity() < 1, \
            f"the {composite.GetLayoutName()} view does not show the moved T2 over the T1"
    segmentation = brainmesh["parameters"].outputSegmentation
    display = segmentation.GetDisplayNode()
    assert segmentation.GetSegmentation().ContainsRepresentation("Closed surface"), \
        "the segmentation has no closed surface: the 3D view shows nothing of it"
    assert display.GetVisibility() and display.GetVisibility2D() and display.GetVisibility3D(), \
        "the segmentation is hidden in the slice or 3D views"
    bounds = [0.0] * 6
    volumes["T1"].GetRASBounds(bounds)
    centre = np.array([(bounds[2 * k] + bounds[2 * k + 1]) / 2 for k in range(3)])
    size = np.linalg.norm([bounds[2 * k + 1] - bounds[2 * k] for k in range(3)])
    camera = harness.nodes(scene, "vtkMRMLCameraNode")[0]
    focal, position = np.array(camera.GetFocalPoint()), np.array(camera.GetPosition())
    assert np.linalg.norm(focal - centre) <= 10.0, f"the 3D view looks at {focal}, the head's centre is {centre}"
    assert size <= np.linalg.norm(position - focal) <= 5 * size, "the camera is inside the head or far beyond it"


def test_each_surface_is_a_model_in_its_label_color(brainmesh):
    """Every surface file becomes one model (no second copy from the STL export) in the label table's
    color, so the 3D view matches the segmentation; the tetrahedral mesh is a model of tetrahedra."""
    from BrainMeshLib.core import labels as label_table
    written = sorted(p.stem for p in (brainmesh["out"] / "surfaces").glob("*.vtp"))
    models = _added(brainmesh, "vtkMRMLModelNode")
    names = [n.GetName() for n in brainmesh["added"] if n.IsA("vtkMRMLModelNode")]
    assert len(names) == len(set(names)), f"models appear twice: {sorted(names)}"
    assert set(written) <= set(models), f"surfaces without a model: {sorted(set(written) - set(models))}"
    for name in written:
        assert models[name].GetPolyData().GetNumberOfPoints() > 0, f"the '{name}' model is empty"
        assert _color_of(models[name]) == pytest.approx(label_table.BY_NAME[name].color_float, abs=1e-3), \
            f"the '{name}' model is not in its label color"
    mesh = models.get("head_mesh")
    assert mesh is not None, f"the tetrahedral head mesh is not a model (models: {sorted(models)})"
    grid = mesh.GetMesh()
    assert grid.GetNumberOfCells() > 0 and all(grid.GetCellType(i) == vtk.VTK_TETRA
                                               for i in range(0, grid.GetNumberOfCells(), 97)), \
        "the head mesh model holds no tetrahedra"


def _boundary_distance_mm(labels, values):
    """Distance (mm) of each voxel centre to the boundary of the union of *values* (EDT both sides)."""
    from scipy import ndimage
    inside = np.isin(sitk.GetArrayViewFromImage(labels), values)
    spacing = labels.GetSpacing()[::-1]
    return np.where(inside, ndimage.distance_transform_edt(inside, sampling=spacing),
                    ndimage.distance_transform_edt(~inside, sampling=spacing)) - 0.5 * min(spacing)


def _sample_distance(distance, labels, points_lps):
    index = np.array([labels.TransformPhysicalPointToContinuousIndex(tuple(map(float, p))) for p in points_lps])
    ijk = np.rint(index).astype(int)
    size = np.array(labels.GetSize())
    inside = np.all((ijk >= 0) & (ijk < size), axis=1)
    out = np.full(len(ijk), np.inf)
    out[inside] = distance[ijk[inside, 2], ijk[inside, 1], ijk[inside, 0]]
    return out


def test_the_surface_models_lie_on_their_label_boundary_in_physical_space(brainmesh):
    """A model must sit where its compartment is in the T1: points of each main surface, taken from the scene
    (RAS) back to LPS, lie within one voxel of the boundary of the labels it encloses. The same points read
    without the RAS-to-LPS flip must not (the check sees a mix-up of the two frames)."""
    from BrainMeshLib.surfaces.tree import SURFACE_TREE
    labels = sitk.ReadImage(str(brainmesh["out"] / "labels.nii.gz"), sitk.sitkUInt8)
    voxel_mm = max(labels.GetSpacing())
    children = {}
    for name, value, parent in SURFACE_TREE:
        children.setdefault(parent, []).append(name)
    value_of = {name: value for name, value, _parent in SURFACE_TREE}

    def enclosed(name):
        return [value_of[name]] + [v for child in children.get(name, []) for v in enclosed(child)]

    models = _added(brainmesh, "vtkMRMLModelNode")
    rng = np.random.default_rng(0)
    for name in ("scalp", "skull", "csf", "grey_matter", "white_matter"):
        points = harness.model_points_lps(models[name])
        points = points[rng.choice(len(points), size=min(400, len(points)), replace=False)]
        distance = _boundary_distance_mm(labels, enclosed(name))
        near = float(np.mean(_sample_distance(distance, labels, points) <= voxel_mm))
        flipped = float(np.mean(_sample_distance(distance, labels, points * np.array([-1.0, -1.0, 1.0])) <= voxel_mm))
        assert near >= ON_BOUNDARY, (f"only {100 * near:.0f} % of the '{name}' model lies within {voxel_mm:g} mm of "
                                     f"its label boundary (want {100 * ON_BOUNDARY:.0f} %)")
        assert flipped < near - 0.3, (f"the '{name}' check cannot tell RAS from LPS: {100 * flipped:.0f} % of the "
                                      f"un-flipped points also lie on the boundary")


def test_the_biometrics_and_mesh_quality_are_tables_with_the_file_rows(brainmesh):
    """The biometrics and the mesh quality reach the user as table nodes with the rows of the .tsv files and
    the docs/DESIGN.md columns (a table that lost rows would hide a compartment)."""
    from BrainMeshLib.io.tables import read_table_tsv
    tables = _added(brainmesh, "vtkMRMLTableNode")
    for name, columns in (("biometrics", ("structure", "quantity", "value", "unit", "reference_low",
                                          "reference_high", "status")),
                          ("mesh_quality", ("mesh", "measure", "min", "mean", "max", "fraction_ok"))):
        assert name in tables, f"no '{name}' table (tables: {sorted(tables)})"
        table = tables[name]
        rows = read_table_tsv(brainmesh["out"] / f"{name}.tsv").rows()
        assert table.GetNumberOfRows() == len(rows) > 0, \
            f"the '{name}' table has {table.GetNumberOfRows()} rows, the file {len(rows)}"
        header = [table.GetColumnName(i) for i in range(table.GetNumberOfColumns())]
        assert list(columns) == header[:len(columns)], f"the '{name}' table's columns are {header}"
    biometrics = tables["biometrics"]
    structures = {biometrics.GetCellText(r, 0) for r in range(biometrics.GetNumberOfRows())}
    assert {"skull", "grey_matter", "white_matter"} <= structures, f"biometrics rows: {sorted(structures)}"


def _results(run):
    """The data nodes a run added (color tables excepted: Slicer keeps those in its Colors module, not in the
    data tree)."""
    return [n for n in run["added"] if (n.IsA("vtkMRMLStorableNode") or n.IsA("vtkMRMLTransformNode"))
            and not n.IsA("vtkMRMLColorNode")]


def test_every_brainmesh_result_is_in_the_runs_one_folder(brainmesh):
    """Everything a run adds sits under one subject-hierarchy folder named after the run, so the user can
    hide, delete or export a run as one item."""
    folder = f"BrainMesh {brainmesh['out'].name}"
    data = _results(brainmesh)
    assert data, "the run added no data node"
    outside = [n.GetName() for n in data if harness.top_folder(brainmesh["scene"], n) != folder]
    assert not outside, f"not under the folder '{folder}': {outside}"


def _scene_summary(scene):
    """What a user would look for after reopening: per class the node names; data sizes; references."""
    summary = {}
    for class_name in ("vtkMRMLSegmentationNode", "vtkMRMLModelNode", "vtkMRMLLinearTransformNode",
                       "vtkMRMLTableNode", "vtkMRMLMarkupsCurveNode", "vtkMRMLScalarVolumeNode"):
        for node in harness.nodes(scene, class_name):
            if node.GetClassName() != class_name:
                continue
            if class_name == "vtkMRMLSegmentationNode":
                size = tuple(sorted(harness.segment_names(node)))
            elif class_name == "vtkMRMLModelNode":
                size = node.GetMesh().GetNumberOfPoints() if node.GetMesh() else 0
            elif class_name == "vtkMRMLTableNode":
                size = node.GetNumberOfRows()
            elif class_name == "vtkMRMLMarkupsCurveNode":
                radius = node.GetMeasurement("Radius")
                size = (node.GetNumberOfControlPoints(),
                        radius.GetControlPointValues().GetNumberOfTuples() if radius is not None else None)
            elif class_name == "vtkMRMLScalarVolumeNode":
                size = node.GetImageData().GetDimensions() if node.GetImageData() else None
            else:
                size = None
            transform = node.GetParentTransformNode() if node.IsA("vtkMRMLTransformableNode") else None
            parent = transform.GetName() if transform is not None else None
            summary[(class_name, node.GetName())] = (size, parent)
    return summary


def _save_and_reload(run, tmp_path):
    from BrainMeshLib.slicer.mrml import save_mrb
    from BrainMeshLib.slicer.nodes import load_scene
    bundle = save_mrb(run["scene"], tmp_path / "scene.mrb")
    return load_scene(bundle)


def test_the_brainmesh_scene_saves_to_mrb_and_reopens_with_every_result(brainmesh, tmp_path):
    """The user saves the scene as a .mrb and reopens it later (or sends it): every node of the run must come
    back with its data, the moved T2 still under its transform, the segmentation still on the T1."""
    before = _scene_summary(brainmesh["scene"])
    reopened = _save_and_reload(brainmesh, tmp_path)
    after = _scene_summary(reopened)
    missing = sorted(set(before) - set(after))
    assert not missing, f"the reopened scene lacks {missing}"
    changed = {k: (before[k], after[k]) for k in before if before[k] != after[k]}
    assert not changed, f"nodes came back different (before, after): {changed}"
    segmentation = harness.nodes(reopened, "vtkMRMLSegmentationNode")[0]
    reference = segmentation.GetNodeReference(segmentation.GetReferenceImageGeometryReferenceRole())
    assert reference is not None and reference.GetName() == "T1", "the reopened segmentation lost its T1 reference"
    sh = harness.subject_hierarchy(reopened)
    assert sh.GetItemByName(f"BrainMesh {brainmesh['out'].name}"), "the run's folder did not come back"


# ------------------------------------------------------------------ VesselModuleLogic

def test_the_vessel_run_made_vessels_hexmesh_and_flow(vessels):
    """With an MRA and an MRV chosen, Apply runs the vessels, the hex mesh and the flow."""
    stages = [stage for stage, _seconds in vessels["logic"].stageLog]
    assert stages == ["vessels", "hexmesh", "flow"], f"the Logic ran {stages}"


def test_the_vessels_are_one_segmentation_and_two_models_in_their_colors(vessels):
    """Arteries and veins reach the user as one segmentation on the reference (T1) grid, named and colored as
    the label table says, and as two surface models in the same colors."""
    from BrainMeshLib.core import labels as label_table
    segmentations = _added(vessels, "vtkMRMLSegmentationNode")
    assert len(segmentations) == 1, f"expected one vessel segmentation, got {sorted(segmentations)}"
    node = next(iter(segmentations.values()))
    assert vessels["parameters"].vesselSegmentation is node, "the parameter node does not hold the vessel segmentation"
    reference = node.GetNodeReference(node.GetReferenceImageGeometryReferenceRole())
    assert reference is vessels["volumes"]["T1"], "the vessel segmentation is not referenced to the reference volume"
    assert sorted(harness.segment_names(node)) == ["arteries", "veins"], f"segments: {harness.segment_names(node)}"
    models = _added(vessels, "vtkMRMLModelNode")
    for name in ("arteries", "veins"):
        assert name in models and models[name].GetPolyData().GetNumberOfPoints() > 0, f"no '{name}' model"
        assert _color_of(models[name]) == pytest.approx(label_table.BY_NAME[name].color_float, abs=1e-3), \
            f"the '{name}' model is not in its label color"


def test_the_centerlines_are_curves_with_radius_on_the_true_vessels_in_their_folder(vessels):
    """Centerlines reach the user as one markups curve per branch, with the radius as a measurement for every
    control point, grouped in the run's 'centerlines' folder by system (arteries, veins), and lying on the phantom's true centerlines
    (>= 90 % of the control points within 1.5 voxels, 6 mm), read from the scene's RAS back to LPS."""
    from scipy.spatial import cKDTree
    from vtk.util.numpy_support import vtk_to_numpy
    from BrainMeshLib.io.tables import read_table_tsv
    from BrainMeshLib.io.vtkio import read_mesh
    curves = [n for n in vessels["added"] if n.IsA("vtkMRMLMarkupsCurveNode")]
    branches = read_table_tsv(vessels["out"] / "branches.tsv").rows()
    assert len(curves) == len(branches) > 0, f"{len(curves)} curves for {len(branches)} branches"
    folder = f"Vessels {vessels['out'].name}"
    points = []
    for curve in curves:
        system = {"artery": "arteries", "vein": "veins"}[markups.parse_curve_name(curve.GetName())[0]]
        path = harness.folder_path(vessels["scene"], curve)
        assert path == [folder, "centerlines", system], \
            f"curve '{curve.GetName()}' is in {'/'.join(path)}, not {folder}/centerlines/{system}"
        radius = curve.GetMeasurement("Radius")
        assert radius is not None, f"curve '{curve.GetName()}' carries no radius"
        values = vtk_to_numpy(radius.GetControlPointValues())
        assert len(values) == curve.GetNumberOfControlPoints() and np.all(values > 0), \
            f"curve '{curve.GetName()}' has {len(values)} radii for {curve.GetNumberOfControlPoints()} points"
        for i in range(curve.GetNumberOfControlPoints()):
            r, a, s = curve.GetNthControlPointPositionWorld(i)
            points.append((-r, -a, s))
    truth = vtk_to_numpy(read_mesh(vessels["phantom"] / "truth" / "centerlines.vtp").GetPoints().GetData())
    distance, _nearest = cKDTree(truth).query(np.asarray(points))
    on_truth = float(np.mean(distance <= 1.5 * harness.PHANTOM_SPACING_MM))
    assert on_truth >= ON_TRUTH, f"only {100 * on_truth:.0f} % of the centerline points lie on the true vessels"


def test_the_vessel_curves_and_models_are_shown(vessels):
    """Curves and vessel models hidden by default look like a run that found no vessels: each must be
    visible, and the vessel segmentation must have its 3D surface."""
    shown = [n for n in vessels["added"] if n.IsA("vtkMRMLMarkupsCurveNode") or n.IsA("vtkMRMLModelNode")]
    assert shown, "no curve or model reached the scene"
    hidden = [n.GetName() for n in shown if n.GetDisplayNode() is None or not n.GetDisplayNode().GetVisibility()]
    assert not hidden, f"hidden in the views: {hidden}"
    segmentation = vessels["parameters"].vesselSegmentation
    assert segmentation.GetSegmentation().ContainsRepresentation("Closed surface"), \
        "the vessel segmentation has no 3D surface"


def test_the_hex_mesh_and_the_flow_reach_the_scene(vessels):
    """The hexahedral vessel mesh is a model of hexahedra; branches, flow and hex quality are tables with the
    rows of their files."""
    from BrainMeshLib.io.tables import read_table_tsv
    models = _added(vessels, "vtkMRMLModelNode")
    assert "hexmesh" in models, f"no hex mesh model (models: {sorted(models)})"
    grid = models["hexmesh"].GetMesh()
    assert grid.GetNumberOfCells() > 0 and all(grid.GetCellType(i) == vtk.VTK_HEXAHEDRON
                                               for i in range(0, grid.GetNumberOfCells(), 53)), \
        "the hex mesh model holds no hexahedra"
    tables = _added(vessels, "vtkMRMLTableNode")
    for name, first in (("branches", "branch_id"), ("flow", "branch_id"), ("hex_quality", "mesh")):
        assert name in tables, f"no '{name}' table (tables: {sorted(tables)})"
        rows = read_table_tsv(vessels["out"] / f"{name}.tsv").rows()
        assert tables[name].GetNumberOfRows() == len(rows) > 0, \
            f"the '{name}' table has {tables[name].GetNumberOfRows()} rows, the file {len(rows)}"
        assert tables[name].GetColumnName(0) == first, f"the '{name}' table starts with {tables[name].GetColumnName(0)}"
    flow = tables["flow"]
    column = next(i for i in range(flow.GetNumberOfColumns()) if flow.GetColumnName(i) == "flow_ml_min")
    values = [float(flow.GetCellText(r, column)) for r in range(flow.GetNumberOfRows())]
    assert any(v != 0 for v in values), "the flow table holds no flow"
    network = models.get("centerlines_flow")
    assert network is not None, f"no flow network model (models: {sorted(models)})"
    display = network.GetDisplayNode()
    assert display.GetScalarVisibility() and display.GetActiveScalarName() == "Flow_mL_min", \
        "the flow network model is not colored by its flow"
    sequences = [n for n in vessels["added"] if n.IsA("vtkMRMLSequenceNode")]
    assert len(sequences) == 1 and sequences[0].GetNumberOfDataNodes() == 101, \
        "the dye run is not one sequence of 101 time steps (0-10 s) to play with the time slider"
    assert sequences[0].GetIndexName() == "time" and sequences[0].GetIndexUnit() == "s", \
        f"the dye sequence is indexed by {sequences[0].GetIndexName()} ({sequences[0].GetIndexUnit()})"
    browsers = [n for n in vessels["added"] if n.IsA("vtkMRMLSequenceBrowserNode")]
    assert browsers and browsers[0].GetMasterSequenceNode() is sequences[0], "no time slider for the dye sequence"


def test_every_vessel_result_is_in_the_runs_one_folder(vessels):
    """Everything the vessel run adds sits under one subject-hierarchy folder named after the run."""
    folder = f"Vessels {vessels['out'].name}"
    data = _results(vessels)
    outside = [n.GetName() for n in data if harness.top_folder(vessels["scene"], n) != folder]
    assert data and not outside, f"not under the folder '{folder}': {outside}"


def test_the_vessel_scene_saves_to_mrb_and_reopens_with_every_result(vessels, tmp_path):
    """Saved as .mrb and reopened, the vessel results come back: curves with their radius, models, tables."""
    before = _scene_summary(vessels["scene"])
    after = _scene_summary(_save_and_reload(vessels, tmp_path))
    missing = sorted(set(before) - set(after))
    assert not missing, f"the reopened scene lacks {missing}"
    changed = {k: (before[k], after[k]) for k in before if before[k] != after[k]}
    assert not changed, f"nodes came back different (before, after): {changed}"


def test_a_seed_here_point_list_reaches_the_vessel_stage_in_lps(vessels, tmp_path):
    """"Seed here": a point the reviewer places (RAS, in Slicer's world, under a transform) must reach the
    vessel stage as the same physical point in LPS, as a vein seed when its label says so, on both paths
    the Apply button may take (in process and the command line of the background run)."""
    from BrainMeshLib.vessels.seeds import read_seed_points
    scene = vessels["scene"]
    seeds = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "vessel seeds")
    seeds.AddControlPoint(vtk.vtkVector3d(12.0, -30.0, 25.0), "artery seed")
    seeds.AddControlPoint(vtk.vtkVector3d(-3.0, -80.0, 40.0), "vein: sinus")
    shift = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "seed shift")
    matrix = vtk.vtkMatrix4x4()
    matrix.SetElement(0, 3, 5.0)   # 5 mm to the right in RAS
    shift.SetMatrixTransformToParent(matrix)
    seeds.SetAndObserveTransformNodeID(shift.GetID())
    module = harness.vessel_module()
    with harness.installed(scene):
        logic = module.VesselModuleLogic()
        p = harness.parameters("VesselModule", mraVolume=vessels["volumes"]["MRA"], seedMarkups=seeds,
                               outputDirectory=tmp_path)
        inputs = logic._exportVolumes(p, tmp_path)
        command = logic.commands(p, ["vessels"], inputs, tmp_path)[0]
    assert "seeds" in inputs and command[command.index("--seeds") + 1] == str(inputs["seeds"]), \
        f"the seeds do not reach the vessel command: {command}"
    points = read_seed_points(inputs["seeds"], with_system=True)
    assert points[0][:3] == pytest.approx((-17.0, 30.0, 25.0)) and points[0][3] == "artery", points[0]
    assert points[1][:3] == pytest.approx((-2.0, 80.0, 40.0)) and points[1][3] == "vein", points[1]
