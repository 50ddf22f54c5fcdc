"""Multi-station stitching: overlapping volumes of one sequence blended into a single volume.

A spine (or whole-body) exam is acquired as stations: the table moves between them, so each
station is a separate volume overlapping its neighbours by a few centimetres (Hsu et al.
2015, Figure 7: brain, cervical-thoracic, thoracic-lumbar and lumbar-sacral T2). The table
position written in the headers is only good to a few millimetres. Each station is
therefore registered to its already placed neighbour by a translation (optionally rigid)
that maximises the normalized correlation inside their overlap, its gain is matched to the
neighbour there, and all are blended on one grid with weights that ramp linearly across
each overlap (feathering), so that no seam shows.

References
----------
Hsu, C.-Y., et al. (2015). Medical image processing for fully integrated subject specific
whole brain mesh generation. Technologies 3(2), 126-141. https://doi.org/10.3390/technologies3020126

Szeliski, R. (2006). Image alignment and stitching: a tutorial. Foundations and Trends in
Computer Graphics and Vision 2(1), 1-104 (section 6.3, feathering). https://doi.org/10.1561/0600000009
"""

from typing import List, Optional, Sequence, Tuple

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.imageio import validate_image
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.registration.rigid import fields_of_view_overlap

#: fraction of the overlap voxels the metric samples, and its seed (same input, same output)
SAMPLING, SAMPLING_SEED = 0.25, 20150515
#: fewer overlapping voxels than this cannot place a station
MIN_OVERLAP_VOXELS = 2000


def _centre(image: sitk.Image) -> np.ndarray:
    return np.array(image.TransformContinuousIndexToPhysicalPoint([(s - 1) / 2.0 for s in image.GetSize()]))


def _overlap_mask(fixed: sitk.Image, moving: sitk.Image,
                  transform: Optional[sitk.Transform] = None) -> sitk.Image:
    """Fixed voxels that *transform* maps inside the moving field of view, with signal (0/1)."""
    ones = sitk.Image(moving.GetSize(), sitk.sitkUInt8) + 1
    ones.CopyInformation(moving)
    inside = sitk.Resample(ones, fixed, transform or sitk.Transform(), sitk.sitkNearestNeighbor, 0,
                           sitk.sitkUInt8)
    # one voxel in from the moving edge: interpolation there mixes in the outside
    inside = sitk.BinaryErode(inside, [1, 1, 1])
    signal = sitk.Cast(sitk.OtsuThreshold(fixed, 0, 1, 128), sitk.sitkUInt8)
    return sitk.And(inside, signal)


def align_neighbour(fixed: sitk.Image, moving: sitk.Image, *, rigid: bool = False,
                    progress: Optional[Progress] = None) -> sitk.Transform:
    """Translation (or rigid) transform fixed -> moving points that best overlaps two stations.

    Parameters
    ----------
    fixed : the already placed station.
    moving : its neighbour, in its own (header) coordinates.
    rigid : also estimate a rotation (Euler 3D about the overlap centre).

    Returns
    -------
    sitk.TranslationTransform or sitk.Euler3DTransform (ITK resampling convention, mm).

    Raises
    ------
    InputError : the two stations do not overlap enough to compare them.
    """
    mask = _overlap_mask(fixed, moving)
    n = int(sitk.GetArrayViewFromImage(mask).sum())
    if n < MIN_OVERLAP_VOXELS:
        raise InputError(f"stations do not overlap enough to align them ({n} voxels with signal in "
                         f"common, {MIN_OVERLAP_VOXELS} needed)")
    # compare only inside the overlap: crop the fixed station to the mask's bounding box
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(mask)
    x, y, z, sx, sy, sz = stats.GetBoundingBox(1)
    fixed = sitk.RegionOfInterest(fixed, [sx, sy, sz], [x, y, z])
    mask = sitk.RegionOfInterest(mask, [sx, sy, sz], [x, y, z])
    r = sitk.ImageRegistrationMethod()
    r.SetMetricAsCorrelation()          # same sequence: normalized correlation, gain-free
    r.SetMetricFixedMask(mask)
    r.SetMetricSamplingStrategy(r.RANDOM)
    r.SetMetricSamplingPercentage(SAMPLING, SAMPLING_SEED)
    r.SetInterpolator(sitk.sitkLinear)
    r.SetShrinkFactorsPerLevel([2, 1])
    r.SetSmoothingSigmasPerLevel([1.5, 0.0])
    r.SmoothingSigmasAreSpecifiedInPhysicalUnitsOn()
    if rigid:
        t = sitk.Euler3DTransform()
        arr = sitk.GetArrayViewFromImage(mask)
        idx = np.argwhere(arr).mean(0)[::-1]
        t.SetCenter(fixed.TransformContinuousIndexToPhysicalPoint(idx.tolist()))
    else:
        t = sitk.TranslationTransform(3)
    r.SetInitialTransform(t, inPlace=False)
    r.SetOptimizerAsRegularStepGradientDescent(learningRate=2.0, minStep=1e-3, numberOfIterations=200,
                                               relaxationFactor=0.6, gradientMagnitudeTolerance=1e-10)
    r.SetOptimizerScalesFromPhysicalShift()
    if progress is not None:
        r.AddCommand(sitk.sitkIterationEvent, lambda: progress.cancelled and r.StopRegistration())
    out = r.Execute(fixed, moving)
    if out.GetName() == "CompositeTransform":
        c = sitk.CompositeTransform(out)
        out = c.GetNthTransform(c.GetNumberOfTransforms() - 1)
    return sitk.Euler3DTransform(out) if rigid else sitk.TranslationTransform(out)


