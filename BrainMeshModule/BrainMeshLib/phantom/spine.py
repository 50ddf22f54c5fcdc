"""The phantom's spine: a procedural spinal canal imaged as four overlapping T2 stations.

The canal runs in the sagittal plane from the foramen magnum of the phantom head down to the
sacrum, its direction turning as a real spine's: cervical lordosis (direction from -10 to
+20 deg from vertical), thoracic kyphosis (+20 to -20 deg), lumbar lordosis (-20 to +30 deg)
and the sacral kyphosis (to +65 deg at the tip); these are the adult angles of White &
Panjabi, Clinical Biomechanics of the Spine (2nd ed., 1990, ch. 2). Adult lengths along the
canal: cervical 126 mm (7 levels), thoracic 276 mm (12), lumbar 185 mm (5), sacrum 110 mm
(Gray's Anatomy, 41st ed., ch. 43). The cord (label 11) has the segmental diameters reviewed
by Frostell et al. 2016 (doi:10.3389/fneur.2016.00238): 11.6 x 8.6 mm (transverse x AP) at
C1, 13.4 x 7.6 at the cervical enlargement, 8.4 x 6.4 mid-thoracic, 9.6 x 7.6 at the lumbar
enlargement, and ends at the conus at the L1-L2 disc (Saifuddin et al. 1998, Spine
23(13):1452-1456); below it the dural sac is all CSF (the cauda equina roots are not drawn)
down to its end at S2. The subarachnoid space (label 12) is the dural sac minus the cord:
21 x 14 mm in the cervical canal, 16 x 13 mm thoracic, 20 x 15 mm lumbar, about 100 mL in
all (Hsu et al. 2015 report 103 mL, measure 112.6 mL; Edsbagge et al. 2011 measure 81 +- 13
mL in the elderly). Around it: epidural tissue, the bony canal, vertebral bodies (fatty
marrow in a cortical shell) alternating with discs (annulus and nucleus), spinous processes,
muscle with a smooth texture, subcutaneous fat and the lungs. The cross-sections are drawn in
each axial plane with the perpendicular coordinate (the canal's tilt shears the stack), so
everything is cheap to evaluate at any point.

The head above is the phantom's truth (labels 1-10 on its T1 grid), with the foramen magnum
opened: the dural sac continues the cranial CSF through a cisterna magna, the cord continues
the medulla, so cranial and spinal CSF are one connected space.

Stations: brain (head and upper cervical canal), cervical-thoracic, thoracic-lumbar,
lumbar-sacral, overlapping by :data:`OVERLAP_MM` (or :data:`OVERLAP_SLICES` slices when
that is more); each is imaged as the head's T2 (spin
echo, :mod:`.mri`) from labels rasterized twice finer (partial volume), around the canal as
the exact average over each voxel of 5 x 5 x 3 points, with Rician noise,
then multiplied by its receive gain and written with its header origin off by its table
offset (station 1 is the reference: no offset). Random draws use their own generators
(seed, 2500...), so the head phantom's files do not change.
"""

import json
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.io.imageio import write_image
from BrainMeshLib.phantom.anatomy import Grid, draw_anatomy, random_waves, smooth_field
from BrainMeshLib.phantom.mri import TISSUE, reference_signal, signal

#: body tissues of the spine phantom (label values inside this module only)
MUSCLE, FAT, BONE, MARROW, NUCLEUS, ANNULUS, EPIDURAL, LUNG = 20, 21, 22, 23, 24, 25, 26, 27
#: (PD, T1 ms, T2 ms, T2* ms) at 3 T of the body tissues (Stanisz et al. 2005,
#: doi:10.1002/mrm.20605; fatty marrow, disc and epidural values: typical T2 FSE contrast)
BODY_TISSUE = {
    L.SPINAL_CORD: (0.72, 1000.0, 80.0, 55.0),
    L.SPINAL_CSF: TISSUE[L.CSF],
    MUSCLE: (0.75, 1400.0, 45.0, 30.0),
    FAT: TISSUE[L.SCALP],
    BONE: TISSUE[L.SKULL],
    MARROW: (0.85, 550.0, 80.0, 30.0),
    NUCLEUS: (0.85, 1200.0, 90.0, 60.0),
    ANNULUS: (0.70, 1100.0, 40.0, 25.0),
    EPIDURAL: (0.80, 900.0, 60.0, 35.0),
    LUNG: (0.05, 1300.0, 40.0, 2.0),
}
#: canal direction from vertical (deg, + posterior) at arc lengths (mm) from the foramen magnum
THETA_KNOTS = ((0.0, -10.0), (126.0, 20.0), (402.0, -20.0), (587.0, 30.0), (697.0, 65.0))
#: (name, count, body height mm, disc height mm) from C1 down; the sacrum is one block
LEVELS = (("C", 7, 14.0, 4.0), ("T", 12, 18.0, 5.0), ("L", 5, 27.0, 10.0), ("S", 1, 110.0, 0.0))
#: cord semi-axes (transverse, AP) mm at arc lengths; the conus tapers to its tip
CORD_KNOTS = ((0.0, 5.8, 4.3), (80.0, 6.7, 3.8), (126.0, 5.5, 3.6), (230.0, 4.2, 3.2),
              (380.0, 4.8, 3.8), (414.0, 4.5, 3.6))
