"""The review loop of the Slicer modules, headless on real MRML (slicer-core), on the 4 mm phantom.

A reviewer corrects a segment in Slicer's Segment Editor and presses Update: only the stages
downstream of that segmentation may run again (keyed by the content hash stage cache), their
outputs must follow the edit, and everything upstream (the computed compartments, the
registration) must stay byte for byte as it was. Each test starts from a copy of the results
folder of the Logic runs of test_slicer_logic.py (slicer_harness.shared_run), loaded into a
fresh scene the way the Apply button loads a finished run, then edits the segmentation node
as the Segment Editor does (its binary labelmap replaced) and calls the Logic's update.
"""

import time

import numpy as np
import pytest
import SimpleITK as sitk

slicer = pytest.importorskip("slicer")

import slicer_harness as harness  # noqa: E402 (after the skip: the harness needs slicer-core)

#: the results the compartments Update must not touch (registration and the exported inputs)
UPSTREAM = ["registration/T2.tfm", "registration/T2_on_T1.nii.gz", "inputs/T1.nrrd", "inputs/T2.nrrd"]
#: the compartments: the edit replaces them (the vessel Update must not touch them)
COMPARTMENTS = ["labels.nii.gz", "compartments.seg.nrrd"]
#: the results downstream of the compartments
DOWNSTREAM = ["surfaces/skull.vtp", "head_mesh.vtu", "mesh_quality.tsv", "surface_biometrics.tsv", "biometrics.tsv"]
#: what the vessel Update recomputes
VESSEL_DOWNSTREAM = ["centerlines.vtp", "branches.tsv", "hexmesh.vtu", "flow.tsv", "surfaces/arteries.vtp"]


def _load_as_apply_does(logic, p, folder):
    """The Apply button's last step: every file of the finished run handed to the Logic's scene step."""
    return logic.addResultsToScene(p, {"files": harness.result_files(folder)}, folder)


def _biometric(folder, structure, quantity="volume"):
    from BrainMeshLib.io.tables import read_table_tsv
    rows = [r for r in read_table_tsv(folder / "biometrics.tsv").rows()
            if r["structure"] == structure and r["quantity"] == quantity]
    assert len(rows) == 1, f"biometrics.tsv has {len(rows)} rows for the {structure} {quantity}"
    return float(rows[0]["value"])


def _table_value(table, structure, quantity="volume"):
    columns = [table.GetColumnName(i) for i in range(table.GetNumberOfColumns())]
    for r in range(table.GetNumberOfRows()):
        if table.GetCellText(r, 0) == structure and table.GetCellText(r, columns.index("quantity")) == quantity:
            return float(table.GetCellText(r, columns.index("value")))
    return None


# ------------------------------------------------------------------ compartments