def _stitch_axis(image: sitk.Image, towards: np.ndarray) -> int:
    """The index axis of *image* most aligned with the physical vector *towards*."""
    d = np.array(image.GetDirection()).reshape(3, 3)
    return int(np.argmax(np.abs(d.T @ towards)))


def _ramp_weights(image: sitk.Image, axis: int) -> sitk.Image:
    """Distance (mm) from each voxel to the nearer end face of the station along *axis*.

    Zero on the end voxels (a tiny floor keeps a lone station visible there), so resampled
    values that mix in the outside of the field of view get no weight in an overlap.
    """
    n = image.GetSize()[axis]
    j = np.arange(n, dtype=np.float32)
    ramp = np.minimum(j, n - 1 - j) * image.GetSpacing()[axis] + 1e-3
    shape = [1, 1, 1]
    shape[2 - axis] = n                 # numpy order is z, y, x
    w = np.broadcast_to(ramp.reshape(shape), sitk.GetArrayViewFromImage(image).shape)
    out = sitk.GetImageFromArray(np.ascontiguousarray(w, dtype=np.float32))
    out.CopyInformation(image)
    return out


def _output_grid(stations: Sequence[sitk.Image], to_station: Sequence[sitk.Transform]) -> sitk.Image:
    """A grid with the first station's direction and spacing that covers every station."""
    ref = stations[0]
    d = np.array(ref.GetDirection()).reshape(3, 3)
    sp = np.array(ref.GetSpacing())
    pts = []
    for img, t in zip(stations, to_station):
        inv = t.GetInverse()
        size = img.GetSize()
        for c in np.ndindex(2, 2, 2):
            p = img.TransformContinuousIndexToPhysicalPoint([c[i] * (size[i] - 1) for i in range(3)])
            pts.append(inv.TransformPoint(p))
    # continuous index of every corner in the first station's grid
    idx = (np.array(pts) - np.array(ref.GetOrigin())) @ d / sp
    lo = np.floor(idx.min(0) + 1e-6)
    hi = np.ceil(idx.max(0) - 1e-6)
    grid = sitk.Image([int(v) for v in hi - lo + 1], sitk.sitkFloat32)
    grid.SetSpacing(sp.tolist())
    grid.SetDirection(ref.GetDirection())
    grid.SetOrigin((np.array(ref.GetOrigin()) + d @ (lo * sp)).tolist())
    return grid