CONUS_TIP_S = 434.0          # middle of the L1-L2 disc
#: dural-sac semi-axes (transverse, AP) mm; it ends at S2
SAC_KNOTS = ((0.0, 12.0, 8.5), (40.0, 10.5, 7.0), (126.0, 10.0, 7.0), (230.0, 8.0, 6.5),
             (400.0, 9.0, 7.5), (500.0, 10.0, 7.5), (587.0, 9.0, 6.5), (600.0, 8.0, 6.0))
SAC_END_S = 625.0
EPIDURAL_MM, RING_MM = 1.5, 5.0
#: vertebral body semi-axes (transverse, AP) mm
BODY_KNOTS = ((0.0, 9.0, 7.5), (126.0, 12.0, 9.5), (402.0, 19.0, 14.0), (587.0, 22.0, 14.0), (697.0, 8.0, 5.0))
#: body outline: (arc length, centre AP offset, semi-axes x, y) mm; neck then trunk
OUTLINE_KNOTS = ((0.0, -20.0, 55.0, 52.0), (110.0, -20.0, 60.0, 55.0), (150.0, -60.0, 165.0, 115.0),
                 (697.0, -70.0, 170.0, 120.0))
OVERLAP_MM = 50.0
#: at coarse spacings the overlap keeps at least this many slices (enough to align stations)
OVERLAP_SLICES = 16
#: signal points per voxel (x, y, z) of the exact partial volume around the canal, the half
#: widths (x, y; mm) of that box around the canal's centre and its slab height (slices)
CANAL_SUPERSAMPLING, CANAL_BOX_MM, CANAL_SLAB = (5, 5, 3), (24.0, 28.0), 8
OFFSET_RANGE_MM, GAIN_RANGE = 3.0, (0.8, 1.3)
#: brain station below the foramen magnum (mm) and margins (mm) of the spine stations
BRAIN_BELOW_FM_MM, SPINE_HALF_WIDTH_MM = 95.0, 70.0


def _levels() -> Tuple[np.ndarray, np.ndarray, List[str]]:
    """Arc-length edges and kinds (1 body, 2 disc) of the vertebral levels, and their names."""
    edges, kinds, names, s = [], [], [], 0.0
    for region, count, body, disc in LEVELS:
        for i in range(count):
            names.append(f"{region}{i + 1}" if region != "S" else "sacrum")
            edges += [s, s + body]
            kinds += [1, 2]
            s += body + disc
    edges.append(s)
    kinds.append(0)
    return np.array(edges), np.array(kinds), names


def _interp(s, knots, col):
    k = np.array(knots)
    return np.interp(s, k[:, 0], k[:, col])


class SpineGeometry:
    """The canal's centre curve (head coordinates, mm) and the head it hangs from."""

    def __init__(self, anatomy, head_center_mm):
        self.c0 = np.asarray(head_center_mm, float)
        self.y_fm = 27.0
        # the foramen magnum: where the inner skull closes below the medulla at y_fm
        zs = np.arange(-50.0, -110.0, -0.05)
        inside = anatomy.sdf_inner_skull(np.zeros_like(zs), np.full_like(zs, self.y_fm), zs) <= 0
        self.z_fm = float(zs[np.argmin(inside)])
        self.head_top = float(anatomy.head_box()[1][2])
        edges, _k, _n = _levels()
        self.length = float(edges[-1])
        s = np.arange(0.0, self.length + 0.25, 0.25)
        th = np.radians(_interp(s, THETA_KNOTS, 1))
        step = np.diff(s, prepend=0.0)
        self.s = s
        self.theta = th
        self.y = self.y_fm + np.cumsum(np.sin(th) * step)
        self.z = self.z_fm - np.cumsum(np.cos(th) * step)

    def at_z(self, z: float) -> Optional[Tuple[float, float, float]]:
        """(arc length, centre y, direction angle rad) of the canal where it crosses height z."""
        if z > self.z[0] or z < self.z[-1]:
            return None
        zr = self.z[::-1]
        s = float(np.interp(z, zr, self.s[::-1]))
        return s, float(np.interp(s, self.s, self.y)), float(np.interp(s, self.s, self.theta))

    def point(self, s: float) -> np.ndarray:
        """Canal centre at arc length s, T1 physical frame (LPS mm)."""
        return self.c0 + np.array([0.0, np.interp(s, self.s, self.y), np.interp(s, self.s, self.z)])


