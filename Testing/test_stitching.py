"""Multi-station stitching (BrainMeshLib.registration.stitching): stations cut from a real T2 come back.

A spine exam arrives as overlapping stations whose header positions are off by a few mm;
the stitched volume is what the CSF segmentation of the spinal canal runs on, so a station
left misplaced by a voxel or a visible seam would show as a step in the canal.
"""

import numpy as np
import pytest
import SimpleITK as sitk

from conftest import real_data
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.registration.stitching import stitch_stations

#: first slice and length (slices) of each station along the image's third axis
STATION_STARTS, STATION_SLICES = (0, 30, 60, 90), 50
HEADER_ERROR_MM = 3.0
NOISE_FRACTION = 0.03


@pytest.fixture(scope="module")
def cut():
    """The stroke T2 cut into 4 stations overlapping by 20 slices, each with its own noise
    (separate acquisitions) and its header origin off by up to +-3 mm per axis."""
    src = sitk.ReadImage(str(real_data("stroke_mit", "T2.nii.gz")), sitk.sitkFloat32)
    arr = sitk.GetArrayViewFromImage(src)
    sigma = NOISE_FRACTION * float(np.median(arr[arr > 0]))
    rng = np.random.default_rng(7)
    errors = [rng.uniform(-HEADER_ERROR_MM, HEADER_ERROR_MM, 3) for _ in STATION_STARTS]
    stations = []
    for start, err in zip(STATION_STARTS, errors):
        part = src[:, :, start:start + STATION_SLICES]
        noisy = sitk.GetArrayFromImage(part) + rng.normal(0, sigma, part.GetSize()[::-1]).astype(np.float32)
        station = sitk.GetImageFromArray(noisy)
        station.CopyInformation(part)
        station.SetOrigin((np.array(part.GetOrigin()) + err).tolist())
        stations.append(station)
    return src, stations, errors, sigma


@pytest.fixture(scope="module")
def stitched(cut):
    src, stations, errors, sigma = cut
    image, offsets = stitch_stations(stations)
    # the truth in the stitched frame: the first station's header error moves the frame
    truth = sitk.Image(src)
    truth_origin = (np.array(src.GetOrigin()) + errors[0]).tolist()
    truth.SetOrigin(truth_origin)
    truth = sitk.Resample(truth, image, sitk.Transform(), sitk.sitkLinear, 0.0)
    return image, offsets, truth, tuple(truth_origin)


def _source_slice_zero(image, origin_mm) -> int:
    """The slice of the stitched *image* where the source's first slice lies."""
    return int(round(image.TransformPhysicalPointToContinuousIndex(origin_mm)[2]))


@pytest.mark.realdata
def test_every_station_is_put_back_within_half_a_voxel(cut, stitched):
    """Each station must land where it was acquired, relative to the first one, within
    half a voxel, although its header was off by up to 3 mm per axis."""
    src, _, errors, _ = cut
    _, offsets, _, _ = stitched
    half_voxel = 0.5 * min(src.GetSpacing())
    for k, (found, err) in enumerate(zip(offsets, errors)):
        expected = errors[0] - err
        miss = float(np.linalg.norm(np.asarray(found) - expected))
        assert miss <= half_voxel, (f"station {k + 1}: placed {miss:.3f} mm from where it was acquired "
                                    f"(correction {np.round(found, 2)} mm, truth {np.round(expected, 2)} mm)")


