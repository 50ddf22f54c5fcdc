"""CT input: the phantom's CT in Hounsfield units, its bone drawn on the T1's grid, refusals.

The skull and the head's outline come from a CT when one is given (Hsu et al. 2015 name CT the
better source of the skull, which MRI hardly shows). Quick checks here; the registration and the
whole compartments run with a CT are in test_ct_run.py.
"""

import json
import subprocess
import sys

import numpy as np
import pytest
import SimpleITK as sitk

from conftest import ROOT, real_data
from BrainMeshLib.core import labels as L
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.headgate import check_hounsfield
from BrainMeshLib.segmentation.skull_scalp import bone_on_grid


def dice(a, b) -> float:
    return 2.0 * np.count_nonzero(a & b) / max(1, np.count_nonzero(a) + np.count_nonzero(b))


def true_transform(phantom, modality: str) -> sitk.Transform:
    m = np.array(json.loads((phantom / "truth" / "transforms.json").read_text(encoding="utf-8"))[modality]["matrix"])
    return sitk.AffineTransform(m[:3, :3].ravel().tolist(), m[:3, 3].tolist())


@pytest.fixture(scope="module")
def phantom(phantom_dir):
    t1 = sitk.ReadImage(str(phantom_dir / "T1.nii.gz"), sitk.sitkFloat32)
    ct = sitk.ReadImage(str(phantom_dir / "CT.nii.gz"))
    truth = sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz"), sitk.sitkUInt8)
    return {"dir": phantom_dir, "t1": t1, "ct": ct, "truth": truth, "to_ct": true_transform(phantom_dir, "CT")}


def test_the_phantom_ct_holds_hounsfield_units_of_head_tissues(phantom):
    """A CT is read in Hounsfield units: through the true transform, air near -1000, brain
    20-50, CSF near water, bone above 1000; int16 on a grid of its own, rigidly moved."""
    ct, truth = phantom["ct"], phantom["truth"]
    assert ct.GetPixelID() == sitk.sitkInt16 and ct.GetSize() != phantom["t1"].GetSize()
    on_t1 = sitk.GetArrayFromImage(sitk.Resample(ct, truth, phantom["to_ct"], sitk.sitkNearestNeighbor, -1024))
    lab = sitk.GetArrayFromImage(truth)
    core = lambda v: sitk.GetArrayFromImage(sitk.BinaryErode(truth == v, [2, 2, 2])) > 0  # noqa: E731
    expected = {L.SKULL: (1000, 1600), L.GREY_MATTER: (30, 50), L.WHITE_MATTER: (18, 38), L.CSF: (-5, 20)}
    for value, (lo, hi) in expected.items():
        m = float(np.median(on_t1[core(value)]))
        assert lo <= m <= hi, f"{L.BY_VALUE[value].name}: median {m:.0f} HU outside {lo}-{hi}"
    assert float(np.median(on_t1[lab == 0])) < -950
    angle = np.degrees(np.arccos(np.clip((np.trace(np.array(phantom["to_ct"].GetMatrix()).reshape(3, 3)) - 1) / 2, -1, 1)))
    assert angle > 1.0 or np.linalg.norm(phantom["to_ct"].GetTranslation()) > 2.0, "the CT is not misaligned"


def test_the_bone_of_the_ct_lands_on_the_true_skull_of_the_t1_grid(phantom):
    """With the true transform, the bone drawn on the 1.5 mm T1 grid from the 1.1 x 1.1 x 1.5 mm
    CT matches the true skull (Dice >= 0.98) and the head its outline (>= 0.99): the edges lie
    at the half-maximum, between the CT's voxels (docs/ct.md)."""
    bone, head, covered = bone_on_grid(phantom["ct"], phantom["t1"], phantom["to_ct"])
    lab = sitk.GetArrayFromImage(phantom["truth"])
    assert covered.mean() > 0.99
    d = dice(bone, lab == L.SKULL)
    assert d >= 0.98, f"CT bone against the true skull: Dice {d:.4f}"
    h = dice(head, lab > 0)
    assert h >= 0.99, f"CT head against the true head: Dice {h:.4f}"


def test_an_mri_given_as_ct_is_refused(phantom):
    """An MRI has no air near -1000: refused in one line before any work."""
    with pytest.raises(InputError, match="not in Hounsfield units"):
        check_hounsfield(phantom["t1"], "CT")
    check_hounsfield(phantom["ct"], "CT")


def test_the_command_line_refuses_an_mri_as_ct_with_exit_2_and_writes_nothing(phantom, tmp_path):
    """`brainmesh compartments --ct` with a T1 given as CT: exit 2, one line on stderr, no output."""
    out = tmp_path / "out"
    t1 = phantom["dir"] / "T1.nii.gz"
    proc = subprocess.run([sys.executable, "-m", "BrainMeshLib.cli", "compartments", "--t1", str(t1), "--ct", str(t1),
                           "--out", str(out)], capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT / "BrainMeshModule"), "PATH": "/usr/bin:/bin"}, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Hounsfield" in lines[0], proc.stderr
    assert not out.exists() or not any(out.iterdir())


def test_a_real_head_ct_passes_the_unit_check_and_holds_an_adult_skull():
    """The real head CT (InVesalius' "Cranium", skull base to vertex) is in Hounsfield units; its
    bone, drawn at the half-maximum, is within what a head CT holds (the cranium with part of the
    face and the upper cervical spine)."""
    folder = real_data("invesalius_ct_gpl2")
    ct = sitk.ReadImage(str(folder / "cranium_ct_0051.nii.gz"))
    check_hounsfield(ct, "CT")
    bone, head, covered = bone_on_grid(ct, ct)
    ml = float(np.prod(ct.GetSpacing())) / 1000.0
    bone_ml, head_ml = bone.sum() * ml, head.sum() * ml
    assert 250 <= bone_ml <= 1500, f"bone {bone_ml:.0f} mL"
    assert 2000 <= head_ml <= 6500, f"head {head_ml:.0f} mL"
    # against InVesalius' own bone mask (>= 226 HU): the half-maximum keeps its bone and leaves
    # out the partial-volume rim, and only that (everything it leaves lies within 2 mm of ours)
    from scipy import ndimage
    ref = sitk.GetArrayFromImage(sitk.ReadImage(str(folder / "cranium_invesalius_mask0.nii.gz"))) > 0
    assert np.count_nonzero(bone & ref) >= 0.99 * np.count_nonzero(bone)
    share = np.count_nonzero(bone) / np.count_nonzero(ref)
    assert 0.6 <= share <= 0.95, f"the half-maximum keeps {100 * share:.0f} % of the 226 HU mask"
    far = ndimage.distance_transform_edt(~bone, sampling=ct.GetSpacing()[::-1])[ref & ~bone]
    assert np.percentile(far, 99) <= 2.0, f"226 HU voxels {np.percentile(far, 99):.1f} mm from our bone"
