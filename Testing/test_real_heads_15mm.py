"""A plain 1.5 mm T1 of a whole head with its neck: the brain keeps its cerebellum and brainstem.

Thresholded erosion can cut the posterior fossa off the brain where a coarse grid joins it to
the neck; the learned brain mask (deepbet's networks) holds it. Measured on the Seg3D head
resampled to 1.5 mm against its intracranial mask (brain and CSF inside the skull).
"""

import numpy as np
import pytest
import SimpleITK as sitk

from conftest import real_data
from BrainMeshLib.core import labels as L
from BrainMeshLib.segmentation.compartments import segment_compartments
from BrainMeshLib.segmentation.learned_brain import learned_brain_available
from BrainMeshLib.core.progress import silent

pytestmark = pytest.mark.realdata


def _resampled(image: sitk.Image, spacing_mm: float, interpolator=sitk.sitkLinear) -> sitk.Image:
    size = [int(round(n * s / spacing_mm)) for n, s in zip(image.GetSize(), image.GetSpacing())]
    return sitk.Resample(image, size, sitk.Transform(), interpolator, image.GetOrigin(), (spacing_mm,) * 3,
                         image.GetDirection(), 0.0, image.GetPixelID())


def _superior_mm(image: sitk.Image) -> np.ndarray:
    """Physical S coordinate (mm, LPS z) of every voxel, as a (z, y, x) array."""
    idx = np.indices(image.GetSize()[::-1]).reshape(3, -1)[::-1].T.astype(float)
    d = np.array(image.GetDirection()).reshape(3, 3)
    pts = np.array(image.GetOrigin()) + (idx * np.array(image.GetSpacing())) @ d.T
    return pts[:, 2].reshape(image.GetSize()[::-1])


@pytest.fixture(scope="module")
def seg3d_15mm():
    folder = real_data("seg3d_mit")
    t1 = _resampled(sitk.ReadImage(str(folder / "MR_T1_wholehead.nii.gz"), sitk.sitkFloat32), 1.5)
    result = segment_compartments(t1, progress=silent())
    brain = sitk.Resample(sitk.ReadImage(str(folder / "Brain.nrrd")), result.labels, sitk.Transform(),
                          sitk.sitkNearestNeighbor, 0)
    return result, sitk.GetArrayFromImage(brain) > 0


def test_the_posterior_fossa_stays_in_the_cavity_of_a_15mm_head(seg3d_15mm):
    """Cerebellum and brainstem are a sixth of the brain and carry the fourth ventricle: lost,
    the head model has no posterior fossa. The lowest 40 mm of Seg3D's intracranial mask (the
    posterior fossa and the foramen magnum) must be >= 90 % inside our cavity."""
    result, truth = seg3d_15mm
    lab = sitk.GetArrayViewFromImage(result.labels)
    s = _superior_mm(result.labels)
    fossa = truth & (s < s[truth].min() + 40.0)
    covered = np.isin(lab[fossa], L.INTRACRANIAL).mean()
    assert covered >= 0.90, f"only {100 * covered:.0f} % of the posterior fossa is in the cranial cavity"
    brain = np.isin(lab[fossa], (L.GREY_MATTER, L.WHITE_MATTER, L.FOURTH_VENTRICLE)).mean()
    assert brain >= 0.6, f"only {100 * brain:.0f} % of the posterior fossa is labelled brain tissue"


def test_the_intracranial_volume_of_a_15mm_head_matches_the_mask(seg3d_15mm):
    """On the coarse grid the cavity must still match the careful mask (Dice >= 0.94)."""
    result, truth = seg3d_15mm
    ours = np.isin(sitk.GetArrayViewFromImage(result.labels), L.INTRACRANIAL)
    d = 2.0 * np.count_nonzero(ours & truth) / (ours.sum() + truth.sum())
    assert d >= 0.94, f"intracranial Dice {d:.3f} at 1.5 mm"


@pytest.mark.skipif(not learned_brain_available(), reason="learned brain extraction not installed")
def test_the_learned_extraction_ran_and_is_recorded(seg3d_15mm):
    """A reviewer must know which extraction drew the brain."""
    result, _ = seg3d_15mm
    assert result.quality["brain_extraction"].startswith("learned"), result.quality["brain_extraction"]