@pytest.mark.realdata
def test_the_stitched_volume_covers_every_station_and_shows_no_seam(cut, stitched):
    """Across each station boundary the stitched intensities must not step: the mean
    residual against the original changes across a seam by less than the noise level,
    and nowhere in the overlaps is the residual larger than the noise of one station."""
    src, stations, _, sigma = cut
    image, _, truth, truth_origin = stitched
    assert image.GetSize()[2] >= src.GetSize()[2], "the stitched volume is shorter than the stations together"
    out = sitk.GetArrayViewFromImage(image)
    ref = sitk.GetArrayViewFromImage(truth)
    brain = ref > 0.2 * np.median(ref[ref > 0])
    residual = np.where(brain, out - ref, np.nan)
    slices = [z for z in range(out.shape[0]) if brain[z].sum() > 500]
    mean_res = {z: float(np.nanmean(residual[z])) for z in slices}
    rms_res = {z: float(np.sqrt(np.nanmean(residual[z] ** 2))) for z in slices}
    assert slices, "no brain in the stitched volume"
    # station edges (where one station starts or ends), as slices of the stitched volume
    dz = _source_slice_zero(image, truth_origin)
    edges = [start + dz for start in STATION_STARTS[1:]]
    edges += [start + STATION_SLICES - 1 + dz for start in STATION_STARTS[:-1]]
    checked = 0
    for edge in edges:
        before = [mean_res[z] for z in range(edge - 3, edge) if z in mean_res]
        after = [mean_res[z] for z in range(edge, edge + 3) if z in mean_res]
        if not before or not after:
            continue
        step = abs(np.mean(after) - np.mean(before))
        assert step < sigma, f"intensity step {step:.2f} at the seam near slice {edge} (noise {sigma:.2f})"
        worst = max(rms_res[z] for z in range(edge - 3, edge + 3) if z in rms_res)
        assert worst < 1.2 * sigma, (f"residual {worst:.2f} near the seam at slice {edge} exceeds the "
                                     f"noise of one station ({sigma:.2f})")
        checked += 1
    assert checked >= 4, f"only {checked} seams could be checked"


@pytest.mark.realdata
def test_a_station_with_another_receive_gain_blends_without_a_step(cut):
    """Stations are often received by different coils: a station 30 % brighter must be
    matched to its neighbour so that the seam does not show as a brightness step."""
    src, stations, errors, sigma = cut
    two = [stations[0], sitk.Cast(stations[1] * 1.3, sitk.sitkFloat32)]
    image, offsets = stitch_stations(two)
    truth = sitk.Image(src)
    truth.SetOrigin((np.array(src.GetOrigin()) + errors[0]).tolist())
    ref = sitk.GetArrayFromImage(sitk.Resample(truth, image, sitk.Transform(), sitk.sitkLinear, 0.0))
    out = sitk.GetArrayViewFromImage(image)
    brain = ref > 0.2 * np.median(ref[ref > 0])
    dz = _source_slice_zero(image, truth.GetOrigin())
    far = slice(STATION_STARTS[1] + STATION_SLICES - 10 + dz, STATION_STARTS[1] + STATION_SLICES - 2 + dz)
    bias = float(np.mean(out[far][brain[far]] - ref[far][brain[far]]))
    assert abs(bias) < sigma, f"the brighter station stays {bias:.2f} above the first (noise {sigma:.2f})"


def test_stations_that_do_not_overlap_are_refused():
    """Stations given out of order (or from different exams) cannot be placed: one clear
    InputError rather than a volume with a hole or a wrong join."""
    a = sitk.GaussianSource(sitk.sitkFloat32, [30, 30, 20], [6.0] * 3, [15.0, 15.0, 10.0], 100.0)
    b = sitk.Image(a)
    b.SetOrigin([0.0, 0.0, 200.0])
    with pytest.raises(InputError, match="overlap"):
        stitch_stations([a, b])
    with pytest.raises(InputError, match="two stations"):
        stitch_stations([a])


#: receive gains of the four stations (the range of body-coil/array differences, 0.8-1.3)
GAINS = (1.12, 0.83, 1.27, 0.91)


