"""Vessel segmentation: automatic seeds, fast marching for connectivity, a level set for the wall.

In a TOF-MRA (or an MRV) vessels are the bright tubes. The segmentation runs in three steps:
(1) seeds are the largest, brightest tubular structures (high vesselness and high
intensity, biggest connected pieces); (2) a fast-marching front started at the seeds with a
speed that is high inside tubes (vesselness and lumen intensity) gathers every voxel that
is connected to them through vessel, so that faint branches join their tree and isolated
bright noise does not; (3) a geodesic active contour started from that region moves the
surface to the vessel wall (half-way between lumen and background intensity), with a small
curvature term. The largest connected piece is the tree; the other pieces are reported
with the reason they were dropped.

References
----------
Sethian JA. A fast marching level set method for monotonically advancing fronts.
PNAS 1996;93(4):1591-1595. doi:10.1073/pnas.93.4.1591
Caselles V, Kimmel R, Sapiro G. Geodesic active contours. Int J Comput Vis
1997;22(1):61-79. doi:10.1023/A:1007979827043
Hsu CY, Ghaffari M, Alaraj A, Flannery M, Zhou XJ, Linninger A. Medical image processing for
fully integrated subject specific whole brain mesh generation. Technologies 2015;3(2):126-141.
doi:10.3390/technologies3020126
"""

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.vessels.sinuses import bright_pieces_apart, find_sinuses_in_mra, SinusReport, venous_pieces
from BrainMeshLib.vessels.vesselness import candidate_threshold, vesselness as compute_vesselness



@dataclass
class DroppedComponent:
    """A connected piece left out of the tree, and why."""
    voxels: int
    volume_ml: float
    centroid_lps_mm: tuple
    reason: str


@dataclass
class VesselSegmentation:
    """Result of :func:`segment_vessels` (all images on the grid of the input)."""
    mask: sitk.Image                 #: uint8, 1 = vessel (the connected tree)
    seeds: sitk.Image                #: uint8, 1 = seed voxel
    vesselness: sitk.Image           #: float32 in [0, 1]
    lumen_intensity: float           #: typical intensity inside large vessels
    background_intensity: float      #: typical intensity around the vessels
    wall_intensity: float            #: intensity at which the wall is placed
    wall_map: Optional[sitk.Image] = None   #: wall level per voxel (local half maximum)
    width: float = 1.0               #: intensity scale of the wall transition
    image: Optional[sitk.Image] = None      #: the intensity that was segmented
    dropped: List[DroppedComponent] = field(default_factory=list)

    @property
    def volume_ml(self) -> float:
        return _volume_ml(self.mask)


def _voxel_ml(image: sitk.Image) -> float:
    return float(np.prod(image.GetSpacing())) / 1000.0


def _volume_ml(mask: sitk.Image) -> float:
    return float(np.count_nonzero(sitk.GetArrayViewFromImage(mask))) * _voxel_ml(mask)