def _ellipse(u, v, a, b, v0=0.0):
    return (u / a) ** 2 + ((v - v0) / b) ** 2 <= 1.0


def _spine_slice(geo: SpineGeometry, z: float, X: np.ndarray, Y: np.ndarray, edges, kinds) -> Optional[np.ndarray]:
    """Body labels of one axial plane at head height z (X, Y: 2D head coordinates), or None."""
    here = geo.at_z(z)
    if here is None:
        return None
    s, yc, th = here
    dy = Y - yc
    v = dy * np.cos(th)                 # perpendicular coordinate, + posterior
    s_eff = s + dy * np.sin(th)         # arc length of the perpendicular plane through the point
    idx = np.clip(np.searchsorted(edges, s_eff, side="right") - 1, 0, len(kinds) - 1)
    kind = np.where((s_eff >= 0) & (s_eff < edges[-1]), kinds[idx], 0)
    out = np.zeros(X.shape, np.uint8)
    off, ox, oy = (_interp(s, OUTLINE_KNOTS, c) for c in (1, 2, 3))
    fat_mm = 6.0 if s < 110 else 12.0
    out[_ellipse(X, v, ox + fat_mm, oy + fat_mm, off)] = FAT
    out[_ellipse(X, v, ox, oy, off)] = MUSCLE
    lung_w = np.clip(min(s - 140.0, 370.0 - s) / 30.0, 0.0, 1.0)
    if lung_w > 0:
        for side in (-1.0, 1.0):
            out[_ellipse(X - side * 82.0, v, 55.0 * lung_w, 62.0 * lung_w, -58.0) & (out == MUSCLE)] = LUNG
    a_s, b_s = _interp(s, SAC_KNOTS, 1), _interp(s, SAC_KNOTS, 2)
    bx, by = _interp(s, BODY_KNOTS, 1), _interp(s, BODY_KNOTS, 2)
    ring_a, ring_b = a_s + EPIDURAL_MM + RING_MM, b_s + EPIDURAL_MM + RING_MM
    # spinous process and vertebral body (marrow in a cortical shell) or disc (nucleus in annulus)
    sp = _ellipse(X, v, 3.5, 11.0, ring_b + 9.0) & (kind == 1) & (s < 600.0)
    out[sp] = BONE
    out[sp & _ellipse(X, v, 2.0, 9.5, ring_b + 9.0)] = MARROW
    v0 = -(ring_b + by - 1.0)
    vb = _ellipse(X, v, bx, by, v0)
    out[vb & (kind == 1)] = BONE
    out[vb & (kind == 1) & _ellipse(X, v, bx - 1.5, by - 1.5, v0)] = MARROW
    out[vb & (kind == 2)] = ANNULUS
    out[vb & (kind == 2) & _ellipse(X, v, 0.55 * bx, 0.55 * by, v0)] = NUCLEUS
    if s < geo.length - 15.0:
        out[_ellipse(X, v, ring_a, ring_b)] = BONE
        out[_ellipse(X, v, a_s + EPIDURAL_MM, b_s + EPIDURAL_MM)] = EPIDURAL
    # dural sac: rounded end at S2 (radii shrink over its last 25 mm)
    shrink = np.sqrt(max(0.0, 1.0 - ((s - (SAC_END_S - 25.0)) / 25.0) ** 2)) if s > SAC_END_S - 25.0 else 1.0
    if s < SAC_END_S:
        out[_ellipse(X, v, a_s * shrink, b_s * shrink)] = L.SPINAL_CSF
    if s < CONUS_TIP_S:
        a_c, b_c = _interp(s, CORD_KNOTS, 1), _interp(s, CORD_KNOTS, 2)
        taper = np.sqrt(max(0.0, 1.0 - ((s - (CONUS_TIP_S - 20.0)) / 20.0) ** 2)) if s > CONUS_TIP_S - 20 else 1.0
        out[_ellipse(X, v, a_c * taper, b_c * taper, -0.5)] = L.SPINAL_CORD
    return out