def _cut_stations(src, starts, length, rng, header_error_mm, noise_fraction):
    """*src* cut along its third axis into stations with their own noise and header error."""
    arr = sitk.GetArrayViewFromImage(src)
    sigma = noise_fraction * float(np.median(arr[arr > 0]))
    errors = [rng.uniform(-header_error_mm, header_error_mm, 3) for _ in starts]
    stations = []
    for start, err in zip(starts, errors):
        part = src[:, :, start:start + length]
        noisy = sitk.GetArrayFromImage(part) + rng.normal(0, sigma, part.GetSize()[::-1]).astype(np.float32)
        station = sitk.GetImageFromArray(noisy)
        station.CopyInformation(part)
        station.SetOrigin((np.array(part.GetOrigin()) + err).tolist())
        stations.append(station)
    return stations, errors


@pytest.fixture(scope="module", params=["stroke_mit/T2.nii.gz", "spm12_mni/avg152T2.nii"])
def with_gains(request):
    """A real T2 cut into 4 overlapping stations, header origins off by up to 3 mm per axis and
    each station multiplied by its receive gain (GAINS); stitched with :func:`stitch`."""
    from BrainMeshLib.registration.stitching import stitch
    src = sitk.ReadImage(str(real_data(*request.param.split("/"))), sitk.sitkFloat32)
    n = src.GetSize()[2]
    length = int(round(0.4 * n))
    starts = [int(round(k * (n - length) / 3)) for k in range(4)]
    stations, errors = _cut_stations(src, starts, length, np.random.default_rng(11), HEADER_ERROR_MM,
                                     NOISE_FRACTION)
    stations = [sitk.Cast(s * g, sitk.sitkFloat32) for s, g in zip(stations, GAINS)]
    return request.param, src, errors, stitch(stations)


@pytest.mark.realdata
def test_offsets_and_gains_of_every_station_are_recovered(with_gains):
    """Stations with header positions off by a few mm and receive gains of 0.8-1.3: each is
    put back within 0.5 mm of where it was acquired and its gain matched within 5 %."""
    name, src, errors, result = with_gains
    for k, (found, err, gain) in enumerate(zip(result.offsets_mm, errors, result.gains)):
        miss = float(np.linalg.norm(np.asarray(found) - (errors[0] - err)))
        assert miss <= 0.5, f"{name} station {k + 1}: placed {miss:.3f} mm from where it was acquired"
        # the stitched scale is the first station's: gain * true gain must equal the first's
        rel = gain * GAINS[k] / GAINS[0]
        assert abs(rel - 1.0) <= 0.05, f"{name} station {k + 1}: gain {gain:.3f} leaves it {rel:.3f} x station 1"
    assert result.overlap_ncc[0] is None and all(c > 0.9 for c in result.overlap_ncc[1:]), result.overlap_ncc


def _blob(origin_z=0.0, spacing=(3.0, 3.0, 3.0), direction=None, invert=False):
    """A small textured volume (a few thousand voxels) to exercise the refusals quickly."""
    rng = np.random.default_rng(3)
    from scipy import ndimage
    arr = ndimage.gaussian_filter(rng.random((40, 30, 30)), 2.0).astype(np.float32) * 1000 + 200
    if invert:
        arr = arr.max() + 200 - arr
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(spacing)
    img.SetOrigin((0.0, 0.0, origin_z))
    if direction is not None:
        img.SetDirection(direction)
    return img


def test_stations_of_another_voxel_size_or_orientation_are_refused():
    """Stations of one series share voxel size and orientation: a station that differs is
    another sequence (or another exam) and is refused before any registration."""
    a = _blob()
    with pytest.raises(InputError, match="voxel size"):
        stitch_stations([a, _blob(60.0, spacing=(3.0, 3.0, 4.0))])
    rot = (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    with pytest.raises(InputError, match="oriented differently"):
        stitch_stations([a, _blob(60.0, direction=rot)])


def test_a_station_that_does_not_look_alike_in_the_overlap_is_refused():
    """A station whose overlap is anticorrelated with its neighbour's (another contrast) must
    not be blended in: the normalized correlation after alignment is below the threshold."""
    a = _blob()
    with pytest.raises(InputError, match="not the same sequence"):
        stitch_stations([a, _blob(60.0, invert=True)])
