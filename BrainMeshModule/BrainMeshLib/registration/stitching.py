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

import json
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.imageio import read_image, validate_image, write_image
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.registration.rigid import fields_of_view_overlap

#: fraction of the overlap voxels the metric samples, and its seed (same input, same output)
SAMPLING, SAMPLING_SEED = 0.25, 20150515
#: fewer overlapping voxels than this cannot place a station
MIN_OVERLAP_VOXELS = 2000
#: below this normalized correlation in the overlap two stations are not one sequence
MIN_OVERLAP_NCC = 0.5
#: a gain ratio between neighbours beyond this is not a coil gain but another sequence
MAX_GAIN_RATIO = 3.0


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


@dataclass
class Stitched:
    """The stitched volume and, per station, how it was put in place.

    image : float32, on a grid with the first station's direction and spacing (mm) covering
        every station (0 where none reaches), intensities on the first station's scale.
    offsets_mm : per station the correction (mm, LPS) added to its header position
        (zero for the first; for ``rigid`` the displacement of the station centre).
    gains : per station the factor its intensities were multiplied by (1 for the first).
    overlap_ncc : per station the normalized correlation with its placed neighbour inside
        their overlap after alignment (None for the first).
    """
    image: sitk.Image
    offsets_mm: List[np.ndarray]
    gains: List[float]
    overlap_ncc: List[Optional[float]]


def check_one_sequence(stations: Sequence[sitk.Image]) -> None:
    """Refuse stations that cannot be of one multi-station series (InputError, one line).

    The rule: every station has the first one's voxel size (within 1 %) and orientation
    (direction cosines within 1e-3); overlap and intensities are checked while stitching
    (:data:`MIN_OVERLAP_NCC`, :data:`MAX_GAIN_RATIO`).
    """
    ref = stations[0]
    sp0, d0 = np.array(ref.GetSpacing()), np.array(ref.GetDirection())
    for k, s in enumerate(stations[1:], start=2):
        sp = np.array(s.GetSpacing())
        if np.any(np.abs(sp - sp0) > 0.01 * sp0):
            raise InputError(f"station {k} has voxels of {tuple(np.round(sp, 3))} mm, station 1 of "
                             f"{tuple(np.round(sp0, 3))} mm: stations of one sequence share their voxel size")
        if np.max(np.abs(np.array(s.GetDirection()) - d0)) > 1e-3:
            raise InputError(f"station {k} is oriented differently from station 1: stations of one "
                             "sequence share their orientation")


def stitch(stations: List[sitk.Image], *, rigid: bool = False, match_intensity: bool = True,
           progress: Optional[Progress] = None) -> Stitched:
    """Align overlapping stations to their neighbours, match their gains and blend them.

    Parameters
    ----------
    stations : 3D volumes of one sequence, in acquisition order (each overlaps the next).
    rigid : estimate a rotation as well as a translation per station (patient motion).
    match_intensity : scale each station so that its mean in the overlap matches the
        placed neighbour's (receive-coil gain differs between stations).
    progress : Progress reporter.

    Returns
    -------
    :class:`Stitched`.

    Raises
    ------
    InputError : fewer than two stations, a 2D or constant station, stations of different
        voxel size or orientation, a station that does not overlap its neighbour, or whose
        overlap does not look like the same sequence (normalized correlation below
        :data:`MIN_OVERLAP_NCC`, or a gain ratio beyond :data:`MAX_GAIN_RATIO`).
    """
    progress = progress or silent()
    if len(stations) < 2:
        raise InputError(f"stitching needs at least two stations, got {len(stations)}")
    stations = [validate_image(s, f"station {k + 1}") for k, s in enumerate(stations)]
    check_one_sequence(stations)
    for k in range(1, len(stations)):
        if not fields_of_view_overlap(stations[k - 1], stations[k]):
            raise InputError(f"station {k + 1} does not overlap station {k}: give them in acquisition order")

    # --- place each station on its placed neighbour: to_station[k] maps stitched points
    # (the first station's frame) to station k's header points
    to_station: List[sitk.Transform] = [sitk.TranslationTransform(3)]
    gains = [1.0]
    nccs: List[Optional[float]] = [None]
    placed = [stations[0]]
    for k in range(1, len(stations)):
        # placed[k - 1] lives in the stitched frame, so this maps stitched -> station k
        try:
            pair = align_neighbour(placed[k - 1], stations[k], rigid=rigid, progress=progress)
        except InputError as exc:
            raise InputError(f"station {k + 1}: {exc}") from None
        to_station.append(pair)
        on_prev = sitk.Resample(stations[k], placed[k - 1], pair, sitk.sitkLinear, 0.0, sitk.sitkFloat32)
        m = sitk.GetArrayFromImage(_overlap_mask(placed[k - 1], stations[k], pair)) > 0
        a = sitk.GetArrayViewFromImage(placed[k - 1])[m].astype(np.float64)
        b = sitk.GetArrayViewFromImage(on_prev)[m].astype(np.float64)
        ncc = float(np.corrcoef(a, b)[0, 1]) if a.size > 2 and a.std() > 0 and b.std() > 0 else 0.0
        if not ncc >= MIN_OVERLAP_NCC:
            raise InputError(f"station {k + 1} does not match station {k} in their overlap (normalized "
                             f"correlation {ncc:.2f}, {MIN_OVERLAP_NCC} needed): not the same sequence?")
        ratio = float(a.mean()) / float(b.mean()) if b.size and b.mean() > 0 and a.mean() > 0 else 1.0
        if not 1.0 / MAX_GAIN_RATIO <= ratio <= MAX_GAIN_RATIO:
            raise InputError(f"station {k + 1} is {1 / ratio:.2f} times as bright as station {k} in their "
                             f"overlap (at most {MAX_GAIN_RATIO} for one sequence)")
        gains.append(gains[k - 1] * ratio if match_intensity else 1.0)
        nccs.append(ncc)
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
    return Stitched(stitched, offsets, gains, nccs)