def stitch_stations(stations: List[sitk.Image], *, rigid: bool = False, match_intensity: bool = True,
                    progress: Optional[Progress] = None) -> Tuple[sitk.Image, List[np.ndarray]]:
    """Align overlapping stations to their neighbours and blend them into one volume.

    Parameters
    ----------
    stations : 3D volumes of one sequence, in acquisition order (each overlaps the next).
    rigid : estimate a rotation as well as a translation per station (patient motion).
    match_intensity : scale each station so that its mean in the overlap matches the
        placed neighbour's (receive-coil gain differs between stations).
    progress : Progress reporter.

    Returns
    -------
    (stitched, offsets) : the volume on a grid with the first station's direction and
        spacing_mm that covers all stations (0 where none reaches), float32; and per
        station the correction (mm, LPS) added to its header position to put it in place:
        ``offsets[0]`` is zero (the first station is the reference); for ``rigid`` it is the
        displacement of the station centre.

    Raises
    ------
    InputError : fewer than two stations, a 2D or constant station, or a station that does
        not overlap its neighbour.
    """
    progress = progress or silent()
    if len(stations) < 2:
        raise InputError(f"stitching needs at least two stations, got {len(stations)}")
    stations = [validate_image(s, f"station {k + 1}") for k, s in enumerate(stations)]
    for k in range(1, len(stations)):
        if not fields_of_view_overlap(stations[k - 1], stations[k]):
            raise InputError(f"station {k + 1} does not overlap station {k}: give them in acquisition order")

    # --- place each station on its placed neighbour: to_station[k] maps stitched points
    # (the first station's frame) to station k's header points
    to_station: List[sitk.Transform] = [sitk.TranslationTransform(3)]
    gains = [1.0]
    placed = [stations[0]]
    for k in range(1, len(stations)):
        # placed[k - 1] lives in the stitched frame, so this maps stitched -> station k
        pair = align_neighbour(placed[k - 1], stations[k], rigid=rigid, progress=progress)
        to_station.append(pair)
        if match_intensity:
            on_prev = sitk.Resample(stations[k], placed[k - 1], pair, sitk.sitkLinear, 0.0, sitk.sitkFloat32)
            m = sitk.GetArrayFromImage(_overlap_mask(placed[k - 1], stations[k], pair)) > 0
            a = sitk.GetArrayViewFromImage(placed[k - 1])[m]
            b = sitk.GetArrayViewFromImage(on_prev)[m]
            ratio = float(a.mean()) / float(b.mean()) if b.size and b.mean() > 0 and a.mean() > 0 else 1.0
            gains.append(gains[k - 1] * ratio)
        else:
            gains.append(1.0)
        placed.append(_placed(stations[k], pair))
        progress(0.7 * k / (len(stations) - 1), f"station {k + 1} placed")

    # --- blend: linear ramps across each overlap (feathering)
    grid = _output_grid(stations, to_station)
    total = np.zeros(sitk.GetArrayViewFromImage(grid).shape, np.float64)
    weight = np.zeros_like(total)
    centres = [_centre(s) for s in stations]
    for k, (img, t) in enumerate(zip(stations, to_station)):
        towards = centres[k + 1 if k + 1 < len(stations) else k - 1] - centres[k]
        w = _ramp_weights(img, _stitch_axis(img, towards))
        wk = sitk.GetArrayFromImage(sitk.Resample(w, grid, t, sitk.sitkLinear, 0.0, sitk.sitkFloat32))
        vk = sitk.GetArrayFromImage(sitk.Resample(img, grid, t, sitk.sitkLinear, 0.0, sitk.sitkFloat32))
        total += wk * vk * gains[k]
        weight += wk
        progress(0.7 + 0.3 * (k + 1) / len(stations), f"station {k + 1} blended")
    out = np.where(weight > 0, total / np.maximum(weight, 1e-12), 0.0).astype(np.float32)
    stitched = sitk.GetImageFromArray(out)
    stitched.CopyInformation(grid)
    offsets = []
    for c, t in zip(centres, to_station):
        offsets.append(np.array(t.GetInverse().TransformPoint(c.tolist())) - c)
    return stitched, offsets


def _placed(station: sitk.Image, to_station: sitk.Transform) -> sitk.Image:
    """*station* resampled through *to_station* onto its own grid moved into the stitched frame."""
    inv = to_station.GetInverse()
    c = _centre(station)
    shift = np.array(inv.TransformPoint(c.tolist())) - c
    grid = sitk.Image(station.GetSize(), sitk.sitkFloat32)
    grid.SetSpacing(station.GetSpacing())
    grid.SetDirection(station.GetDirection())
    grid.SetOrigin((np.array(station.GetOrigin()) + shift).tolist())
    return sitk.Resample(station, grid, to_station, sitk.sitkLinear, 0.0, sitk.sitkFloat32)
