"""FreeSurfer import: aseg/aparc+aseg (+ ribbon) .mgz mapped onto the BrainMesh label table.

The volumes are written here with nibabel in FreeSurfer's conformed orientation (LIA, 1 mm,
256^3 cropped to 64^3), the way recon-all writes mri/aseg.mgz.
"""

import numpy as np
import pytest
import SimpleITK as sitk

nib = pytest.importorskip("nibabel")

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.freesurfer import (map_freesurfer_codes, read_freesurfer_labels, read_mgz,
                                     with_freesurfer_brain)

N = 64
#: conformed LIA vox2ras (FreeSurfer's orig.mgz convention), centred
LIA = np.array([[-1.0, 0, 0, N / 2], [0, 0, 1.0, -N / 2], [0, -1.0, 0, N / 2], [0, 0, 0, 1]])

#: (FreeSurfer code, block in voxel index i0:i1, j0:j1, k0:k1, expected BrainMesh label)
BLOCKS = [
    (3, (4, 20, 4, 20, 4, 20), L.GREY_MATTER),        # left cerebral cortex
    (2, (22, 34, 4, 20, 4, 20), L.WHITE_MATTER),      # left cerebral white matter
    (4, (36, 44, 4, 20, 4, 20), L.LATERAL_VENTRICLES),
    (5, (46, 50, 4, 20, 4, 20), L.LATERAL_VENTRICLES),  # inferior lateral ventricle
    (14, (4, 8, 24, 40, 4, 20), L.THIRD_VENTRICLE),
    (15, (10, 18, 24, 40, 4, 20), L.FOURTH_VENTRICLE),
    (24, (20, 30, 24, 40, 4, 20), L.CSF),
    (10, (32, 42, 24, 40, 4, 20), L.GREY_MATTER),     # thalamus: deep grey
    (16, (44, 54, 24, 40, 4, 20), L.WHITE_MATTER),    # brainstem
    (8, (4, 20, 44, 60, 24, 40), L.GREY_MATTER),      # cerebellar cortex
    (7, (22, 34, 44, 60, 24, 40), L.WHITE_MATTER),    # cerebellar white matter
    (1021, (36, 44, 44, 60, 24, 40), L.GREY_MATTER),  # aparc parcel (lingual)
    (30, (46, 50, 44, 60, 24, 40), 0),                # vessel: not a compartment
]


def _codes() -> np.ndarray:
    a = np.zeros((N, N, N), np.int32)
    for code, (i0, i1, j0, j1, k0, k1), _ in BLOCKS:
        a[i0:i1, j0:j1, k0:k1] = code
    return a


@pytest.fixture(scope="module")
def aseg_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("fs") / "aseg.mgz"
    nib.save(nib.MGHImage(_codes(), LIA), str(p))
    return p


def _reference_grid() -> sitk.Image:
    """A T1-like grid in another orientation and voxel size (LPS identity, 1.25 mm)."""
    ref = sitk.Image([56, 56, 56], sitk.sitkFloat32)
    ref.SetSpacing((1.25, 1.25, 1.25))
    ref.SetOrigin((-34.0, -34.0, -34.0))
    return ref


def test_every_freesurfer_structure_lands_in_its_compartment():
    """A user importing FreeSurfer gets cortex, deep grey and cerebellar cortex as grey matter,
    white matter and brainstem as white matter, each ventricle as its own label."""
    mapped, unmapped = map_freesurfer_codes(_codes())
    for code, (i0, i1, j0, j1, k0, k1), want in BLOCKS:
        got = np.unique(mapped[i0:i1, j0:j1, k0:k1])
        assert list(got) == [want], f"FreeSurfer code {code} became {list(got)}, expected label {want}"
    assert 30 in unmapped and unmapped[30] == 4 * 16 * 16, "codes that are no compartment are not reported"