def body_labels(geo: SpineGeometry, grid: Grid, head: sitk.Image) -> np.ndarray:
    """Labels (uint8 [z, y, x]) of head and spine at the points of *grid* (T1 frame, LPS mm).

    Head labels 1-10 come from *head* (nearest voxel); spinal cord 11, spinal CSF 12 and the
    body tissues of this module below; the canal overrides skull and scalp below the
    foramen magnum, a cisterna magna and the medulla's continuation are drawn above it.
    """
    H = sitk.GetArrayFromImage(sitk.Resample(head, grid.reference_image(), sitk.Transform(),
                                             sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8))
    x = grid.axis(0) - geo.c0[0]
    y = grid.axis(1) - geo.c0[1]
    Y, X = np.meshgrid(y, x, indexing="ij")
    edges, kinds, _names = _levels()
    out = H
    cis_c, cis_r = (geo.y_fm + 4.0, geo.z_fm + 8.0), (13.0, 11.0, 9.0)
    for iz, z in enumerate(grid.axis(2) - geo.c0[2]):
        if z > geo.z_fm + 20.0:
            continue
        h = H[iz]
        if z >= geo.z_fm:
            # cisterna magna (CSF over the cerebellum) and the medulla carried down to the cord
            rest = 1.0 - ((z - cis_c[1]) / cis_r[2]) ** 2
            if rest > 0:
                cis = _ellipse(X, Y, cis_r[0] * np.sqrt(rest), cis_r[1] * np.sqrt(rest), cis_c[0])
                h[cis & np.isin(h, (L.GREY_MATTER, L.WHITE_MATTER))] = L.CSF
            if z <= -52.0:
                f = (z - geo.z_fm) / (-52.0 - geo.z_fm)
                h[_ellipse(X, Y, 5.8 + 0.7 * f, 4.3 + 2.2 * f, geo.y_fm + f * (24.0 - geo.y_fm))] = L.WHITE_MATTER
            continue
        sl = _spine_slice(geo, float(z), X, Y, edges, kinds)
        if sl is None:
            continue
        here = geo.at_z(float(z))
        canal = _ellipse(X, (Y - here[1]) * np.cos(here[2]),
                         _interp(here[0], SAC_KNOTS, 1) + EPIDURAL_MM + RING_MM,
                         _interp(here[0], SAC_KNOTS, 2) + EPIDURAL_MM + RING_MM)
        take = (h == 0) | canal
        h[take] = sl[take]
    return out


def _lut() -> np.ndarray:
    ref = reference_signal("T2")
    lut = np.zeros(256, np.float32)
    for value, params in list(TISSUE.items()) + list(BODY_TISSUE.items()):
        lut[value] = signal(params, "T2") * 1000.0 / ref
    lut[L.ARTERIES] = lut[L.VEINS] = 30.0        # flow voids
    return lut


def _simulate(geo, head, target: Grid, k: int, rng, noise: float, gain: float, waves) -> sitk.Image:
    """One station on *target* (its true position): labels k times finer, blurred by the voxel
    box, sampled, Rician noise, times the gain; int16 (white matter = 1000 at gain 1)."""
    fine = Grid(target.origin, tuple(s / k for s in target.spacing), tuple(k * (n - 1) + 1 for n in target.size))
    lab = body_labels(geo, fine, head)
    img = _lut()[lab]
    z, y, x = fine.coords((slice(None), slice(None), slice(None)))
    img = np.where(lab == MUSCLE, img * (1.0 + 0.12 * smooth_field(x, y, z, waves)), img).astype(np.float32)
    del lab
    sigma = np.sqrt(np.array(target.spacing) ** 2 / 12.0) / np.array(fine.spacing)
    img = ndimage.gaussian_filter(img, sigma=tuple(sigma[::-1]), truncate=3.0, mode="nearest")[::k, ::k, ::k]
    _canal_partial_volume(geo, head, target, img, waves)
    if noise > 0:
        sd = noise * 1000.0
        n1 = rng.standard_normal(img.shape, dtype=np.float32)
        n2 = rng.standard_normal(img.shape, dtype=np.float32)
        img = np.sqrt((img + sd * n1) ** 2 + (sd * n2) ** 2)
    return target.to_image(np.clip(np.rint(img * gain), 0, 32767).astype(np.int16))


