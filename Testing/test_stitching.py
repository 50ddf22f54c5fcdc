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