def test_imported_labels_sit_at_the_same_physical_place_on_the_t1(aseg_path):
    """The labels must overlay the T1 in Slicer: each block ends up where its RAS coordinates
    say, on a T1 grid of another orientation and voxel size (Dice against the block resampled
    by the affine, computed here independently with numpy)."""
    ref = _reference_grid()
    lab = sitk.GetArrayFromImage(read_freesurfer_labels(aseg_path, reference=ref))
    # physical LPS centres of the reference voxels -> RAS -> FreeSurfer voxel index
    size = ref.GetSize()
    zz, yy, xx = np.meshgrid(*[np.arange(s) for s in size[::-1]], indexing="ij")
    lps = np.stack([ref.GetOrigin()[d] + ref.GetSpacing()[d] * idx for d, idx in enumerate((xx, yy, zz))], -1)
    ras = lps * np.array([-1, -1, 1])
    ijk = np.rint((ras - LIA[:3, 3]) @ np.linalg.inv(LIA[:3, :3]).T).astype(int)
    inside = np.all((ijk >= 0) & (ijk < N), axis=-1)
    expect = np.zeros(lab.shape, np.uint8)
    mapped, _ = map_freesurfer_codes(_codes())
    expect[inside] = mapped[tuple(ijk[inside].T)]
    for value in (L.GREY_MATTER, L.WHITE_MATTER, L.LATERAL_VENTRICLES, L.THIRD_VENTRICLE,
                  L.FOURTH_VENTRICLE, L.CSF):
        a, b = lab == value, expect == value
        dice = 2 * np.count_nonzero(a & b) / max(1, a.sum() + b.sum())
        assert dice >= 0.9, f"label {value}: imported labels are misplaced on the T1 (Dice {dice:.3f})"


def test_the_ribbon_overrides_the_aseg_cortex(tmp_path, aseg_path):
    """FreeSurfer's ribbon, from its surfaces, is the better cortex; where it says cortex
    the import must say grey matter even if the aseg said white matter."""
    rib = np.zeros((N, N, N), np.int32)
    rib[22:28, 4:20, 4:20] = 3          # cortex over part of the aseg white matter block
    rib[28:34, 4:20, 4:20] = 2
    p = tmp_path / "ribbon.mgz"
    nib.save(nib.MGHImage(rib, LIA), str(p))
    lab = sitk.GetArrayFromImage(read_freesurfer_labels(aseg_path, ribbon=p))
    # the sitk array is (k, j, i)
    assert np.all(lab[4:20, 4:20, 22:28] == L.GREY_MATTER), "ribbon cortex did not become grey matter"
    assert np.all(lab[4:20, 4:20, 28:34] == L.WHITE_MATTER), "ribbon white matter was lost"
    assert np.all(lab[4:20, 4:20, 36:44] == L.LATERAL_VENTRICLES), "the ribbon overwrote a ventricle"


def test_freesurfer_brain_replaces_ours_without_overlaps(aseg_path):
    """Combining our scalp and skull with a FreeSurfer brain keeps one label per voxel and
    keeps the cavity closed: what FreeSurfer does not label inside it is CSF."""
    fs = read_freesurfer_labels(aseg_path)
    ours = np.zeros(sitk.GetArrayViewFromImage(fs).shape, np.uint8)
    ours[:] = L.SCALP
    ours[2:62, 2:62, 2:62] = L.SKULL
    ours[3:61, 3:61, 3:61] = L.GREY_MATTER
    img = sitk.GetImageFromArray(ours)
    img.CopyInformation(fs)
    out = sitk.GetArrayFromImage(with_freesurfer_brain(img, fs))
    f = sitk.GetArrayViewFromImage(fs)
    assert np.all(out[f > 0] == f[f > 0]), "FreeSurfer labels were not kept"
    cavity_rest = (ours == L.GREY_MATTER) & (f == 0)
    assert np.all(out[cavity_rest] == L.CSF), "unlabelled cavity voxels did not become CSF"
    assert np.all(out[(ours == L.SCALP) & (f == 0)] == L.SCALP), "the scalp changed"


def test_a_file_that_is_not_a_volume_is_refused_in_one_line(tmp_path):
    """A wrong file must give one clear line (CLI exit 2), not a traceback."""
    bad = tmp_path / "aseg.mgz"
    bad.write_bytes(b"not an mgz")
    with pytest.raises(InputError, match="aseg"):
        read_freesurfer_labels(bad)
    with pytest.raises(InputError, match="no such file"):
        read_mgz(tmp_path / "missing.mgz")
