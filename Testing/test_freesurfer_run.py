"""FreeSurfer's files as inputs, end to end: a T1.mgz read like any volume, and `--aseg`
replacing BrainMesh's brain labels (registered to the T1 when it comes from another scan).

The aseg is written from the phantom's truth in FreeSurfer's conformed space (LIA, 1 mm,
256^3) with FreeSurfer's codes, as recon-all writes mri/aseg.mgz.
"""

import json

import numpy as np
import pytest
import SimpleITK as sitk

nib = pytest.importorskip("nibabel")

from BrainMeshLib.core import labels as L
from BrainMeshLib.io.imageio import read_image
from BrainMeshLib.workflow.pipeline import run_compartments
from BrainMeshLib.core.progress import silent

#: BrainMesh label -> a FreeSurfer code of that compartment (extra-cerebral CSF is unlabelled in an aseg)
TO_FREESURFER = {L.GREY_MATTER: 3, L.WHITE_MATTER: 2, L.LATERAL_VENTRICLES: 4, L.THIRD_VENTRICLE: 14,
                 L.FOURTH_VENTRICLE: 15}


def _conformed_grid(centre_lps) -> sitk.Image:
    """FreeSurfer's conformed grid (LIA, 1 mm, 256^3) centred on *centre_lps*, as a SimpleITK image."""
    g = sitk.Image([256, 256, 256], sitk.sitkInt32)
    # LIA in RAS: i -> left (-R... i.e. +L), j -> inferior, k -> anterior; in LPS: i -> +L, j -> -S, k -> -P
    direction = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0]])
    g.SetDirection(direction.ravel().tolist())
    g.SetSpacing((1.0, 1.0, 1.0))
    g.SetOrigin((np.asarray(centre_lps) - direction @ np.full(3, 128.0)).tolist())
    return g


def _save_mgz(image: sitk.Image, path):
    """A SimpleITK image (LPS) as .mgz (RAS vox2ras), the way FreeSurfer stores it."""
    data = np.transpose(sitk.GetArrayFromImage(image), (2, 1, 0))
    d = np.array(image.GetDirection()).reshape(3, 3) * np.array(image.GetSpacing())
    affine = np.eye(4)
    affine[:3, :3] = np.diag([-1.0, -1.0, 1.0]) @ d
    affine[:3, 3] = np.diag([-1.0, -1.0, 1.0]) @ np.array(image.GetOrigin())
    nib.save(nib.MGHImage(data, affine), str(path))
    return path