def _canal_partial_volume(geo, head, target: Grid, img: np.ndarray, waves) -> None:
    """Replace *img* around the canal by the exact box average of the signal over each voxel
    (:data:`CANAL_SUPERSAMPLING` points per voxel): the cord and its CSF sheath are only a few
    voxels across, so two samples per axis would make their partial volume too easy to undo."""
    lut = _lut()
    ss = np.array(CANAL_SUPERSAMPLING)
    sp = np.array(target.spacing)
    x = target.axis(0) - geo.c0[0]
    y = target.axis(1) - geo.c0[1]
    zc = target.axis(2) - geo.c0[2]
    ix = np.nonzero(np.abs(x) <= CANAL_BOX_MM[0])[0]
    if ix.size == 0:
        return
    for z0 in range(0, len(zc), CANAL_SLAB):
        ks = [i for i in range(z0, min(z0 + CANAL_SLAB, len(zc))) if geo.at_z(float(zc[i])) is not None]
        if not ks:
            continue
        ys = [geo.at_z(float(zc[i]))[1] for i in ks]
        iy = np.nonzero((y >= min(ys) - CANAL_BOX_MM[1]) & (y <= max(ys) + CANAL_BOX_MM[1]))[0]
        if iy.size == 0:
            continue
        k0, k1, j0, j1, i0, i1 = ks[0], ks[-1] + 1, iy[0], iy[-1] + 1, ix[0], ix[-1] + 1
        corner = np.array([target.axis(0)[i0], target.axis(1)[j0], target.axis(2)[k0]])
        fine = Grid(tuple(corner - sp / 2 + sp / ss / 2), tuple(sp / ss),
                    (int(ss[0] * (i1 - i0)), int(ss[1] * (j1 - j0)), int(ss[2] * (k1 - k0))))
        lab = body_labels(geo, fine, head)
        sig = lut[lab]
        z, yy, xx = fine.coords((slice(None), slice(None), slice(None)))
        sig = np.where(lab == MUSCLE, sig * (1.0 + 0.12 * smooth_field(xx, yy, z, waves)), sig)
        box = sig.reshape(k1 - k0, ss[2], j1 - j0, ss[1], i1 - i0, ss[0]).mean(axis=(1, 3, 5))
        img[k0:k1, j0:j1, i0:i1] = box


def _box_grid(lo, hi, spacing: float) -> Grid:
    size = tuple(int(np.ceil((hi[i] - lo[i]) / spacing)) + 1 for i in range(3))
    return Grid(tuple(round(float(v), 4) for v in lo), (spacing,) * 3, size)


def station_grids(geo: SpineGeometry, spacing: float) -> List[Grid]:
    """True grids (T1 frame) of the brain, cervical-thoracic, thoracic-lumbar and lumbar-sacral
    stations; each spine station's origin on the brain station's lattice."""
    c0 = geo.c0
    ylo = float(geo.y.min()) - 75.0
    yhi = float(geo.y.max()) + 55.0
    top = geo.head_top + 2.0
    brain_lo = geo.z_fm - BRAIN_BELOW_FM_MM
    bottom = float(geo.z[-1]) - 25.0
    overlap = max(OVERLAP_MM, OVERLAP_SLICES * spacing)
    length = (brain_lo + overlap - bottom + 2 * overlap) / 3.0
    brain = _box_grid(c0 + np.array([-85.0, -105.0, brain_lo]), c0 + np.array([85.0, 105.0, top]), spacing)
    grids = [brain]
    o = np.array(brain.origin)
    for k in range(3):
        zhi = brain_lo + overlap - k * (length - overlap)
        lo = c0 + np.array([-SPINE_HALF_WIDTH_MM, ylo, zhi - length])
        lo = o + np.round((lo - o) / spacing) * spacing     # on the brain station's lattice
        hi = lo + np.array([2 * SPINE_HALF_WIDTH_MM, yhi - ylo, length])
        grids.append(_box_grid(lo, hi, spacing))
    return grids


def _union_grid(grids: List[Grid]) -> Grid:
    o = np.array(grids[0].origin)
    sp = grids[0].spacing[0]
    lo = np.min([g.origin for g in grids], axis=0)
    hi = np.max([np.array(g.origin) + (np.array(g.size) - 1) * sp for g in grids], axis=0)
    lo = o + np.floor((lo - o) / sp + 1e-6) * sp
    return _box_grid(lo, hi, sp)


