"""Multi-scale vesselness: bright tubes of every radius light up, flat tissue does not."""

import numpy as np
import pytest
import SimpleITK as sitk


def _tubes_image(spacing=(0.5, 0.5, 0.5), radii_mm=(0.6, 1.5, 3.0), noise=0.02, seed=0):
    """Straight bright tubes along z (radius in mm) in a dim, noisy background, blurred a voxel."""
    shape = (60, 80, 140)                       # z, y, x
    z, y, x = np.mgrid[:shape[0], :shape[1], :shape[2]].astype(float)
    x, y = x * spacing[0], y * spacing[1]
    img = np.full(shape, 0.2)
    centres = []
    for k, r in enumerate(radii_mm):
        cx, cy = 12.0 + 22.0 * k, 20.0
        img[(x - cx) ** 2 + (y - cy) ** 2 <= r ** 2] = 1.0
        centres.append((cx, cy, r))
    im = sitk.GetImageFromArray(img.astype(np.float32))
    im.SetSpacing(spacing)
    im = sitk.SmoothingRecursiveGaussian(im, 0.5 * spacing[0])
    rng = np.random.default_rng(seed)
    arr = sitk.GetArrayFromImage(im) + rng.normal(0, noise, shape).astype(np.float32)
    out = sitk.GetImageFromArray(arr)
    out.SetSpacing(spacing)
    return out, centres


@pytest.fixture(scope="module")
def tubes():
    from BrainMeshLib.vessels.vesselness import vesselness
    im, centres = _tubes_image()
    return im, centres, vesselness(im, method="frangi"), vesselness(im, method="sato")


@pytest.mark.parametrize("method", [2, 3])
def test_every_tube_radius_lights_up_on_its_axis(tubes, method):
    """Vessels from 0.6 to 3 mm radius must all reach the seeds: scales are normalised."""
    im, centres, *ves = tubes
    v = sitk.GetArrayViewFromImage(ves[method - 2])
    for cx, cy, r in centres:
        i, j = int(round(cx / 0.5)), int(round(cy / 0.5))
        axis = v[10:-10, j, i]
        assert np.median(axis) >= 0.2, f"tube of radius {r} mm: median vesselness {np.median(axis):.2f} on its axis"


@pytest.mark.parametrize("method", [2, 3])
def test_flat_tissue_stays_dark(tubes, method):
    """Background (noise on flat tissue) must not look tubular, or it seeds false vessels."""
    im, centres, *ves = tubes
    v = sitk.GetArrayViewFromImage(ves[method - 2])
    bg = v[:, 55:, :]                           # y > 27 mm: far from every tube
    assert np.percentile(bg, 99) < 0.05, f"99th percentile of background vesselness {np.percentile(bg, 99):.3f}"


def test_the_vesselness_agrees_with_scikit_image_frangi(tubes):
    """Our candidate-voxel Frangi must find the same tubes as the reference implementation."""
    from BrainMeshLib.vessels.vesselness import skimage_frangi
    im, centres, ours, _ = tubes
    ref = skimage_frangi(im)
    a = sitk.GetArrayViewFromImage(ours) > 0.2
    b = sitk.GetArrayViewFromImage(ref) > 0.2 * float(sitk.GetArrayViewFromImage(ref).max())
    dice = 2 * np.count_nonzero(a & b) / max(1, np.count_nonzero(a) + np.count_nonzero(b))
    assert dice >= 0.6, f"Dice {dice:.2f} between our vesselness and skimage.filters.frangi (thresholded)"


def test_scales_cover_the_requested_radii_in_mm():
    """Scales are physical: 0.3 to 3 mm radius whatever the voxel size."""
    from BrainMeshLib.vessels.vesselness import scales_mm
    s = scales_mm(0.3, 3.0, 5, spacing_mm=(0.5, 0.5, 0.8))
    assert s.min() >= 0.25 - 1e-9 and abs(s.max() - 3.0 / np.sqrt(2)) < 1e-3, f"scales {s} mm"