def stitch_stations(stations: List[sitk.Image], *, rigid: bool = False, match_intensity: bool = True,
                    progress: Optional[Progress] = None) -> Tuple[sitk.Image, List[np.ndarray]]:
    """(stitched image, per-station offsets mm): :func:`stitch` without gains and metrics."""
    r = stitch(stations, rigid=rigid, match_intensity=match_intensity, progress=progress)
    return r.image, r.offsets_mm


def sidecar_path(out) -> Path:
    """OUT's sidecar: OUT with .json in place of its image extension (.nii.gz, .nii, .nrrd, ...)."""
    out = Path(out)
    name = out.name
    for ext in (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd"):
        if name.lower().endswith(ext):
            return out.with_name(name[:-len(ext)] + ".json")
    return out.with_name(out.stem + ".json")


def sidecar(result: Stitched, names: Sequence[str], rigid: bool) -> dict:
    """The content of OUT's sidecar .json (corrections in mm, LPS; gains; overlap metric)."""
    return {
        "coordinates": "LPS millimetres; correction = where the station was put minus its header position",
        "reference": "station 1 (its header position and intensity scale)",
        "rigid": bool(rigid),
        "overlap_metric": "normalized correlation with the placed neighbour inside their overlap",
        "stations": [{"station": k + 1, "file": str(n),
                      "correction_mm": [round(float(v), 4) for v in off],
                      "correction_norm_mm": round(float(np.linalg.norm(off)), 4),
                      "gain": round(float(g), 6),
                      "overlap_ncc": None if c is None else round(float(c), 4)}
                     for k, (n, off, g, c) in enumerate(zip(names, result.offsets_mm, result.gains,
                                                            result.overlap_ncc))],
    }


def stitch_files(paths: Sequence, out, *, rigid: bool = False, progress: Optional[Progress] = None) -> Stitched:
    """Read station files, stitch them, write OUT and its sidecar .json (both atomically).

    Nothing is written when the stations are refused (InputError).
    """
    out = Path(out)
    resolved = {Path(p).resolve() for p in paths}
    if out.resolve() in resolved or sidecar_path(out).resolve() in resolved:
        raise InputError(f"--out {out}: is one of the stations; choose another output")
    if out.exists() and out.is_dir():
        raise InputError(f"--out {out}: is a folder; give an image file name (e.g. stitched.nii.gz)")
    stations = [read_image(p, what=f"station {k + 1}") for k, p in enumerate(paths)]
    result = stitch(stations, rigid=rigid, progress=progress)
    write_image(result.image, out)
    write_text(sidecar_path(out), json.dumps(sidecar(result, [str(p) for p in paths], rigid), indent=2) + "\n")
    return result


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
