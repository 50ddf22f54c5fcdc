"""`brainmesh run` / `demo`: every stage's files in one folder, and a re-run recomputes only what changed.

A reviewer who corrects an input (or a segment) re-runs the same command on the same folder;
only the stages downstream of the change may run again, and everything else must stay
byte-identical. Run on a coarse (4 mm) phantom so the whole pipeline fits in the suite.
"""

import hashlib
import shutil

import numpy as np
import pytest
import SimpleITK as sitk

from BrainMeshLib import cli
from BrainMeshLib.core.run_paths import RunPaths
from BrainMeshLib.workflow.cache import RECORD
from BrainMeshLib.phantom.writer import write_phantom
from BrainMeshLib.workflow.pipeline import run_all
from BrainMeshLib.core.progress import silent
from BrainMeshLib.io.tables import read_table_tsv

#: the files docs/DESIGN.md promises for `brainmesh run` with T1, T2, MRA and MRV
PROMISED = ["registration/T2.tfm", "registration/MRA.tfm", "registration/MRV.tfm",
            "labels.nii.gz", "compartments.seg.nrrd", "biometrics.tsv",
            "surfaces/scalp.vtp", "surfaces/skull.vtp", "surfaces/grey_matter.vtp", "surfaces/white_matter.vtp",
            "mesh_quality.tsv", "head_mesh.vtu", "vessel_labels.nii.gz", "vessels.seg.nrrd", "surfaces/arteries.vtp",
            "centerlines.vtp", "centerlines.mrk.json", "branches.tsv", "hexmesh.vtu", "hex_quality.tsv",
            "flow.tsv", "dye.tsv", "scene.mrml", "scene.mrb", "report.html"]


def _digests(folder):
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and RECORD.parent.name not in p.parts}


@pytest.fixture(scope="module")
def coarse_run(tmp_path_factory):
    ph = tmp_path_factory.mktemp("phantom4")
    write_phantom(ph, seed=0, spacing_mm=4.0, progress=silent())
    out = tmp_path_factory.mktemp("run4")
    inputs = {m: ph / f"{m}.nii.gz" for m in ("T1", "T2", "MRA", "MRV")}
    first = run_all(out, t1=inputs["T1"], t2=inputs["T2"], mra=inputs["MRA"], mrv=inputs["MRV"], progress=silent())
    return {"phantom": ph, "out": out, "inputs": inputs, "first": first, "digests": _digests(out)}


def test_a_run_writes_every_promised_file(coarse_run):
    """Users and checks rely on the docs/DESIGN.md file names."""
    missing = [f for f in PROMISED if not (coarse_run["out"] / f).is_file()]
    assert not missing, f"brainmesh run did not write: {missing}"
    assert [s for s, what in coarse_run["first"]["log"] if what != "ran"] == [], "a first run must run every stage"


def test_every_file_a_run_writes_is_named_by_run_paths(coarse_run):
    """RunPaths (and so docs/DESIGN.md's results folder) names every file a real run writes."""
    layout = RunPaths(coarse_run["out"])
    unnamed = [str(p.relative_to(coarse_run["out"])) for p in sorted(coarse_run["out"].rglob("*"))
               if not layout.owns(p)]
    assert not unnamed, f"files of a run RunPaths does not name: {unnamed}"


def test_the_biometrics_hold_volumes_surfaces_and_vessels_with_references(coarse_run):
    """One table for the report: compartment volumes, surface areas and vessel volumes."""
    rows = read_table_tsv(coarse_run["out"] / "biometrics.tsv").rows()
    have = {(r["structure"], r["quantity"]) for r in rows}
    for needed in [("grey_matter", "volume"), ("white_matter", "volume"), ("csf", "volume"),
                   ("arteries", "volume"), ("veins", "volume"), ("scalp", "surface_area"),
                   ("grey_matter", "surface_area")]:
        assert needed in have, f"biometrics.tsv has no {needed}"
    gm = next(r for r in rows if (r["structure"], r["quantity"]) == ("grey_matter", "volume"))
    assert gm["status"] in ("in-range", "out-of-range") and gm["reference_low"] == 710, \
        "grey matter volume lost its reference range"


