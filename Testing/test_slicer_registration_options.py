"""The Slicer module's registration options, on real MRML (slicer-core): "Register all loaded volumes"
and "Harden transforms".

The module file imports Slicer's application classes, which slicer-core lacks, so its Logic
class and scene functions are compiled from the source (slicer_harness.py)
and run against a real vtkMRMLScene that stands in for ``slicer.mrmlScene``. The Logic's own
exportInputs, _runStage and addResultsToScene do the work: the same calls the Apply button
makes (in a child process, through the same ``commands`` and the same scene step).
"""

import json

import numpy as np
import pytest
import SimpleITK as sitk
import vtk

slicer = pytest.importorskip("slicer")

import slicer_harness as harness  # noqa: E402 (after the skip: the harness needs slicer-core)

#: the two extra volumes' node names: a space and a dot, which file names must survive
EXTRA = {"T2": "phantom T2", "MRA": "phantom MRA.nii"}


def _scene_with_phantom(phantom):
    """A scene holding the phantom's T1 and, under other names, its T2 and MRA (nothing selected but the T1)."""
    from BrainMeshLib.slicer.nodes import new_scene, volume_node_from_image
    scene = new_scene()
    volumes = {m: volume_node_from_image(scene, sitk.ReadImage(str(phantom / f"{m}.nii.gz"), sitk.sitkFloat32),
                                              EXTRA.get(m, m)) for m in ("T1", "T2", "MRA")}
    return scene, volumes


def _parameters(volumes, out, harden):
    """The parameter node (its fields and defaults from the module file) with "Register all loaded volumes"."""
    return harness.parameters("BrainMeshModule", t1Volume=volumes["T1"], registerAllLoaded=True,
                              hardenTransforms=harden, outputDirectory=out)


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    """The digital phantom at 4 mm (T1 plus T2 and MRA rotated and shifted by known amounts), shared per session."""
    return harness.phantom(tmp_path_factory)


@pytest.fixture(scope="module")
def runs(phantom, tmp_path_factory):
    """One registration run with "Register all loaded volumes" through the Logic, its results added to two
    scenes: as they come (transforms kept) and with "Harden transforms"."""
    from BrainMeshLib.core.progress import silent
    module = harness.brainmesh_module()
    out = tmp_path_factory.mktemp("results")
    found = {}
    for harden in (False, True):
        scene, volumes = _scene_with_phantom(phantom)
        with harness.installed(scene):
            logic = module.BrainMeshModuleLogic()
            p = _parameters(volumes, out, harden)
            inputs = logic.exportInputs(p, out)
            if not harden:   # the registration itself runs once; the second scene gets the same files
                results = {"registration": logic._runStage("registration", p, inputs, out, silent())}
            added = logic.addResultsToScene(p, results, out)
            again = [node.GetName() for _stem, node in module.volumesToRegister(scene, [volumes["T1"]])]
        found[harden] = {"scene": scene, "volumes": volumes, "inputs": inputs, "added": added, "again": again}
    return found


def _transforms(added):
    return {n.GetName(): n for n in added if n.IsA("vtkMRMLLinearTransformNode")}


def _moved(added):
    return {n.GetName(): n for n in added if n.IsA("vtkMRMLScalarVolumeNode") and n.GetName().endswith(" moved")}


def test_every_other_loaded_volume_gets_its_own_transform_with_the_moved_volume_under_it(runs):
    """With "Register all loaded volumes" the user gets, for each volume other than the T1, one transform named
    after it with that volume under it, even though no T2/MRA/MRV was chosen in the selectors."""
    run = runs[False]
    assert sorted(run["inputs"]) == sorted(["T1", "phantom_T2", "phantom_MRA_nii"]), \
        f"the run registered {sorted(run['inputs'])}, not the two other loaded volumes"
    transforms, moved = _transforms(run["added"]), _moved(run["added"])
    assert sorted(transforms) == sorted(f"{name} to T1" for name in EXTRA.values()), \
        f"the transform nodes are {sorted(transforms)}"
    for name in EXTRA.values():
        volume = moved.get(f"{name} moved")
        assert volume is not None, f"no moved copy of '{name}' reached the scene: {sorted(moved)}"
        assert volume.GetParentTransformNode() is transforms[f"{name} to T1"], \
            f"'{name} moved' is not under '{name} to T1'"
        assert volume.GetImageData() is not None and volume.GetImageData().GetNumberOfPoints() > 0, \
            f"'{name} moved' holds no image"
    for modality, name in EXTRA.items():
        assert run["volumes"][modality].GetParentTransformNode() is None, \
            f"the user's own '{name}' was moved (only the copy should be)"
    assert run["volumes"]["T1"].GetName() not in {n.GetName() for n in run["added"]}, "the T1 was registered to itself"


def test_a_second_run_does_not_register_the_volumes_the_first_run_added(runs):
    """Pressing Apply again must not register the moved copies (and resampled volumes) of the last run: only the
    user's own volumes count as "loaded volumes"."""
    for harden, run in runs.items():
        assert sorted(run["again"]) == sorted(EXTRA.values()), \
            f"after a run, 'all loaded volumes' would register {sorted(run['again'])}"


def _matrix(node):
    m = vtk.vtkMatrix4x4()
    node.GetIJKToRASMatrix(m)
    return np.array([[m.GetElement(r, c) for c in range(4)] for r in range(4)])


def test_harden_leaves_no_parent_transform_and_the_volume_lies_on_the_t1(runs, phantom):
    """With "Harden transforms" the moved volumes carry the registration in their own geometry: no transform
    above them, and a brain point of the T1 falls on the same anatomy of the moving image as the phantom's
    truth says (within 1 mm at 4 mm voxels, against 7-10 mm unmoved; the registration's own accuracy is
    tested elsewhere)."""
    truth = json.loads((phantom / "truth" / "transforms.json").read_text(encoding="utf-8"))
    kept, hardened = runs[False], runs[True]
    lps = np.diag([-1.0, -1.0, 1.0, 1.0])
    t1 = hardened["volumes"]["T1"]
    centre_ras = _matrix(t1) @ np.r_[(np.array(t1.GetImageData().GetDimensions()) - 1) / 2.0, 1.0]
    points = [centre_ras + np.r_[d, 0.0] for d in ([0, 0, 0], [20, 0, 0], [0, -25, 10], [-15, 20, -10])]
    assert sorted(_transforms(hardened["added"])) == sorted(_transforms(kept["added"])), \
        "hardening changed which transforms the run made"
    for modality, name in EXTRA.items():
        volume = _moved(hardened["added"])[f"{name} moved"]
        assert volume.GetParentTransformNode() is None, f"'{name} moved' is still under a transform after hardening"
        original = _matrix(_moved(kept["added"])[f"{name} moved"])
        assert not np.allclose(_matrix(volume), original, atol=1e-3), \
            f"hardening left the geometry of '{name} moved' unchanged"
        t1_to_moving = lps @ np.array(truth[modality]["matrix"]) @ lps   # RAS of T1 -> RAS of the moving image
        errors = []
        for p in points:
            ijk = np.linalg.inv(_matrix(volume)) @ p        # where the hardened volume shows T1 point p
            errors.append(np.linalg.norm((original @ ijk)[:3] - (t1_to_moving @ p)[:3]))
        assert max(errors) <= 1.0, (f"'{name} moved' after hardening is off the T1 by up to {max(errors):.2f} mm "
                                    f"at brain points (truth: {truth[modality]['rotation_deg']:.1f} deg)")
