"""DICOM series with their true geometry: gantry tilt and uneven slice spacing resampled, not ignored.

ITK stacks the slices of a series on one uniform grid along the normal of the first slice: a
head CT acquired with a tilted gantry (its slices sheared along the table) or with slices of
different spacing (4 mm through the skull base, 7 mm above, say) comes back squashed, with
no word. Here each slice's Image Position (Patient) (0020,0032) is read; when the slices do
not lie on one uniform stack along their normal, the volume is resampled onto an orthogonal
grid with the smallest slice step (trilinear between the two slices that bracket each output
plane, each slice shifted by its own in-plane offset): the correction dcm2niix applies
(Li et al. 2016, doi:10.1016/j.jneumeth.2016.03.001; its gantry-tilt and "equalize
variable slice distances" options). Slices of different orientations, two slices at one
position and gaps wider than :data:`MAX_GAP_RATIO` smallest steps (missing slices) are refused.
"""

import warnings
from pathlib import Path
from typing import List, Tuple

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi

from BrainMeshLib.core.errors import InputError

#: relative difference of slice steps tolerated as one uniform spacing
UNIFORM_TOLERANCE = 0.01
#: in-plane offset between first and last slice tolerated as no tilt (mm)
SHEAR_TOLERANCE_MM = 0.01
#: a step wider than this many smallest steps is a missing slice
MAX_GAP_RATIO = 3.0


class DicomGeometryWarning(UserWarning):
    """A DICOM series was resampled to its true geometry (tilt or uneven slice spacing)."""


def _floats(text: str) -> List[float]:
    return [float(v) for v in text.replace(" ", "").strip("\\").split("\\") if v]


def slice_geometry(files: List[str]) -> Tuple[np.ndarray, np.ndarray]:
    """Image Position (Patient) of each file (n x 3, mm, LPS) and the common Image Orientation
    (Patient) (row and column cosines, 2 x 3); InputError when the orientations differ."""
    positions, orientations = [], []
    reader = sitk.ImageFileReader()
    for f in files:
        reader.SetFileName(f)
        reader.ReadImageInformation()
        if not (reader.HasMetaDataKey("0020|0032") and reader.HasMetaDataKey("0020|0037")):
            raise InputError(f"{f}: no Image Position / Orientation (Patient) in the DICOM header")
        positions.append(_floats(reader.GetMetaData("0020|0032")))
        orientations.append(_floats(reader.GetMetaData("0020|0037")))
    orient = np.array(orientations, float).reshape(len(files), 2, 3)
    if np.abs(orient - orient[0]).max() > 1e-4:
        raise InputError(f"{Path(files[0]).parent}: the slices of the series have different orientations; "
                         "export them as separate series")
    return np.array(positions, float), orient[0]


def read_dicom_series(folder: Path) -> sitk.Image:
    """The DICOM series of *folder* (the one with the most slices) with its true geometry."""
    reader = sitk.ImageSeriesReader()
    series = reader.GetGDCMSeriesIDs(str(folder))
    if not series:
        raise InputError(f"{folder}: folder holds no DICOM series")
    # the series with the most slices is the volume a user means
    series = sorted(series, key=lambda s: -len(reader.GetGDCMSeriesFileNames(str(folder), s)))
    files = list(reader.GetGDCMSeriesFileNames(str(folder), series[0]))
    reader.SetFileNames(files)
    stacked = reader.Execute()
    if len(files) < 2 or stacked.GetDimension() != 3:
        return stacked
    positions, (row, col) = slice_geometry(files)
    normal = np.cross(row, col)
    along = (positions - positions[0]) @ normal
    order = np.argsort(along, kind="stable")
    along, positions = along[order], positions[order]
    steps = np.diff(along)
    if steps.min() <= 1e-3:
        raise InputError(f"{folder}: two slices of the series lie at the same position "
                         f"({along[np.argmin(steps)]:.2f} mm along the normal); is a series duplicated?")
    if steps.max() > MAX_GAP_RATIO * steps.min():
        k = int(np.argmax(steps))
        raise InputError(f"{folder}: slices missing: a gap of {steps[k]:.1f} mm after slice {k + 1} of "
                         f"{len(files)} where the smallest step is {steps.min():.1f} mm")
    shift = np.stack([(positions - positions[0]) @ row, (positions - positions[0]) @ col], axis=1)
    uniform = np.abs(steps - np.median(steps)).max() <= UNIFORM_TOLERANCE * np.median(steps)
    sheared = np.abs(shift).max() > SHEAR_TOLERANCE_MM
    # ITK stacks the files in the order given: slice k of the array is files[k]
    array = sitk.GetArrayFromImage(stacked)[order]
    if uniform and not sheared:
        out = sitk.GetImageFromArray(array)
        out.SetSpacing((stacked.GetSpacing()[0], stacked.GetSpacing()[1], float(np.median(steps))))
        out.SetOrigin(tuple(positions[0]))
        out.SetDirection(tuple(np.stack([row, col, normal], axis=1).ravel()))
        return out
    return _resampled(array, positions[0], row, col, normal, along, shift,
                      stacked.GetSpacing()[:2], folder, steps, sheared, uniform)


def _resampled(array: np.ndarray, first: np.ndarray, row: np.ndarray, col: np.ndarray, normal: np.ndarray,
               along: np.ndarray, shift: np.ndarray, pixel_mm, folder: Path, steps: np.ndarray,
               sheared: bool, uniform: bool) -> sitk.Image:
    """*array* (slices at *along* mm, each shifted in-plane by *shift* mm) on an orthogonal grid."""
    sx, sy = (float(s) for s in pixel_mm)
    dz = float(steps.min())
    n_slices, n_rows, n_cols = array.shape
    lo = shift.min(axis=0)
    hi = shift.max(axis=0) + np.array([(n_cols - 1) * sx, (n_rows - 1) * sy])
    size = (int(np.floor((hi[0] - lo[0]) / sx + 1e-6)) + 1, int(np.floor((hi[1] - lo[1]) / sy + 1e-6)) + 1,
            int(np.floor(along[-1] / dz + 1e-6)) + 1)
    u = lo[0] + sx * np.arange(size[0])
    v = lo[1] + sy * np.arange(size[1])
    w = dz * np.arange(size[2])
    s = np.interp(w, along, np.arange(n_slices))              # fractional source slice of each plane
    off_u = np.interp(s, np.arange(n_slices), shift[:, 0])
    off_v = np.interp(s, np.arange(n_slices), shift[:, 1])
    background = float(array.min())
    out = np.empty((size[2], size[1], size[0]), np.float32)
    source = array.astype(np.float32)
    for k in range(size[2]):
        jj, ii = np.meshgrid((v - off_v[k]) / sy, (u - off_u[k]) / sx, indexing="ij")
        out[k] = ndi.map_coordinates(source, [np.full(jj.shape, s[k]), jj, ii], order=1, cval=background)
    image = sitk.GetImageFromArray(out)
    image.SetSpacing((sx, sy, dz))
    image.SetOrigin(tuple(first + lo[0] * row + lo[1] * col))
    image.SetDirection(tuple(np.stack([row, col, normal], axis=1).ravel()))
    what = []
    if sheared:
        tilt = np.degrees(np.arctan2(np.linalg.norm(shift[-1] - shift[0]), along[-1]))
        what.append(f"gantry tilt {tilt:.1f} deg corrected")
    if not uniform:
        what.append(f"slice steps {steps.min():.2f}-{steps.max():.2f} mm resampled to {dz:.2f} mm")
    warnings.warn(f"{folder}: {'; '.join(what)}", DicomGeometryWarning, stacklevel=3)
    return image