def write_spine(out_dir, head_labels: sitk.Image, *, seed: int = 0, spacing_mm: float = 1.0,
                noise: float = 0.03, head_center_mm=(1.5, -14.0, 22.0),
                progress: Optional[Progress] = None) -> Dict[str, Path]:
    """Write the four T2 stations and the spine truth into *out_dir* (the phantom's spine/).

    Parameters
    ----------
    head_labels : the phantom's truth labels (T1 grid, T1 frame) the spine hangs from.
    seed : the phantom's seed (the spine's draws use their own generators from it).
    spacing_mm : station voxel size (isotropic, mm).
    noise : Rician noise sigma, fraction of the white-matter signal.

    Returns
    -------
    dict: "T2_station1".."T2_station4", "spine_labels", "cranial_csf", "stations" -> Path.
    """
    progress = progress or silent()
    s = float(spacing_mm)
    geo = SpineGeometry(draw_anatomy(np.random.default_rng(seed)), head_center_mm)
    rng = np.random.default_rng([seed, 2500])
    gains = rng.uniform(*GAIN_RANGE, 4)
    offsets = [np.zeros(3)] + [rng.uniform(-OFFSET_RANGE_MM, OFFSET_RANGE_MM, 3) for _ in range(3)]
    waves = random_waves(rng, 4, 60.0)
    grids = station_grids(geo, s)
    k = 2 if s >= 1.25 else 1
    out = Path(out_dir)
    paths: Dict[str, Path] = {}
    for i, (g, off, gain) in enumerate(zip(grids, offsets, gains)):
        img = _simulate(geo, head_labels, g, k, np.random.default_rng([seed, 2600 + i]), noise, float(gain), waves)
        img.SetOrigin(tuple(float(v) for v in np.array(g.origin) + off))
        paths[f"T2_station{i + 1}"] = write_image(img, out / f"T2_station{i + 1}.nii.gz")
        progress(0.2 * (i + 1), f"spine station {i + 1}")
    union = _union_grid(grids)
    lab = body_labels(geo, union, head_labels)
    spine = np.where(np.isin(lab, (L.SPINAL_CORD, L.SPINAL_CSF)), lab, 0).astype(np.uint8)
    cranial = np.isin(lab, (L.CSF,) + L.VENTRICLES).astype(np.uint8)
    del lab
    truth = out / "truth"
    paths["spine_labels"] = write_image(union.to_image(spine), truth / "labels.nii.gz")
    paths["cranial_csf"] = write_image(union.to_image(cranial), truth / "cranial_csf.nii.gz")
    ml = float(np.prod(union.spacing)) / 1000.0
    edges, kinds, names = _levels()
    info = {
        "description": "BrainMesh spine phantom: four overlapping T2 stations and the truth on the stitched grid",
        "coordinates": "LPS millimetres; the stitched grid is station 1's lattice (station 1 has no offset)",
        "spacing_mm": s,
        "stations": [{"station": i + 1, "file": f"T2_station{i + 1}.nii.gz",
                      "region": ("brain", "cervical-thoracic", "thoracic-lumbar", "lumbar-sacral")[i],
                      "table_offset_mm": np.round(off, 6).tolist(),
                      "correction_mm": np.round(offsets[0] - off, 6).tolist(),
                      "gain": round(float(gn), 6), "true_origin_mm": list(g.origin), "size": list(g.size)}
                     for i, (g, off, gn) in enumerate(zip(grids, offsets, gains))],
        "stitched_grid": {"origin_mm": list(union.origin), "spacing_mm": list(union.spacing),
                          "size": list(union.size)},
        "foramen_magnum_mm": np.round(geo.point(0.0), 4).tolist(),
        "conus_tip_mm": np.round(geo.point(CONUS_TIP_S), 4).tolist(),
        "sac_end_mm": np.round(geo.point(SAC_END_S), 4).tolist(),
        "cord_length_mm": CONUS_TIP_S,
        "canal_length_mm": round(geo.length, 3),
        "levels": {n: round(float(edges[2 * j]), 2) for j, n in enumerate(names)},
        "volumes_ml": {"spinal_cord": round(float((spine == L.SPINAL_CORD).sum()) * ml, 3),
                       "spinal_csf": round(float((spine == L.SPINAL_CSF).sum()) * ml, 3),
                       "cranial_csf": round(float(cranial.sum()) * ml, 3)},
        "reference_spinal_csf_ml": {"hsu2015_reported": 103.0, "hsu2015_measured": 112.6},
    }
    paths["stations"] = write_text(truth / "stations.json", json.dumps(info, indent=2) + "\n")
    progress(1.0, "spine written")
    return paths