def _aseg_from_truth(truth: sitk.Image, path, moved: sitk.Transform = None):
    """The truth's brain as FreeSurfer codes on the conformed grid; *moved* maps conformed
    points to truth points (an aseg of another scan of the same head)."""
    codes = np.zeros(256, np.int32)
    for label, code in TO_FREESURFER.items():
        codes[label] = code
    centre = truth.TransformContinuousIndexToPhysicalPoint([(n - 1) / 2 for n in truth.GetSize()])
    grid = _conformed_grid(centre)
    on_grid = sitk.Resample(truth, grid, moved or sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    aseg = sitk.GetImageFromArray(codes[sitk.GetArrayFromImage(on_grid)])
    aseg.CopyInformation(grid)
    return _save_mgz(aseg, path)


def _dice(a, b):
    return 2.0 * np.count_nonzero(a & b) / max(np.count_nonzero(a) + np.count_nonzero(b), 1)


def test_a_t1_mgz_reads_as_the_same_volume_in_the_same_place(phantom_dir, tmp_path):
    """FreeSurfer users hand over T1.mgz: it must read, and sit where the NIfTI of the same scan sits."""
    nifti = read_image(phantom_dir / "T1.nii.gz", "T1")
    mgz = read_image(_save_mgz(nifti, tmp_path / "T1.mgz"), "T1")
    assert mgz.GetSize() == nifti.GetSize()
    for a, b in ((mgz.GetOrigin(), nifti.GetOrigin()), (mgz.GetSpacing(), nifti.GetSpacing()),
                 (mgz.GetDirection(), nifti.GetDirection())):
        assert np.allclose(a, b, atol=1e-4), f"the .mgz geometry {a} differs from the NIfTI's {b}"
    assert np.array_equal(sitk.GetArrayViewFromImage(mgz), sitk.GetArrayViewFromImage(nifti))


@pytest.fixture(scope="module")
def truth(phantom_dir):
    return sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz"))


@pytest.mark.parametrize("moved", [False, True], ids=["same-scanner-space", "another-scan"])
def test_the_aseg_replaces_the_brain_labels_where_the_anatomy_is(phantom_dir, truth, tmp_path, moved):
    """With --aseg the brain labels are FreeSurfer's and land on the T1 where they belong, also
    when the aseg comes from another scan (rotated 4 deg, shifted 6 mm): registered to the T1."""
    transform = None
    if moved:
        transform = sitk.Euler3DTransform()
        transform.SetCenter(truth.TransformContinuousIndexToPhysicalPoint([(n - 1) / 2 for n in truth.GetSize()]))
        transform.SetRotation(np.radians(4.0), np.radians(-3.0), 0.0)
        transform.SetTranslation((6.0, -4.0, 3.0))
    aseg = _aseg_from_truth(truth, tmp_path / "aseg.mgz", transform)
    out = tmp_path / "out"
    paths = run_compartments(phantom_dir / "T1.nii.gz", None, out, progress=silent(), aseg=aseg)
    got = sitk.GetArrayFromImage(sitk.ReadImage(str(paths["labels"])))
    want = sitk.GetArrayViewFromImage(truth)
    for label, floor in ((L.GREY_MATTER, 0.90), (L.WHITE_MATTER, 0.90), (L.LATERAL_VENTRICLES, 0.85),
                         (L.THIRD_VENTRICLE, 0.70), (L.FOURTH_VENTRICLE, 0.80)):
        d = _dice(got == label, want == label)
        assert d >= floor, f"label {label} from the aseg has Dice {d:.3f} against the truth (needs {floor})"
    quality = json.loads(paths["quality"].read_text())
    assert quality["brain_labels"]["source"] == "FreeSurfer"
    assert quality["brain_labels"]["registered"] is moved, "the registration ran when it was not needed, or not when it was"
    assert np.isin(got[want == L.SKULL], (L.SKULL, L.SCALP, L.CSF)).mean() > 0.9, "the skull is no longer BrainMesh's"


def test_a_ribbon_without_an_aseg_is_refused(phantom_dir, tmp_path):
    """--ribbon only refines an aseg: alone it is a mistake the user must hear about."""
    from BrainMeshLib.core.errors import InputError
    with pytest.raises(InputError, match="needs --aseg"):
        run_compartments(phantom_dir / "T1.nii.gz", None, tmp_path / "o", progress=silent(),
                         ribbon=tmp_path / "ribbon.mgz")
    assert not (tmp_path / "o").exists()


def test_a_run_reads_an_mgz_t1_through_a_nifti_copy_every_stage_and_slicer_can_load(phantom_dir, tmp_path):
    """`brainmesh run --t1 T1.mgz`: the report and Slicer's storage nodes read NIfTI, not .mgz;
    the run works on a NIfTI copy in inputs/ with the same voxels and geometry."""
    from BrainMeshLib.workflow.pipeline import _readable_copies
    nifti = read_image(phantom_dir / "T1.nii.gz", "T1")
    given = {"T1": _save_mgz(nifti, tmp_path / "T1.mgz"), "T2": phantom_dir / "T2.nii.gz"}
    copies = _readable_copies(given, tmp_path / "out")
    assert copies["T2"] == given["T2"], "a NIfTI input was copied"
    assert copies["T1"] == tmp_path / "out" / "inputs" / "T1.nii.gz"
    copy = sitk.ReadImage(str(copies["T1"]))
    assert np.allclose(copy.GetOrigin(), nifti.GetOrigin(), atol=1e-4)
    assert np.allclose(copy.GetDirection(), nifti.GetDirection(), atol=1e-5)
    assert np.array_equal(sitk.GetArrayViewFromImage(copy), sitk.GetArrayViewFromImage(nifti))
