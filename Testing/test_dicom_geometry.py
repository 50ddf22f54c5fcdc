"""DICOM series read with their true geometry (BrainMeshLib.io.dicom): a head CT with a tilted
gantry or uneven slice spacing must not be squashed onto a uniform stack.

Each series is written here from an analytic object (two balls of known centres, HU 1000 in air
at -1000) sampled at the true physical position of every pixel, with the slice positions and
orientations a scanner writes: tilt 15 or 20 deg (slices advance along the table, their
planes tilted), 4 mm and 7 mm steps. Read back, the balls must sit where they are (centroid
within 0.5 mm) and the voxels must agree with the object away from its edges.
"""

import warnings

import numpy as np
import pytest
import SimpleITK as sitk

from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.dicom import DicomGeometryWarning
from BrainMeshLib.io.imageio import read_image

BALLS = ((np.array([2.0, -5.0, 20.0]), 22.0), (np.array([-30.0, 30.0, 16.0]), 9.0))
PIXEL_MM = 2.0
SIZE = 64


def _object(points: np.ndarray) -> np.ndarray:
    """HU of the analytic object at (n, 3) LPS points: partial volume over a 1 mm ramp."""
    hu = np.full(len(points), -1000.0)
    for centre, radius in BALLS:
        inside = np.clip(radius - np.linalg.norm(points - centre, axis=1) + 0.5, 0.0, 1.0)
        hu = np.maximum(hu, -1000.0 + 2000.0 * inside)
    return hu


def write_series(folder, table_z_mm, tilt_deg: float = 0.0):
    """One axial CT series: slice k at table position table_z_mm[k] (mm), its plane tilted by
    *tilt_deg* about the left-right axis (gantry tilt); returns the folder."""
    folder.mkdir(parents=True, exist_ok=True)
    t = np.radians(tilt_deg)
    row = np.array([1.0, 0.0, 0.0])
    col = np.array([0.0, np.cos(t), -np.sin(t)])
    normal = np.cross(row, col)
    origin0 = np.array([-SIZE * PIXEL_MM / 2, -SIZE * PIXEL_MM / 2, 0.0])
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    j, i = np.mgrid[0:SIZE, 0:SIZE]
    for k, z in enumerate(table_z_mm):
        position = origin0 + np.array([0.0, 0.0, z])       # the table moves along z
        pts = position + (i.ravel()[:, None] * PIXEL_MM) * row + (j.ravel()[:, None] * PIXEL_MM) * col
        arr = np.rint(_object(pts)).astype(np.int16).reshape(1, SIZE, SIZE)
        img = sitk.GetImageFromArray(arr)
        img.SetSpacing((PIXEL_MM, PIXEL_MM, 1.0))
        img.SetOrigin(tuple(position))
        img.SetDirection(tuple(np.stack([row, col, normal], axis=1).ravel()))
        tags = {"0008|0060": "CT", "0020|000d": "1.2.826.0.1.3680043.2.1125.1", "0020|000e": "1.2.826.0.1.3680043.2.1125.2",
                "0020|0013": str(k + 1), "0018|1120": f"{tilt_deg:.1f}",
                "0020|0032": "\\".join(f"{v:.4f}" for v in position),
                "0020|0037": "\\".join(f"{v:.6f}" for v in np.concatenate([row, col])),
                "0008|0018": f"1.2.826.0.1.3680043.2.1125.3.{k + 1}"}
        for key, value in tags.items():
            img.SetMetaData(key, value)
        writer.SetFileName(str(folder / f"slice{k:03d}.dcm"))
        writer.Execute(img)
    return folder


def _centroid(image: sitk.Image, ball: int = 0) -> np.ndarray:
    """Physical centre of mass of ball *ball* (HU above air as the mass, within 6 mm of the
    ball's true surface): a thresholded centroid of a 9 mm ball on 3 mm slices is biased by
    a millimetre by the sampling alone."""
    a = sitk.GetArrayFromImage(image).astype(float)
    idx = np.argwhere(a > -999.0)
    mass = (a[tuple(idx.T)] + 1000.0) / 2000.0
    d = np.array(image.GetDirection()).reshape(3, 3)
    pts = np.array(image.GetOrigin()) + (idx[:, ::-1] * np.array(image.GetSpacing())) @ d.T
    centre, radius = BALLS[ball]
    near = np.linalg.norm(pts - centre, axis=1) < radius + 6.0
    return (pts[near] * mass[near, None]).sum(axis=0) / mass[near].sum()


