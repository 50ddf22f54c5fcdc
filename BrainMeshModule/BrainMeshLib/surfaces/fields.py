"""Implicit fields of the compartments on the label grid and the contouring grid.

The tissue map (vessel voxels given to the tissue around them), the cleaning of a binary
mask, its smoothed signed distance (mm, negative inside), the thickening of thin parts, the
sampling of a label-grid field at the nodes of the one contouring grid of all surfaces
(:func:`to_contour_grid`) and the cropping of a field to another box (:func:`crop`). Fields
here are numpy arrays (z, y, x); no surface is made.
"""

import math
from typing import Sequence, Tuple

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi

from BrainMeshLib.surfaces.tree import TISSUE_LABELS, VESSEL_LABELS


def tissue_map(labels: np.ndarray, spacing_zyx: Sequence[float]) -> np.ndarray:
    """The label array with vessel voxels given the nearest tissue label (1..8).

    Vessels run through every compartment; for the nested compartment surfaces and the head
    mesh their voxels belong to the tissue they pass through.
    """
    vessel = np.isin(labels, VESSEL_LABELS)
    if not vessel.any():
        return labels
    tissue = np.isin(labels, TISSUE_LABELS)
    if not tissue.any():
        out = labels.copy()
        out[vessel] = 0
        return out
    _, idx = ndi.distance_transform_edt(~tissue, sampling=spacing_zyx, return_indices=True)
    out = labels.copy()
    out[vessel] = labels[tuple(i[vessel] for i in idx)]
    return out


def clean_mask(mask: np.ndarray, spacing_zyx: Sequence[float], *, min_part_mm3: float = 30.0,
               min_cavity_mm3: float = 30.0) -> np.ndarray:
    """Drop specks and fill small cavities of a binary mask.

    Parameters
    ----------
    mask : bool array (z, y, x).
    spacing_zyx : voxel size in mm, array order.
    min_part_mm3 : pieces smaller than this are dropped (the largest piece always stays).
    min_cavity_mm3 : enclosed background pockets smaller than this are filled.
    """
    voxel_mm3 = float(np.prod(spacing_zyx))
    lab, n = ndi.label(mask, structure=np.ones((3, 3, 3)))   # 26-connected pieces
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        keep = sizes * voxel_mm3 >= min_part_mm3
        keep[int(np.argmax(sizes))] = True
        keep[0] = False
        mask = keep[lab]
    # cavities: background components that do not touch the array border
    bg, n = ndi.label(~mask)
    if n > 1:
        sizes = np.bincount(bg.ravel())
        border = np.unique(np.concatenate([bg[0].ravel(), bg[-1].ravel(), bg[:, 0].ravel(),
                                           bg[:, -1].ravel(), bg[:, :, 0].ravel(), bg[:, :, -1].ravel()]))
        small = sizes * voxel_mm3 < min_cavity_mm3
        small[border] = False
        small[0] = False
        mask = mask | small[bg]
    return mask


def implicit_field(mask: np.ndarray, spacing_zyx: Sequence[float], sigma_mm: float) -> np.ndarray:
    """Signed distance (mm, negative inside) to the voxel faces of a mask, smoothed at sigma_mm.

    Two Maurer distance maps (SimpleITK, physical units), of the mask and of its complement,
    averaged so that the zero level lies on the voxel faces between inside and outside
    (a single map would put it on the centres of the border voxels, half a voxel inward);
    a Gaussian of scale sigma_mm then removes the staircase. The field keeps unit slope far
    from the boundary, so gaps add up along a chain of nested surfaces.
    """
    img = sitk.GetImageFromArray(mask.astype(np.uint8))
    img.SetSpacing(tuple(float(s) for s in spacing_zyx[::-1]))
    kw = dict(insideIsPositive=False, squaredDistance=False, useImageSpacing=True)
    d_in = sitk.SignedMaurerDistanceMap(img, **kw)
    d_out = sitk.SignedMaurerDistanceMap(sitk.InvertIntensity(img, 1), **kw)
    phi = sitk.SmoothingRecursiveGaussian(0.5 * (d_in - d_out), float(sigma_mm))
    return sitk.GetArrayFromImage(phi).astype(np.float32)


def thicken_thin_parts(phi: np.ndarray, spacing_zyx: Sequence[float], half_mm: float) -> np.ndarray:
    """The field with every part thinner than ``2 * half_mm`` (mm) thickened to that.

    ``depth`` is the largest depth inside (-phi, mm) within ``2 * half_mm`` plus a voxel of
    each point (a grey dilation over a box): below *half_mm* the point is in or next to a
    thin part (a one-voxel blade of white matter, a slit ventricle), and the field is lowered
    there by the missing depth, so that the part becomes ``2 * half_mm`` thick. Parts as deep
    as *half_mm* and their surroundings keep their field; far from every part the field is
    lowered by *half_mm* (it stays positive there). A contouring grid coarser than a part
    cuts it into slivers and holes (on the 1 mm phantom, contoured at 1.5 mm, 7 % of the
    white-matter surface lay on blades under 0.5 mm thick: 96 % of its triangles under 14.5
    degrees and 75 % of its edges under 0.5 mm were there).
    """
    if half_mm <= 0:
        return phi
    spacing_zyx = np.asarray(spacing_zyx, dtype=float)
    size = [2 * int(math.ceil((2 * half_mm + float(s)) / float(s))) + 1 for s in spacing_zyx]
    depth = ndi.maximum_filter(-phi, size=size, mode="nearest")
    return (phi - np.clip(half_mm - depth, 0.0, half_mm)).astype(np.float32)


def to_contour_grid(phi: np.ndarray, box: Tuple[slice, ...], steps: np.ndarray):
    """A field of the (padded) label grid box sampled (trilinear) at the contour-grid nodes in it.

    The contour grid is one grid for all surfaces (node k at fine index k * step), so that
    every nesting inequality imposed on it holds on the grid the surfaces are extracted from.
    Returns (values, box in contour-grid indices).
    """
    if np.all(steps == 1):
        return phi, box
    lo = [int(math.ceil(b.start / s - 1e-9)) for b, s in zip(box, steps)]
    hi = [int(math.floor((b.stop - 1) / s + 1e-9)) + 1 for b, s in zip(box, steps)]
    axes = [k * s - b.start for k0, k1, s, b in zip(lo, hi, steps, box) for k in [np.arange(k0, k1)]]
    grid = np.meshgrid(*axes, indexing="ij")
    values = ndi.map_coordinates(phi, grid, order=1, mode="nearest").astype(np.float32)
    return values, tuple(slice(a, b) for a, b in zip(lo, hi))


def crop(field: np.ndarray, box: Tuple[slice, ...], target: Tuple[slice, ...], fill: float) -> np.ndarray:
    """*field* (defined on *box* of the padded grid) sampled on *target*; *fill* outside box."""
    shape = tuple(t.stop - t.start for t in target)
    out = np.full(shape, fill, dtype=np.float32)
    src, dst = [], []
    for b, t in zip(box, target):
        lo, hi = max(b.start, t.start), min(b.stop, t.stop)
        if hi <= lo:
            return out
        src.append(slice(lo - b.start, hi - b.start))
        dst.append(slice(lo - t.start, hi - t.start))
    out[tuple(dst)] = field[tuple(src)]
    return out