def _outer_layer_where_thick(skull, labels):
    """The skull erosion a reviewer would paint: over the top half of the head, the outermost skull voxels (next
    to scalp or background) wherever another skull voxel lies beneath them. At 4 mm the skull is one or two
    voxels thick, so a plain erosion would erase nearly all of it and leave no skull to mesh."""
    from scipy import ndimage
    outside = np.isin(sitk.GetArrayViewFromImage(labels), (0, 1))
    outer = skull & ndimage.binary_dilation(outside)
    beneath = ndimage.binary_dilation(skull & ~outer)
    k = np.nonzero(skull.any(axis=(1, 2)))[0]
    top = np.zeros_like(skull)
    top[k.min() + (k.max() - k.min()) // 2:] = True   # k runs inferior to superior on the phantom's grid
    assert labels.GetDirection()[8] > 0, "the labels' third axis does not run towards superior"
    return outer & beneath & top


@pytest.fixture(scope="module")
def skull_review(tmp_path_factory):
    """The compartments run loaded into a fresh scene, the skull segment thinned by one voxel over the top of
    the head in the segmentation node (as the Segment Editor's erase would), then Update; then Update once more
    without a new edit."""
    run = harness.brainmesh_run(tmp_path_factory)
    folder = harness.copy_results(run["out"], to=tmp_path_factory.mktemp("skull_review") / "results")
    scene = harness.new_scene()
    volumes = harness.volume_nodes(scene, run["phantom"], ("T1", "T2"))
    module = harness.brainmesh_module()
    labels = sitk.ReadImage(str(folder / "labels.nii.gz"), sitk.sitkUInt8)
    with harness.installed(scene):
        logic = module.BrainMeshModuleLogic()
        p = harness.parameters("BrainMeshModule", t1Volume=volumes["T1"], t2Volume=volumes["T2"],
                               outputDirectory=folder)
        _load_as_apply_does(logic, p, folder)
        models = {n.GetName(): n for n in harness.nodes(scene, "vtkMRMLModelNode")}
        tables = {n.GetName(): n for n in harness.nodes(scene, "vtkMRMLTableNode")}
        before = harness.digests(folder, UPSTREAM + DOWNSTREAM)
        skull_points_before = harness.model_points_lps(models["skull"])
        skull_ml_before = _biometric(folder, "skull")

        skull = harness.segment_array(p.outputSegmentation, "skull", labels)
        eroded = skull & ~_outer_layer_where_thick(skull, labels)
        harness.set_segment_array(p.outputSegmentation, "skull", eroded, labels)
        started = time.perf_counter()
        logic.update(p)
        seconds = time.perf_counter() - started
        first = {"stageLog": list(logic.stageLog), "cacheLog": list(logic.cacheLog)}
        after = harness.digests(folder, UPSTREAM + DOWNSTREAM)
        logic.update(p)
        second = {"stageLog": list(logic.stageLog), "cacheLog": list(logic.cacheLog)}
        again = harness.digests(folder, UPSTREAM + DOWNSTREAM)
    return {"folder": folder, "scene": scene, "p": p, "models": models, "tables": tables, "before": before,
            "after": after, "again": again, "first": first, "second": second, "seconds": seconds,
            "skull_points_before": skull_points_before, "skull_ml_before": skull_ml_before,
            "removed_voxels": int(skull.sum() - eroded.sum()), "skull_voxels_after": int(eroded.sum()),
            "voxel_ml": float(np.prod(labels.GetSpacing())) / 1000}


def test_after_thinning_the_skull_update_runs_only_the_stages_downstream_of_the_compartments(skull_review):
    """The reviewer's edit replaces the compartments: Update must redo the surfaces (with the tetrahedral mesh)
    and the biometrics, and neither re-segment the compartments nor re-register (minutes the user would wait
    for, and the edit would be lost)."""
    ran = [stage for stage, _seconds in skull_review["first"]["stageLog"]]
    assert ran == ["compartments", "surfaces", "biometrics"], f"Update ran {ran}"
    log = dict(skull_review["first"]["cacheLog"])
    assert log["compartments"] == "edited", f"the edit did not replace the compartments: {log}"
    assert not {"register_T2", "registration", "vessels"} & set(log), f"Update went back to upstream stages: {log}"


def test_the_skull_surface_and_its_biometrics_follow_the_edit(skull_review):
    """What the reviewer erased must show: a new skull surface file and model (the one already in the 3D view,
    no second copy), and the skull volume in biometrics.tsv and its table node smaller by exactly the erased
    voxels."""
    from BrainMeshLib.io.vtkio import read_mesh
    folder, before, after = skull_review["folder"], skull_review["before"], skull_review["after"]
    for rel in DOWNSTREAM:
        assert after[rel] != before[rel], f"{rel} did not change after the skull was thinned"
    skull_model = skull_review["models"]["skull"]
    written = read_mesh(folder / "surfaces" / "skull.vtp")
    assert skull_model.GetPolyData().GetNumberOfPoints() == written.GetNumberOfPoints(), \
        "the skull model in the scene does not show the new skull surface"
    assert not np.array_equal(harness.model_points_lps(skull_model), skull_review["skull_points_before"]), \
        "the skull model's points did not move"
    skulls = [n for n in harness.nodes(skull_review["scene"], "vtkMRMLModelNode") if n.GetName() == "skull"]
    assert len(skulls) == 1, f"{len(skulls)} skull models after Update"
    expected = skull_review["skull_ml_before"] - skull_review["removed_voxels"] * skull_review["voxel_ml"]
    measured = _biometric(folder, "skull")
    assert skull_review["removed_voxels"] > 100, \
        f"the edit removed only {skull_review['removed_voxels']} skull voxels: the test hardly edits anything"
    assert measured == pytest.approx(expected, abs=0.01), \
        (f"the skull volume after erasing {skull_review['removed_voxels']} voxels is {measured} mL, "
         f"expected {expected:.3f} mL")
    shown = _table_value(skull_review["tables"]["biometrics"], "skull")
    assert shown == pytest.approx(measured, abs=1e-3), f"the biometrics table shows {shown} mL for the skull"


def test_the_registration_stays_byte_identical_and_the_compartments_become_the_edit(skull_review):
    """Update must keep the registration and the exported inputs exactly, and the folder's compartments must
    now be the reviewer's: labels.nii.gz holds the edited segmentation (so a later run keeps it)."""
    before, after = skull_review["before"], skull_review["after"]
    changed = [rel for rel in UPSTREAM if after[rel] != before[rel]]
    assert not changed, f"Update rewrote upstream results: {changed}"
    labels = sitk.GetArrayFromImage(sitk.ReadImage(str(skull_review["folder"] / "labels.nii.gz")))
    assert int((labels == 2).sum()) == skull_review["skull_voxels_after"], \
        "labels.nii.gz does not hold the edited skull"


def test_an_update_without_a_new_edit_reuses_every_stage(skull_review):
    """Pressing Update again without editing must cost nothing: every stage reused from the cache, every file
    left as it was."""
    assert skull_review["second"]["stageLog"] == [], f"the second Update ran {skull_review['second']['stageLog']}"
    assert {what for _stage, what in skull_review["second"]["cacheLog"]} <= {"reused", "unchanged"}, \
        f"the second Update's stages: {skull_review['second']['cacheLog']}"
    assert skull_review["again"] == skull_review["after"], "the second Update changed files"


def test_the_update_button_runs_in_the_background_process_with_the_same_result(skull_review, tmp_path_factory):
    """The Update button runs `brainmesh update` in the background process (Slicer must not freeze or fork):
    from the same edit it must give what the in-process Update gave: the same skull volume, the skull model
    showing the new surface file, the registration untouched."""
    from BrainMeshLib.io.vtkio import read_mesh
    run = harness.brainmesh_run(tmp_path_factory)
    folder = harness.copy_results(run["out"], to=tmp_path_factory.mktemp("background_review") / "results")
    scene = harness.new_scene()
    volumes = harness.volume_nodes(scene, run["phantom"], ("T1", "T2"))
    labels = sitk.ReadImage(str(folder / "labels.nii.gz"), sitk.sitkUInt8)
    with harness.installed(scene):
        logic = harness.brainmesh_module().BrainMeshModuleLogic()
        p = harness.parameters("BrainMeshModule", t1Volume=volumes["T1"], t2Volume=volumes["T2"],
                               outputDirectory=folder)
        _load_as_apply_does(logic, p, folder)
        before = harness.digests(folder, UPSTREAM)
        skull = harness.segment_array(p.outputSegmentation, "skull", labels)
        harness.set_segment_array(p.outputSegmentation, "skull", skull & ~_outer_layer_where_thick(skull, labels),
                                  labels)
        logic.updateInBackground(p)
    assert harness.digests(folder, UPSTREAM) == before, "the background Update rewrote the registration or inputs"
    assert _biometric(folder, "skull") == pytest.approx(_biometric(skull_review["folder"], "skull"), abs=0.01), \
        "the background Update measures another skull volume than the in-process one"
    skull_model = next(n for n in harness.nodes(scene, "vtkMRMLModelNode") if n.GetName() == "skull")
    assert skull_model.GetPolyData().GetNumberOfPoints() == \
        read_mesh(folder / "surfaces" / "skull.vtp").GetNumberOfPoints(), "the skull model shows the old surface"


def test_the_update_keeps_the_scene_in_the_runs_one_folder(skull_review):
    """Update refreshes what the user already sees: no second run folder, no duplicate node."""
    sh = harness.subject_hierarchy(skull_review["scene"])
    folder = f"BrainMesh {skull_review['folder'].name}"
    import vtk
    ids = vtk.vtkIdList()
    sh.GetItemChildren(sh.GetSceneItemID(), ids, False)
    top = [sh.GetItemName(ids.GetId(i)) for i in range(ids.GetNumberOfIds())]
    assert top.count(folder) == 1, f"the scene's top-level items are {top}"
    names = [n.GetName() for n in harness.nodes(skull_review["scene"], "vtkMRMLModelNode")]
    assert len(names) == len(set(names)), f"duplicate models after Update: {sorted(names)}"


# ------------------------------------------------------------------ vessels

def _erase_branch(segmentation, labels, folder):
    """Erase the distal half of the longest terminal artery branch from the arteries segment (all artery voxels
    within its radius plus one voxel of those centerline points). Returns (branch id, length_mm, voxels erased)."""
    from scipy.spatial import cKDTree
    from vtk.util.numpy_support import vtk_to_numpy
    from BrainMeshLib.io.tables import read_table_tsv
    from BrainMeshLib.io.vtkio import read_mesh
    rows = [r for r in read_table_tsv(folder / "branches.tsv").rows()
            if r["system"] == "artery" and r["kind"] == "bifurcation-terminal"]
    assert rows, "the phantom's arteries have no terminal branch to erase"
    branch = max(rows, key=lambda r: float(r["length_mm"]))
    centerlines = read_mesh(folder / "centerlines.vtp")
    ids = vtk_to_numpy(centerlines.GetCellData().GetArray("BranchId"))
    radius = vtk_to_numpy(centerlines.GetPointData().GetArray("Radius"))
    cell = int(np.flatnonzero(ids == int(branch["branch_id"]))[0])
    point_ids = centerlines.GetCell(cell).GetPointIds()
    pts = [point_ids.GetId(i) for i in range(point_ids.GetNumberOfIds())]
    # the terminal end is the one not shared with another branch
    start = np.array(centerlines.GetPoint(pts[0]))
    others = np.array([centerlines.GetPoint(i) for i in range(centerlines.GetNumberOfPoints()) if i not in set(pts)])
    if len(others) and cKDTree(others).query(start)[0] > cKDTree(others).query(centerlines.GetPoint(pts[-1]))[0]:
        pts = pts[::-1]
    distal = pts[len(pts) // 2:]
    arteries = harness.segment_array(segmentation, "arteries", labels)
    k, j, i = np.nonzero(arteries)
    physical = np.array([labels.TransformIndexToPhysicalPoint((int(a), int(b), int(c))) for a, b, c in zip(i, j, k)])
    reach = float(radius[distal].max()) + max(labels.GetSpacing())
    near = cKDTree(np.array([centerlines.GetPoint(p) for p in distal])).query(physical)[0] <= reach
    edited = arteries.copy()
    edited[k[near], j[near], i[near]] = False
    harness.set_segment_array(segmentation, "arteries", edited, labels)
    return int(branch["branch_id"]), float(branch["length_mm"]), int(near.sum())


@pytest.fixture(scope="module")
def branch_review(tmp_path_factory):
    """The compartments and vessel runs in one results folder, the vessels loaded into a fresh scene as Apply
    loads them, one artery branch erased in the vessel segmentation node, then Update."""
    from BrainMeshLib.workflow import vessel_stage as vessel_pipeline
    if not hasattr(vessel_pipeline, "run_vessels_from_labels"):
        pytest.skip("BrainMeshLib.workflow.vessel_stage.run_vessels_from_labels is not in this core")
    compartments = harness.brainmesh_run(tmp_path_factory)
    vessels = harness.vessel_run(tmp_path_factory)
    folder = harness.copy_results(compartments["out"], vessels["out"],
                                  to=tmp_path_factory.mktemp("branch_review") / "results")
    scene = harness.new_scene()
    volumes = harness.volume_nodes(scene, vessels["phantom"], ("T1", "MRA", "MRV"))
    module = harness.vessel_module()
    labels = sitk.ReadImage(str(folder / "vessel_labels.nii.gz"), sitk.sitkUInt8)
    watched = UPSTREAM + COMPARTMENTS + ["surfaces/skull.vtp", "head_mesh.vtu", "biometrics.tsv"] + VESSEL_DOWNSTREAM
    with harness.installed(scene):
        logic = module.VesselModuleLogic()
        p = harness.parameters("VesselModule", mraVolume=volumes["MRA"], mrvVolume=volumes["MRV"],
                               referenceVolume=volumes["T1"], outputDirectory=folder)
        vessel_files = harness.result_files(vessels["out"])
        logic.addResultsToScene(p, {"files": [folder / f.relative_to(vessels["out"]) for f in vessel_files]}, folder)
        from BrainMeshLib.io.tables import read_table_tsv
        branches_before = read_table_tsv(folder / "branches.tsv").rows()
        before = harness.digests(folder, watched)
        branch, length_mm, erased = _erase_branch(p.vesselSegmentation, labels, folder)
        started = time.perf_counter()
        logic.update(p)
        seconds = time.perf_counter() - started
        after = harness.digests(folder, watched)
        branches_after = read_table_tsv(folder / "branches.tsv").rows()
    return {"folder": folder, "scene": scene, "logic": logic, "before": before, "after": after, "branch": branch,
            "length_mm": length_mm, "erased": erased, "seconds": seconds,
            "branches_before": branches_before, "branches_after": branches_after}


def test_after_erasing_a_branch_update_recomputes_the_vessel_stages_only(branch_review):
    """Erasing a branch in the vessel segmentation must redo the centerlines and graph, the hex mesh and the
    flow, and nothing of the compartments or the registration."""
    ran = [stage for stage, _seconds in branch_review["logic"].stageLog]
    assert ran == ["vessels", "hexmesh", "flow", "biometrics"], f"Update ran {ran}"
    assert dict(branch_review["logic"].cacheLog).get("surfaces") == "reused", branch_review["logic"].cacheLog
    assert branch_review["erased"] > 0, "the edit erased no voxel"
    changed = [rel for rel in VESSEL_DOWNSTREAM if branch_review["after"][rel] == branch_review["before"][rel]]
    assert not changed, f"these vessel results did not change after the branch was erased: {changed}"


def test_the_erased_branch_length_is_gone_from_the_arteries(branch_review):
    """The centerlines follow the edit: the arteries lose (about) the erased half of the branch, so the total
    artery length in branches.tsv drops by at least a quarter of that branch's length."""
    def total(rows):
        return sum(float(r["length_mm"]) for r in rows if r["system"] == "artery")
    lost = total(branch_review["branches_before"]) - total(branch_review["branches_after"])
    assert lost >= 0.25 * branch_review["length_mm"], \
        (f"the arteries got {lost:.1f} mm shorter after erasing half of branch {branch_review['branch']} "
         f"({branch_review['length_mm']:.1f} mm long)")


def test_the_vessel_update_leaves_the_compartments_and_registration_untouched(branch_review):
    """The vessel review must not touch the compartments, their surfaces, or the registration (the biometrics
    follow: their artery volume changes)."""
    untouched = UPSTREAM + COMPARTMENTS + ["surfaces/skull.vtp", "head_mesh.vtu"]
    changed = [rel for rel in untouched if branch_review["after"][rel] != branch_review["before"][rel]]
    assert not changed, f"the vessel Update rewrote {changed}"


def test_the_scene_shows_the_new_centerlines_once(branch_review):
    """After Update the user sees the new curves, one per branch of the new branches.tsv, in the run's
    centerlines folder; the curves of before are gone."""
    curves = harness.nodes(branch_review["scene"], "vtkMRMLMarkupsCurveNode")
    assert len(curves) == len(branch_review["branches_after"]), \
        f"{len(curves)} curves in the scene for {len(branch_review['branches_after'])} branches"
    folder = f"Vessels {branch_review['folder'].name}"
    sh = harness.subject_hierarchy(branch_review["scene"])
    import vtk
    ids = vtk.vtkIdList()
    sh.GetItemChildren(sh.GetSceneItemID(), ids, False)
    top = [sh.GetItemName(ids.GetId(i)) for i in range(ids.GetNumberOfIds())]
    assert top.count(folder) == 1, f"the scene's top-level items are {top}"
    outside = [c.GetName() for c in curves if harness.folder_path(branch_review["scene"], c)[:2] != [folder, "centerlines"]]
    assert not outside, f"curves outside '{folder}/centerlines': {outside}"
    inner = vtk.vtkIdList()
    sh.GetItemChildren(sh.GetItemByName("centerlines"), inner, False)
    systems = sorted(sh.GetItemName(inner.GetId(i)) for i in range(inner.GetNumberOfIds()))
    assert systems == ["arteries", "veins"], f"the centerlines folder holds {systems}"