def test_a_second_run_on_the_same_folder_recomputes_nothing_and_changes_no_byte(coarse_run):
    """Re-running a finished folder must be instant and leave every result as it was."""
    i = coarse_run["inputs"]
    again = run_all(coarse_run["out"], t1=i["T1"], t2=i["T2"], mra=i["MRA"], mrv=i["MRV"], progress=silent())
    ran = [s for s, what in again["log"] if what == "ran"]
    assert ran == [], f"stages re-ran although no input changed: {ran}"
    assert _digests(coarse_run["out"]) == coarse_run["digests"], "a re-run changed output files"


def test_a_changed_t2_reruns_only_what_depends_on_it(coarse_run, tmp_path):
    """A new T2 changes registration of the T2 and the compartments; the vessel tree,
    its hex mesh and flow depend only on the MRA/MRV and must be reused as they are."""
    out = tmp_path / "run"
    shutil.copytree(coarse_run["out"], out)
    i = dict(coarse_run["inputs"])
    t2 = sitk.ReadImage(str(i["T2"]))
    arr = sitk.GetArrayFromImage(t2).astype(np.float32)
    arr[arr.shape[0] // 2] *= 1.02  # a slightly different acquisition
    changed = sitk.GetImageFromArray(arr)
    changed.CopyInformation(t2)
    i["T2"] = tmp_path / "T2_new.nii.gz"
    sitk.WriteImage(changed, str(i["T2"]))
    log = dict(run_all(out, t1=i["T1"], t2=i["T2"], mra=i["MRA"], mrv=i["MRV"], progress=silent())["log"])
    assert log["register_T2"] == "ran" and log["compartments"] == "ran", log
    for stage in ("register_MRA", "register_MRV", "vessels", "hexmesh", "flow"):
        assert log[stage] == "reused", f"{stage} re-ran although it does not depend on the T2: {log}"
    before, after = coarse_run["digests"], _digests(out)
    for name in ("centerlines.vtp", "hexmesh.vtu", "flow.tsv", "vessel_labels.nii.gz"):
        assert after[name] == before[name], f"{name} changed although its inputs did not"


def test_the_demo_command_writes_the_phantom_and_the_scene(tmp_path, capsys):
    """The README's first command: phantom + run, exit 0, a scene to open in Slicer."""
    code = cli.main(["demo", "--out", str(tmp_path / "demo"), "--spacing", "4", "--quiet"])
    err = capsys.readouterr().err
    assert code == 0, f"brainmesh demo failed: {err}"
    for f in ("phantom/T1.nii.gz", "phantom/truth/labels.nii.gz", "labels.nii.gz", "scene.mrml", "report.html"):
        assert (tmp_path / "demo" / f).is_file(), f"the demo did not write {f}"


def test_the_run_scene_opens_in_slicer_with_the_results(coarse_run):
    """The scene of a run is what a neurosurgeon opens: volumes, segmentations, models, curves, tables."""
    from BrainMeshLib.slicer.nodes import load_scene, nodes_by_class
    scene = load_scene(coarse_run["out"] / "scene.mrml")
    count = {c: len(nodes_by_class(scene, c)) for c in
             ("vtkMRMLScalarVolumeNode", "vtkMRMLSegmentationNode", "vtkMRMLModelNode",
              "vtkMRMLMarkupsCurveNode", "vtkMRMLTableNode", "vtkMRMLLinearTransformNode")}
    assert count["vtkMRMLScalarVolumeNode"] == 4, count
    assert count["vtkMRMLSegmentationNode"] == 2, f"compartments and vessels segmentations expected: {count}"
    assert count["vtkMRMLModelNode"] >= 8 and count["vtkMRMLMarkupsCurveNode"] >= 5, count
    assert count["vtkMRMLTableNode"] >= 4 and count["vtkMRMLLinearTransformNode"] == 3, count


# ---------------------------------------------------------------- the review loop: brainmesh update

def _volume_ml(rows, structure):
    return next(float(r["value"]) for r in rows if (r["structure"], r["quantity"]) == (structure, "volume"))


def _thin_the_skull(labels_path, out_path):
    """A reviewer's edit: the skull's outer layer over the top of the head becomes scalp."""
    from BrainMeshLib.core import labels as L
    image = sitk.ReadImage(str(labels_path), sitk.sitkUInt8)
    arr = sitk.GetArrayFromImage(image)
    skull = arr == L.SKULL
    scalp = np.zeros_like(skull)
    scalp[:, :, :] = arr == L.SCALP
    near_scalp = np.zeros_like(skull)
    for axis in range(3):
        for shift in (-1, 1):
            near_scalp |= np.roll(scalp, shift, axis=axis)
    top = np.zeros_like(skull)
    zs = np.nonzero(skull.any(axis=(1, 2)))[0]
    top[zs[len(zs) * 2 // 3]:] = True   # the upper third of the skull's extent (the LPS z axis is the array's first)
    edit = skull & near_scalp & top
    arr[edit] = L.SCALP
    edited = sitk.GetImageFromArray(arr)
    edited.CopyInformation(image)
    sitk.WriteImage(edited, str(out_path))
    return int(edit.sum()) * float(np.prod(image.GetSpacing())) / 1000.0


def test_an_edited_skull_reruns_only_what_depends_on_it_and_keeps_the_edit(coarse_run, tmp_path):
    """The review loop: a reviewer corrects the skull; surfaces, tetrahedra, biometrics,
    report and scene follow the edit, the registrations and the vessel tree stay as they were,
    and a later `brainmesh run` on the folder keeps the edit instead of recomputing it."""
    from BrainMeshLib.workflow.pipeline import run_update
    out = tmp_path / "run"
    shutil.copytree(coarse_run["out"], out)
    edited = tmp_path / "edited_labels.nii.gz"
    moved_ml = _thin_the_skull(out / "labels.nii.gz", edited)
    assert moved_ml > 1.0, "the edit must be large enough to measure"
    before_rows = read_table_tsv(out / "biometrics.tsv").rows()
    log = dict(run_update(out, labels=edited, progress=silent())["log"])
    assert log.get("compartments") == "edited", log
    for stage in ("surfaces", "biometrics", "report", "scene"):
        assert log.get(stage) == "ran", f"{stage} must follow the edited skull: {log}"
    for stage in ("hexmesh", "flow"):
        assert log.get(stage) == "reused", f"{stage} does not depend on the compartments: {log}"
    assert not any(s.startswith("register") or s == "vessels" for s in log), f"upstream stages ran: {log}"
    before, after = coarse_run["digests"], _digests(out)
    for name in ("registration/T2.tfm", "registration/MRA.tfm", "vessel_labels.nii.gz", "centerlines.vtp",
                 "hexmesh.vtu", "flow.tsv", "surfaces/arteries.vtp"):
        assert after[name] == before[name], f"{name} changed although the edit does not reach it"
    for name in ("labels.nii.gz", "surfaces/skull.vtp", "head_mesh.vtu", "biometrics.tsv", "scene.mrml"):
        assert after[name] != before[name], f"{name} did not follow the edited skull"
    after_rows = read_table_tsv(out / "biometrics.tsv").rows()
    d_skull = _volume_ml(before_rows, "skull") - _volume_ml(after_rows, "skull")
    d_scalp = _volume_ml(after_rows, "scalp") - _volume_ml(before_rows, "scalp")
    assert abs(d_skull - moved_ml) < 0.01 * moved_ml + 0.01 and abs(d_scalp - moved_ml) < 0.01 * moved_ml + 0.01, \
        f"biometrics moved {d_skull:.2f} mL of skull and {d_scalp:.2f} mL of scalp; the edit moved {moved_ml:.2f} mL"
    i = coarse_run["inputs"]
    again = run_all(out, t1=i["T1"], t2=i["T2"], mra=i["MRA"], mrv=i["MRV"], progress=silent())
    assert [s for s, what in again["log"] if what == "ran"] == [], f"a run after the review recomputed: {again['log']}"
    assert _digests(out)["labels.nii.gz"] == after["labels.nii.gz"], "a run after the review undid the edit"


def test_the_update_command_takes_a_slicer_segmentation_and_refuses_foreign_labels(coarse_run, tmp_path, capsys):
    """`brainmesh update` reads the .seg.nrrd Slicer saves; a label map with values that are
    not compartments is refused in one line, exit 2, and nothing in the folder changes."""
    from BrainMeshLib.io.segio import write_label_seg_nrrd
    out = tmp_path / "run"
    shutil.copytree(coarse_run["out"], out)
    bad = sitk.ReadImage(str(out / "labels.nii.gz"), sitk.sitkUInt8)
    bad_arr = sitk.GetArrayFromImage(bad)
    bad_arr[bad_arr == 2] = 42
    wrong = sitk.GetImageFromArray(bad_arr)
    wrong.CopyInformation(bad)
    sitk.WriteImage(wrong, str(tmp_path / "wrong.nii.gz"))
    before = _digests(out)
    code = cli.main(["update", "--out", str(out), "--labels", str(tmp_path / "wrong.nii.gz"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "42" in err, f"exit {code}: {err!r}"
    assert _digests(out) == before, "a refused update changed the results folder"
    edited = tmp_path / "edited.nii.gz"
    _thin_the_skull(out / "labels.nii.gz", edited)
    seg = write_label_seg_nrrd(sitk.ReadImage(str(edited), sitk.sitkUInt8), tmp_path / "edited.seg.nrrd")
    code = cli.main(["update", "--out", str(out), "--labels", str(seg), "--quiet"])
    assert code == 0, capsys.readouterr().err
    assert np.array_equal(sitk.GetArrayFromImage(sitk.ReadImage(str(out / "labels.nii.gz"))),
                          sitk.GetArrayFromImage(sitk.ReadImage(str(edited)))), \
        "the labels taken from the .seg.nrrd differ from the edit"


def test_an_erased_artery_reruns_the_vessel_tree_hex_mesh_and_flow_only(coarse_run, tmp_path):
    """The vessel half of the review loop: the reviewer erases arteries on one side; the
    centerlines, graph, hex mesh and flow follow, the compartments and their meshes do not move."""
    from BrainMeshLib.core import labels as L
    from BrainMeshLib.workflow.pipeline import run_update
    out = tmp_path / "run"
    shutil.copytree(coarse_run["out"], out)
    vessels = sitk.ReadImage(str(out / "vessel_labels.nii.gz"), sitk.sitkUInt8)
    arr = sitk.GetArrayFromImage(vessels)
    arteries = np.argwhere(arr == L.ARTERIES)
    x_cut = np.percentile(arteries[:, 2], 85)   # the most lateral arteries of one side (array axis 2 = x)
    erased = (arr == L.ARTERIES) & (np.arange(arr.shape[2])[None, None, :] > x_cut)
    assert erased.sum() > 0, "nothing to erase"
    arr[erased] = 0
    edited = sitk.GetImageFromArray(arr)
    edited.CopyInformation(vessels)
    sitk.WriteImage(edited, str(tmp_path / "edited_vessels.nii.gz"))
    log = dict(run_update(out, vessel_labels=tmp_path / "edited_vessels.nii.gz", progress=silent())["log"])
    assert log.get("vessels") == "edited", log
    for stage in ("hexmesh", "flow", "biometrics"):
        assert log.get(stage) == "ran", f"{stage} must follow the edited arteries: {log}"
    assert log.get("surfaces") == "reused" and "compartments" not in log, f"compartment stages ran: {log}"
    before, after = coarse_run["digests"], _digests(out)
    for name in ("labels.nii.gz", "registration/MRA.tfm", "surfaces/skull.vtp", "head_mesh.vtu"):
        assert after[name] == before[name], f"{name} changed although the edit does not reach it"
    for name in ("vessel_labels.nii.gz", "centerlines.vtp", "hexmesh.vtu", "flow.tsv", "branches.tsv"):
        assert after[name] != before[name], f"{name} did not follow the erased arteries"
    kept = sitk.GetArrayFromImage(sitk.ReadImage(str(out / "vessel_labels.nii.gz")))
    assert not (kept[erased] == L.ARTERIES).any(), "erased arteries came back"