def _agreement(image: sitk.Image) -> float:
    """Mean |HU - object| over voxels at least 3 mm from every ball's surface."""
    a = sitk.GetArrayFromImage(image).astype(float)
    idx = np.indices(a.shape).reshape(3, -1)[::-1].T.astype(float)
    d = np.array(image.GetDirection()).reshape(3, 3)
    pts = np.array(image.GetOrigin()) + (idx * np.array(image.GetSpacing())) @ d.T
    far = np.ones(len(pts), bool)
    for centre, radius in BALLS:
        far &= np.abs(np.linalg.norm(pts - centre, axis=1) - radius) > 3.0
    return float(np.mean(np.abs(a.ravel()[far] - _object(pts[far]))))


@pytest.mark.parametrize("name, table_z, tilt", [
    ("tilted 15 deg, 3 mm", np.arange(0.0, 75.0, 3.0), 15.0),
    ("4 mm and 7 mm steps", np.concatenate([np.arange(0.0, 36.0, 4.0), np.arange(36.0, 80.0, 7.0)]), 0.0),
    ("tilted 20 deg, 4 mm and 7 mm", np.concatenate([np.arange(0.0, 36.0, 4.0), np.arange(36.0, 80.0, 7.0)]), 20.0),
])
def test_a_tilted_or_unevenly_spaced_series_keeps_its_true_geometry(tmp_path, name, table_z, tilt):
    """Where the slices really are decides where the skull is: both balls come back within
    0.5 mm of their true centres (a uniform stack puts them millimetres away), the voxels agree
    with the object away from its edges, and the user is told what was corrected."""
    folder = write_series(tmp_path / "series", table_z, tilt)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        image = read_image(folder, "CT")
    assert any(issubclass(w.category, DicomGeometryWarning) for w in caught), f"{name}: no word of the correction"
    for k, (centre, _) in enumerate(BALLS):
        err = np.linalg.norm(_centroid(image, k) - centre)
        assert err <= 0.5, f"{name}: ball {k} read {err:.2f} mm from where it is"
    mad = _agreement(image)
    assert mad <= 20.0, f"{name}: voxels differ from the object by {mad:.1f} HU on average away from edges"
    # the naive uniform stack really is wrong here (so the test can tell the two apart)
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(folder)))
    naive = reader.Execute()
    worst = max(np.linalg.norm(_centroid(naive, k) - c) for k, (c, _) in enumerate(BALLS))
    assert worst > 1.5, f"{name}: ITK's uniform stack is already right ({worst:.2f} mm): the case tests nothing"


def test_a_regular_series_is_read_as_it_is(tmp_path):
    """No tilt, one spacing: the volume is ITK's, without a warning, on the slices' own grid."""
    folder = write_series(tmp_path / "series", np.arange(0.0, 60.0, 2.5))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DicomGeometryWarning)
        image = read_image(folder, "CT")
    assert image.GetSize() == (SIZE, SIZE, 24)
    assert image.GetSpacing() == pytest.approx((PIXEL_MM, PIXEL_MM, 2.5))
    for k, (centre, _) in enumerate(BALLS):
        assert np.linalg.norm(_centroid(image, k) - centre) <= 0.5


@pytest.mark.parametrize("table_z, message", [
    (np.concatenate([np.arange(0.0, 20.0, 2.0), np.arange(40.0, 60.0, 2.0)]), "slices missing"),
    (np.concatenate([np.arange(0.0, 20.0, 2.0), [18.0], np.arange(20.0, 30.0, 2.0)]), "same position"),
])
def test_a_series_with_missing_or_doubled_slices_is_refused(tmp_path, table_z, message):
    """A gap of missing slices or a duplicated slice cannot be resampled honestly: one clear line."""
    folder = write_series(tmp_path / "series", table_z)
    with pytest.raises(InputError, match=message):
        read_image(folder, "CT")