def find_seeds(image: sitk.Image, vesselness: sitk.Image, vesselness_min: float = 0.2,
               max_components: int = 12, min_fraction: float = 0.02) -> sitk.Image:
    """Seeds: the largest, brightest tubular structures.

    A voxel qualifies when its vesselness exceeds *vesselness_min* and its intensity is in
    the top part of the bright (candidate) voxels; the qualified voxels are grouped in
    26-connected pieces and the biggest are kept (at most *max_components*, each at least
    *min_fraction* of the biggest).

    Returns
    -------
    sitk.Image uint8, 1 at seed voxels. Raises InputError when nothing tubular is found.
    """
    arr = sitk.GetArrayViewFromImage(image)
    ves = sitk.GetArrayViewFromImage(vesselness)
    thr = candidate_threshold(image)
    bright = arr[arr > thr]
    if bright.size < 20 or float(ves.max()) < vesselness_min:
        raise InputError("no vessels found: the image holds no bright tubular structure")
    hi = float(np.percentile(bright, 50))
    qual = (ves >= vesselness_min) & (arr >= hi)
    q = sitk.GetImageFromArray(qual.astype(np.uint8))
    q.CopyInformation(image)
    cc = sitk.RelabelComponent(sitk.ConnectedComponent(q, True), sortByObjectSize=True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(cc)
    labels = sorted(stats.GetLabels(), key=lambda lab: -stats.GetNumberOfPixels(lab))
    if not labels:
        raise InputError("no vessels found: no voxel is both bright and tubular")
    biggest = stats.GetNumberOfPixels(labels[0])
    # a tree is long: the biggest tubular piece must span more than a few voxels
    if biggest < 30:
        raise InputError("no vessels found: the bright tubular pieces are too small to be vessels "
                         f"(largest {biggest} voxels)")
    keep = [lab for lab in labels[:max_components] if stats.GetNumberOfPixels(lab) >= min_fraction * biggest]
    cc_arr = sitk.GetArrayViewFromImage(cc)
    seeds = np.isin(cc_arr, keep).astype(np.uint8)
    out = sitk.GetImageFromArray(seeds)
    out.CopyInformation(image)
    return out


def wall_levels(image: sitk.Image, seeds: sitk.Image, shell_mm: float = 3.0):
    """(lumen, background, wall) intensities from the seeds and a shell around them.

    lumen is the median intensity of the seed voxels, background the median of a shell
    *shell_mm* thick around the dilated seeds, wall their mean (half maximum).
    """
    arr = sitk.GetArrayViewFromImage(image)
    s = sitk.GetArrayViewFromImage(seeds) > 0
    radius = [max(1, int(round(shell_mm / sp))) for sp in image.GetSpacing()]
    near = sitk.GetArrayFromImage(sitk.BinaryDilate(seeds, radius)) > 0
    # the shell excludes every bright voxel (other vessels) so it samples tissue
    thr = candidate_threshold(image)
    shell = near & ~s & (arr < thr)
    lumen = float(np.median(arr[s]))
    around = arr[shell] if shell.any() else arr[arr < thr]
    background = float(np.median(around))
    return lumen, background, 0.5 * (lumen + background)


def background_noise(image: sitk.Image, seeds: sitk.Image, shell_mm: float = 3.0) -> float:
    """Robust standard deviation (1.4826 MAD) of the tissue in a shell around the seeds."""
    arr = sitk.GetArrayViewFromImage(image)
    s = sitk.GetArrayViewFromImage(seeds) > 0
    radius = [max(1, int(round(shell_mm / sp))) for sp in image.GetSpacing()]
    near = sitk.GetArrayFromImage(sitk.BinaryDilate(seeds, radius)) > 0
    vals = arr[near & ~s & (arr < candidate_threshold(image))]
    if vals.size == 0:
        return 0.0
    return 1.4826 * float(np.median(np.abs(vals - np.median(vals))))


def local_wall_intensity(image: sitk.Image, background: float, floor: float,
                         radius_mm: float = 1.0) -> sitk.Image:
    """Wall level per voxel: half-way between the local lumen maximum and the background.

    Small vessels look dimmer than large ones in a TOF (partial volume, in-flow
    saturation), so one global level would make them too thin or break them. The local
    maximum is a grey-level dilation of the lightly smoothed image by a ball of
    *radius_mm*; the wall is placed at half of it above the background (full width at half
    maximum), never below *floor* (the noise level of the tissue).

    Returns
    -------
    sitk.Image float32 on the grid of *image*.
    """
    smooth = sitk.SmoothingRecursiveGaussian(image, float(min(image.GetSpacing())) * 0.5)
    radius = [max(1, int(round(radius_mm / sp))) for sp in image.GetSpacing()]
    local_max = sitk.GrayscaleDilate(smooth, radius, sitk.sitkBox)  # box: separable, fast
    wall = background + 0.5 * (local_max - background)
    return sitk.Cast(sitk.Maximum(wall, float(floor)), sitk.sitkFloat32)


def speed_image(image: sitk.Image, vesselness: sitk.Image, wall_intensity: sitk.Image,
                width: float, floor: float = 1e-3) -> sitk.Image:
    """Fast-marching speed: high inside vessels, about *floor* elsewhere.

    The speed is the larger of the vesselness and a sigmoid of the intensity around the
    wall level (width *width*): vesselness carries the front along thin tubes, the
    intensity term across bifurcations and wide lumens where vesselness dips.
    """
    ves = sitk.GetArrayViewFromImage(vesselness)
    arr = sitk.GetArrayViewFromImage(image).astype(np.float32)
    wall = sitk.GetArrayViewFromImage(wall_intensity)
    sig = 1.0 / (1.0 + np.exp(-(arr - wall) / max(width, 1e-6)))
    sig[sig < 0.2] = 0.0          # tissue must not carry the front: no leak into the background
    speed = np.maximum(np.maximum(ves, sig.astype(np.float32)), floor).astype(np.float32)
    out = sitk.GetImageFromArray(speed)
    out.CopyInformation(image)
    return out


def fast_marching_region(speed: sitk.Image, seeds: sitk.Image, stop_time: float) -> sitk.Image:
    """Voxels reached from the seeds by a fast-marching front before *stop_time*.

    With speed 1 inside vessels the arrival time is the path length (mm) along vessel;
    leaving a vessel costs 1/floor per mm, so the region stays inside connected vessels.
    """
    idx = np.argwhere(sitk.GetArrayViewFromImage(seeds) > 0)
    # the trial points: a thinned set of seeds is enough (the front spreads inside them)
    step = max(1, len(idx) // 20000)
    trial = [(int(x), int(y), int(z)) for z, y, x in idx[::step]]
    fm = sitk.FastMarchingImageFilter()
    fm.SetTrialPoints(trial)
    fm.SetStoppingValue(stop_time * 1.1)
    arrival = fm.Execute(speed)
    region = sitk.BinaryThreshold(arrival, -1e30, stop_time, 1, 0)
    region = sitk.Or(region, sitk.Cast(seeds > 0, sitk.sitkUInt8))
    return region


def geodesic_active_contour(initial: sitk.Image, image: sitk.Image, wall_intensity: sitk.Image,
                            width: float, curvature: float = 0.02, advection: float = 0.0, iterations: int = 20,
                            margin_mm: float = 4.0) -> sitk.Image:
    """Move the surface of *initial* to the vessel wall with a geodesic active contour.

    The feature (speed) image is 2 sigmoid((I - wall)/width) - 1 (wall: a level per voxel,
    :func:`local_wall_intensity`): positive inside the lumen,
    negative in tissue, so the front settles where the intensity crosses the wall level;
    its gradient can attract the front to the edge (advection) and a curvature term smooths
    it. Both are kept small by default: measured on the real TOF, curvature 0.1 or
    advection 1 cut vessels of one or two voxels across and broke the tree. The level set runs in the bounding box of *initial* plus *margin_mm*.

    Returns
    -------
    sitk.Image uint8 mask on the grid of *image*.
    """
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(initial)
    if not stats.GetLabels():
        return initial
    bb = stats.GetBoundingBox(1)
    size = image.GetSize()
    pad = [int(np.ceil(margin_mm / sp)) + 2 for sp in image.GetSpacing()]
    lo = [max(0, bb[i] - pad[i]) for i in range(3)]
    hi = [min(size[i], bb[i] + bb[i + 3] + pad[i]) for i in range(3)]
    roi = [hi[i] - lo[i] for i in range(3)]
    init = sitk.RegionOfInterest(initial, roi, lo)
    img = sitk.RegionOfInterest(image, roi, lo)
    arr = sitk.GetArrayViewFromImage(img).astype(np.float32)
    wall = sitk.GetArrayFromImage(sitk.RegionOfInterest(wall_intensity, roi, lo))
    feat = (2.0 / (1.0 + np.exp(-(arr - wall) / max(width, 1e-6))) - 1.0).astype(np.float32)
    feature = sitk.GetImageFromArray(feat)
    feature.CopyInformation(img)
    phi0 = sitk.SignedMaurerDistanceMap(init, insideIsPositive=False, squaredDistance=False,
                                        useImageSpacing=True)
    gac = sitk.GeodesicActiveContourLevelSetImageFilter()
    gac.SetPropagationScaling(1.0)
    gac.SetCurvatureScaling(curvature)
    gac.SetAdvectionScaling(advection)
    gac.SetMaximumRMSError(0.002)
    gac.SetNumberOfIterations(iterations)
    phi = gac.Execute(sitk.Cast(phi0, sitk.sitkFloat32), feature)
    inside = sitk.BinaryThreshold(phi, -1e30, 0.0, 1, 0)
    out = sitk.Image(image.GetSize(), sitk.sitkUInt8)
    out.CopyInformation(image)
    out = sitk.Paste(out, inside, inside.GetSize(), [0, 0, 0], lo)
    return out


def connected_tree(mask: sitk.Image, keep: int = 1, min_fraction: float = 0.0,
                   must_keep: Optional[sitk.Image] = None):
    """The largest 26-connected piece(s) of *mask*, and the pieces dropped with their reason.

    26-connectivity: thin communicating arteries (one voxel across, running diagonally)
    keep the posterior circulation in the tree; measured on the real TOF, face
    connectivity dropped the basilar. The surface may still split at such a diagonal
    link; the centerlines then run per surface piece.

    Parameters
    ----------
    keep : int
        How many of the largest pieces form the tree (1: one connected tree).
    min_fraction : float
        A kept piece after the first must hold at least this fraction of the first's voxels.
    must_keep : sitk.Image, optional
        Pieces holding a voxel of this mask (user seeds) are kept whatever their size.

    Returns
    -------
    (sitk.Image uint8, list of DroppedComponent)
    """
    cc = sitk.RelabelComponent(sitk.ConnectedComponent(mask, True), sortByObjectSize=True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(cc)
    labels = list(stats.GetLabels())
    if not labels:
        return mask, []
    first = stats.GetNumberOfPixels(labels[0])
    kept = [labels[0]] + [lab for lab in labels[1:keep] if stats.GetNumberOfPixels(lab) >= min_fraction * first]
    if must_keep is not None:
        seeded = np.unique(sitk.GetArrayViewFromImage(cc)[sitk.GetArrayViewFromImage(must_keep) > 0])
        kept += [int(lab) for lab in seeded if lab > 0 and int(lab) not in kept]
    dropped = []
    vml = _voxel_ml(mask)
    for lab in labels:
        if lab in kept:
            continue
        n = stats.GetNumberOfPixels(lab)
        dropped.append(DroppedComponent(
            voxels=int(n), volume_ml=n * vml, centroid_lps_mm=tuple(round(c, 1) for c in stats.GetCentroid(lab)),
            reason=f"not connected to the main tree ({n} voxels against {first})"))
    arr = np.isin(sitk.GetArrayViewFromImage(cc), kept).astype(np.uint8)
    out = sitk.GetImageFromArray(arr)
    out.CopyInformation(mask)
    return out, dropped


def segment_vessels(image: sitk.Image, vesselness: Optional[sitk.Image] = None, keep: int = 1,
                    exclude: Optional[sitk.Image] = None, stop_time_mm: float = 400.0,
                    min_contrast: float = 6.0, extra_seeds: Optional[sitk.Image] = None,
                    progress: Optional[Progress] = None) -> VesselSegmentation:
    """Segment the bright vessel tree of an MRA (or MRV): seeds, fast marching, level set.

    Parameters
    ----------
    image : sitk.Image
        TOF-MRA or MRV, float; spacing in mm.
    vesselness : sitk.Image, optional
        Precomputed :func:`BrainMeshLib.vessels.vesselness.vesselness` of *image*.
    keep : int
        Number of connected pieces the tree may have (1 for one connected tree).
    exclude : sitk.Image, optional
        Voxels that must not be part of this system (e.g. the veins when segmenting
        arteries: the paper removes voxels common to MRA and MRV); on the grid of *image*.
    stop_time_mm : float
        Fast-marching stopping time, about the longest path (mm) along a vessel from a seed.
    min_contrast : float
        Vessels must be brighter than the tissue around them by this many noise standard
        deviations, else InputError("no vessels found").
    extra_seeds : sitk.Image, optional
        User seeds (uint8 on the grid of *image*, :func:`BrainMeshLib.vessels.seeds.seeds_on_grid`): the
        front starts there too and the pieces they reach are kept in the tree.
    progress : Progress, optional

    Returns
    -------
    VesselSegmentation. Raises InputError("no vessels found ...") when nothing tubular is found.
    """
    progress = progress or silent()
    image = sitk.Cast(image, sitk.sitkFloat32)
    if vesselness is None:
        vesselness = compute_vesselness(image, progress=progress.sub("vesselness", 0.0, 0.5))
    progress(0.5, "seeds")
    ves = vesselness
    if exclude is not None:
        keep_out = sitk.Cast(exclude > 0, sitk.sitkFloat32)
        ves = vesselness * (1.0 - keep_out)
    seeds = find_seeds(image, ves)
    lumen, background, wall = wall_levels(image, seeds)
    if extra_seeds is not None:
        seeds = sitk.Or(seeds, sitk.Cast(extra_seeds > 0, sitk.sitkUInt8))
    noise = background_noise(image, seeds)
    # a vessel stands out of its surroundings by many noise deviations; the brightest
    # tubular pieces of pure noise stand out by about three
    if not lumen - background > min_contrast * noise:
        raise InputError("no vessels found: the brightest tubular structures are not brighter than the "
                         f"noise around them (contrast {lumen - background:.3g}, noise {noise:.3g})")
    width = (lumen - background) / 20.0
    # never below a quarter of the lumen contrast: tissue noise and bright fat stay outside
    wall_map = local_wall_intensity(image, background, floor=background + 0.25 * (lumen - background))
    progress(0.6, "fast marching from the seeds")
    speed = speed_image(image, ves, wall_map, width)
    if exclude is not None:
        speed = sitk.Mask(speed, sitk.Cast(exclude == 0, sitk.sitkUInt8), outsideValue=1e-3)
    region = fast_marching_region(speed, seeds, stop_time_mm)
    # start the level set at the wall level inside the reached region: few iterations needed
    region = sitk.Or(sitk.And(region, sitk.Cast(image >= wall_map, sitk.sitkUInt8)), seeds)
    progress(0.75, "geodesic active contour to the wall")
    mask = geodesic_active_contour(region, image, wall_map, width)
    # ITK's sparse-field level set cannot hold a structure thinner than about two voxels:
    # vessels of radius < 1 voxel collapse (measured on the phantom: recall 0.91 -> 0.59).
    # The contour may move the wall of large vessels, but never deletes a connected,
    # above-wall voxel of the fast-marching region.
    mask = sitk.Or(mask, region)
    if exclude is not None:
        mask = sitk.And(mask, sitk.Cast(exclude == 0, sitk.sitkUInt8))
    tree, dropped = connected_tree(mask, keep=keep, min_fraction=0.005 if keep > 1 else 0.0,
                                   must_keep=sitk.And(mask, extra_seeds) if extra_seeds is not None else None)
    if np.count_nonzero(sitk.GetArrayViewFromImage(tree)) == 0:
        raise InputError("no vessels found: the segmentation is empty")
    progress(1.0, f"vessel tree {_volume_ml(tree):.2f} mL, {len(dropped)} pieces dropped")
    return VesselSegmentation(mask=tree, seeds=seeds, vesselness=vesselness, lumen_intensity=lumen,
                              background_intensity=background, wall_intensity=wall, wall_map=wall_map,
                              width=width, image=image, dropped=dropped)


def _seeded_pieces(mask: sitk.Image, seeds: Optional[sitk.Image]) -> Optional[sitk.Image]:
    """The 26-connected pieces of *mask* holding a seed voxel (None without seeds)."""
    if seeds is None:
        return None
    cc = sitk.ConnectedComponent(mask, True)
    arr = sitk.GetArrayFromImage(cc)
    hit = np.unique(arr[sitk.GetArrayViewFromImage(seeds) > 0])
    out = sitk.GetImageFromArray(np.isin(arr, hit[hit > 0]).astype(np.uint8))
    out.CopyInformation(mask)
    return out


@dataclass
class ArteriesAndVeins:
    """Both systems, each on the grid it was segmented on.

    arteries: on the MRA grid. veins: on the MRV grid when an MRV is given (its own field of
    view covers the sinuses), else on the MRA grid (sinuses found in the MRA).
    mrv_transform maps MRA physical points to MRV physical points (None without MRV).
    """
    arteries: VesselSegmentation
    veins: Optional[sitk.Image]
    vein_segmentation: Optional[VesselSegmentation]
    mrv_transform: Optional[sitk.Transform]
    notes: List[str] = field(default_factory=list)


def segment_arteries_and_veins(mra: sitk.Image, mrv: Optional[sitk.Image] = None,
                               mrv_transform: Optional[sitk.Transform] = None,
                               artery_seeds: Optional[sitk.Image] = None, vein_seeds: Optional[sitk.Image] = None,
                               progress: Optional[Progress] = None) -> ArteriesAndVeins:
    """Arterial tree from the MRA, venous tree from the MRV (or the sinuses in the MRA).

    With an MRV: the MRV is segmented on its own grid; its vessels, mapped onto the MRA grid
    through *mrv_transform* (MRA points -> MRV points; from
    :func:`BrainMeshLib.registration.rigid.register_rigid` with the MRA fixed), are excluded from
    the MRA before the arteries are segmented (the paper's removal of voxels common to MRA
    and MRV). Without an MRV: every bright tube of the MRA is segmented, the dural sinuses
    are recognised by size and position (:func:`BrainMeshLib.vessels.sinuses.find_sinuses_in_mra`:
    thick cores of the segmented vessels, and tubes thicker than arteries the segmentation
    did not reach) and labelled veins, the arteries are the largest tree of the rest, and
    the pieces left out of that tree where sinuses run are veins too
    (:func:`BrainMeshLib.vessels.sinuses.venous_pieces`).

    artery_seeds (on the MRA grid) and vein_seeds (on the MRV grid, or the MRA grid without
    an MRV) are user seeds (:func:`BrainMeshLib.vessels.seeds.seeds_on_grid`): the front starts there
    as well and the pieces they reach stay in their system.
    """
    progress = progress or silent()
    notes: List[str] = []
    mra = sitk.Cast(mra, sitk.sitkFloat32)
    ves = compute_vesselness(mra, progress=progress.sub("vesselness", 0.0, 0.3))
    if mrv is not None:
        mrv = sitk.Cast(mrv, sitk.sitkFloat32)
        vseg = segment_vessels(mrv, keep=3, extra_seeds=vein_seeds, progress=progress.sub("veins", 0.3, 0.6))
        transform = mrv_transform if mrv_transform is not None else sitk.Transform(3, sitk.sitkIdentity)
        on_mra = sitk.Resample(sitk.Cast(vseg.mask, sitk.sitkFloat32), mra, transform, sitk.sitkLinear, 0.0)
        exclude = sitk.Cast(on_mra > 0.25, sitk.sitkUInt8)
        notes.append(f"veins from the MRV: {vseg.volume_ml:.2f} mL; {len(vseg.dropped)} venous pieces dropped")
        aseg = segment_vessels(mra, ves, keep=1, exclude=exclude, extra_seeds=artery_seeds,
                               progress=progress.sub("arteries", 0.6, 1.0))
        return ArteriesAndVeins(aseg, vseg.mask, vseg, transform, notes)
    user = None
    for s in (artery_seeds, vein_seeds):
        if s is not None:
            s = sitk.Cast(s > 0, sitk.sitkUInt8)
            user = s if user is None else sitk.Or(user, s)
    allseg = segment_vessels(mra, ves, keep=50, extra_seeds=user, progress=progress.sub("vessels", 0.3, 0.8))
    progress(0.85, "sinuses by size and position")
    rep = SinusReport()
    sinus = find_sinuses_in_mra(mra, allseg.mask, allseg.lumen_intensity, allseg.background_intensity, report=rep)
    # the pieces a user seeded as artery are arteries, as vein veins, whatever their position
    a_user = _seeded_pieces(allseg.mask, artery_seeds)
    v_user = _seeded_pieces(allseg.mask, vein_seeds)
    if a_user is not None:
        sinus = sitk.And(sinus, sitk.Not(a_user))
    rest = sitk.And(allseg.mask, sitk.Not(sinus))
    if v_user is not None:
        rest = sitk.And(rest, sitk.Not(v_user))
    tree, dropped = connected_tree(rest, keep=1, must_keep=sitk.And(rest, a_user) if a_user is not None else None)
    # pieces left out of the arterial tree, and bright tubes it never reached, that lie
    # where sinuses run are venous
    apart = bright_pieces_apart(mra, sitk.Or(allseg.mask, sinus), allseg.background_intensity
                                + 0.25 * (allseg.lumen_intensity - allseg.background_intensity))
    left_out = sitk.Or(sitk.And(rest, sitk.Not(tree)), apart)
    sinus = sitk.Or(sinus, venous_pieces(left_out, mra, report=rep))
    if v_user is not None:
        sinus = sitk.Or(sinus, v_user)
        notes.append("veins seeded by the user kept as veins")
    notes += [f"sinus kept: {k}" for k in rep.kept] + [f"sinus rejected: {k}" for k in rep.rejected]
    veins = sinus if np.any(sitk.GetArrayViewFromImage(sinus)) else None
    aseg = VesselSegmentation(mask=tree, seeds=allseg.seeds, vesselness=ves, lumen_intensity=allseg.lumen_intensity,
                              background_intensity=allseg.background_intensity,
                              wall_intensity=allseg.wall_intensity, wall_map=allseg.wall_map,
                              width=allseg.width, image=mra, dropped=allseg.dropped + dropped)
    progress(1.0, f"arteries {aseg.volume_ml:.2f} mL; veins {_volume_ml(veins) if veins is not None else 0:.2f} mL")
    return ArteriesAndVeins(aseg, veins, allseg if veins is not None else None, None, notes)
