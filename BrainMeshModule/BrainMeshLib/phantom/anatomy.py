"""Anatomy of the digital head phantom: nested compartments built from signed distances.

Every compartment is an (approximate) signed distance field in millimetres, negative
inside, in *head coordinates* (LPS axes, origin at the centre of the cerebral cavity).
The inner skull is a smooth union of a cerebral and a posterior-fossa ellipsoid; skull,
scalp and subarachnoid CSF are offsets of it by smoothly varying thicknesses. The cortex:
a white-matter core (the brain hull shrunk by the cortical thickness, cut by sulcal slots
and by the interhemispheric fissure) is dilated by the cortical thickness with an exact
Euclidean distance map, so grey matter is equally thick everywhere and a sulcus between two
gyri keeps a thin sheet of CSF. The slots follow the zero sheets of a random band-limited
field on the sphere of directions, leaning and curving with depth. Ventricles, deep nuclei,
brainstem and cerebellum are ellipsoids and swept spheres. Vessels (labels 9, 10) come from
:mod:`BrainMeshLib.phantom.vessels` and override tissue inside their lumen.

Sizes follow adult references: scalp 4-7 mm and skull 5-8 mm (Hsu et al. 2015,
doi:10.3390/technologies3020126), cortical thickness 2.5-3.5 mm (Fischl & Dale 2000,
doi:10.1073/pnas.200033797), GM ~780 mL, WM ~470 mL, lateral ventricles ~16 mL, third
~0.9 mL, fourth ~1.8 mL. Extra-ventricular CSF is ~220 mL: the paper's ~30 mL is far below
real adults (150-250 mL), and a thinner sheet could not be resolved at 1 mm. The ellipsoid
distance is the first-order estimate k0 (k0 - 1) / k1 (I. Quilez, "ellipsoid SDF"),
exact on the surface.
"""

from dataclasses import dataclass, field
from typing import Tuple

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.labels import (ARTERIES, CSF, VEINS, FOURTH_VENTRICLE, GREY_MATTER, LATERAL_VENTRICLES, SCALP, SKULL,
                     THIRD_VENTRICLE, WHITE_MATTER)
from BrainMeshLib.core.masks import bounding_box


# ---------------------------------------------------------------- grids

@dataclass(frozen=True)
class Grid:
    """An axis-aligned (identity direction, LPS) voxel grid; arrays are indexed [z, y, x]."""
    origin: Tuple[float, float, float]     # physical point of voxel (0, 0, 0), mm
    spacing: Tuple[float, float, float]    # mm, (x, y, z)
    size: Tuple[int, int, int]             # voxels, (x, y, z)

    @property
    def shape(self) -> Tuple[int, int, int]:
        return (self.size[2], self.size[1], self.size[0])

    def axis(self, i: int) -> np.ndarray:
        return (self.origin[i] + self.spacing[i] * np.arange(self.size[i])).astype(np.float64)

    def reference_image(self, pixel=sitk.sitkUInt8) -> sitk.Image:
        img = sitk.Image([int(s) for s in self.size], pixel)
        img.SetOrigin(tuple(float(o) for o in self.origin))
        img.SetSpacing(tuple(float(s) for s in self.spacing))
        return img

    def to_image(self, array: np.ndarray) -> sitk.Image:
        img = sitk.GetImageFromArray(array)
        img.SetOrigin(tuple(float(o) for o in self.origin))
        img.SetSpacing(tuple(float(s) for s in self.spacing))
        return img

    def box_slices(self, lo, hi) -> Tuple[slice, slice, slice]:
        """Index slices [z, y, x] of the voxels whose centres lie in the physical box [lo, hi]."""
        sl = []
        for i in (2, 1, 0):
            a = int(np.floor((lo[i] - self.origin[i]) / self.spacing[i]))
            b = int(np.ceil((hi[i] - self.origin[i]) / self.spacing[i])) + 1
            sl.append(slice(max(a, 0), max(min(b, self.size[i]), 0)))
        return tuple(sl)

    def coords(self, sl) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Broadcastable physical coordinates (Z, Y, X) of the voxels in slices *sl* [z, y, x]."""
        z = self.axis(2)[sl[0]].astype(np.float32)[:, None, None]
        y = self.axis(1)[sl[1]].astype(np.float32)[None, :, None]
        x = self.axis(0)[sl[2]].astype(np.float32)[None, None, :]
        return z, y, x


# ---------------------------------------------------------------- distance primitives

def sdf_ellipsoid(x, y, z, center, radii):
    """Approximate signed distance (mm, negative inside) to an ellipsoid; exact on its surface."""
    a, b, c = radii
    px, py, pz = x - center[0], y - center[1], z - center[2]
    k0 = np.sqrt((px / a) ** 2 + (py / b) ** 2 + (pz / c) ** 2)
    k1 = np.sqrt((px / a ** 2) ** 2 + (py / b ** 2) ** 2 + (pz / c ** 2) ** 2)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def smooth_min(a, b, k_mm: float):
    """Polynomial smooth minimum (smooth union of two distance fields) with blend width k_mm."""
    h = np.maximum(k_mm - np.abs(a - b), 0.0) / k_mm
    return np.minimum(a, b) - h * h * k_mm * 0.25


def smooth_field(x, y, z, waves: np.ndarray):
    """A smooth random field in [-1, 1]: mean of cosines; *waves* rows are (kx, ky, kz, phase).

    With broadcast axes x (1, 1, nx), y (1, ny, 1), z (nz, 1, 1) it is evaluated separably,
    cos(a + b + c) = cos(a + b) cos(c) - sin(a + b) sin(c), at two products per voxel.
    """
    acc = 0.0
    for kx, ky, kz, ph in waves:
        kx, ky, kz, ph = float(kx), float(ky), float(kz), float(ph)
        ab = kx * x + ky * y
        c = kz * z + ph
        acc = acc + (np.cos(ab) * np.cos(c) - np.sin(ab) * np.sin(c))
    return acc / len(waves)


def random_waves(rng: np.random.Generator, n: int, wavelength_mm: float) -> np.ndarray:
    """*n* plane waves with random directions and phases, all of the given wavelength."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    k = 2 * np.pi / wavelength_mm
    return np.column_stack([d * k, rng.uniform(0, 2 * np.pi, n)]).astype(np.float64)


def capsule_depth(px, py, pz, a, b, ra: float, rb: float):
    """Depth (mm, positive inside) of points in a cone-sphere from a (radius ra) to b (rb)."""
    ab = b - a
    L2 = float(ab @ ab)
    t = ((px - a[0]) * ab[0] + (py - a[1]) * ab[1] + (pz - a[2]) * ab[2]) / max(L2, 1e-12)
    t = np.clip(t, 0.0, 1.0)
    dx = px - (a[0] + t * ab[0])
    dy = py - (a[1] + t * ab[1])
    dz = pz - (a[2] + t * ab[2])
    return (ra + t * (rb - ra)) - np.sqrt(dx * dx + dy * dy + dz * dz)


def rasterize_tubes(grid: Grid, tubes, floor: float = -4.0, want_id: bool = False):
    """Sweep spheres along polylines onto *grid*; only each capsule's bounding box is visited.

    Parameters
    ----------
    grid : the voxel grid (physical coordinates of *tubes* are in the same space).
    tubes : iterable of (points (N, 3) mm, radius_mm (N,) or scalar).
    floor : depth (mm) below which voxels are not written (array initial value).
    want_id : also return, per voxel, the index of the tube of largest depth (-1 if none).

    Returns
    -------
    depth : float32 array [z, y, x], radius minus distance to the nearest tube (mm), the
        maximum over tubes; > 0 inside a lumen.
    ids : int32 array [z, y, x] (only when *want_id*).
    """
    depth = np.full(grid.shape, floor, np.float32)
    ids = np.full(grid.shape, -1, np.int32) if want_id else None
    margin = -floor
    for k, (pts, rad) in enumerate(tubes):
        pts = np.asarray(pts, np.float64)
        rad = np.broadcast_to(np.asarray(rad, np.float64), (len(pts),))
        for i in range(len(pts) - 1):
            a, b = pts[i], pts[i + 1]
            r = max(rad[i], rad[i + 1]) + margin
            sl = grid.box_slices(np.minimum(a, b) - r, np.maximum(a, b) + r)
            if any(s.stop <= s.start for s in sl):
                continue
            z, y, x = grid.coords(sl)
            d = capsule_depth(x, y, z, a, b, rad[i], rad[i + 1]).astype(np.float32)
            sub = depth[sl]
            better = d > sub
            sub[better] = d[better]
            if want_id:
                ids[sl][better] = k
    return (depth, ids) if want_id else depth


# ---------------------------------------------------------------- the head

@dataclass
class Anatomy:
    """Shape parameters of one phantom head (head coordinates, mm), drawn from the seed."""
    cerebral_radii: Tuple[float, float, float]
    fossa_center: Tuple[float, float, float]
    fossa_radii: Tuple[float, float, float]
    union_blend_mm: float
    skull_mm: Tuple[float, float]           # (mean, amplitude) of skull thickness
    scalp_mm: Tuple[float, float]
    sas_mm: Tuple[float, float]             # subarachnoid CSF over the gyral crowns
    cortex_mm: float                        # grey-matter thickness
    sulcus_gap_mm: float                    # CSF width left in a sulcus
    sulcus_depth_mm: Tuple[float, float]    # (mean, amplitude)
    fold_wavelength_mm: float
    cerebellum_center: Tuple[float, float, float]
    cerebellum_radii: Tuple[float, float, float]
    folia_wavelength_mm: float
    tentorium_gap_mm: float
    waves_skull: np.ndarray = field(repr=False, default=None)
    waves_scalp: np.ndarray = field(repr=False, default=None)
    waves_sas: np.ndarray = field(repr=False, default=None)
    waves_depth: np.ndarray = field(repr=False, default=None)
    waves_fold: np.ndarray = field(repr=False, default=None)
    waves_folia: np.ndarray = field(repr=False, default=None)
    waves_tilt: np.ndarray = field(repr=False, default=None)

    # -- the inner skull (cranial cavity) ---------------------------------------
    def sdf_inner_skull(self, x, y, z):
        a = sdf_ellipsoid(x, y, z, (0.0, 0.0, 0.0), self.cerebral_radii)
        b = sdf_ellipsoid(x, y, z, self.fossa_center, self.fossa_radii)
        return smooth_min(a, b, self.union_blend_mm)

    def skull_thickness(self, x, y, z):
        m, amp = self.skull_mm
        return m + amp * smooth_field(x, y, z, self.waves_skull)

    def scalp_thickness(self, x, y, z):
        m, amp = self.scalp_mm
        return m + amp * smooth_field(x, y, z, self.waves_scalp)

    def sas_thickness(self, x, y, z):
        m, amp = self.sas_mm
        return m + amp * smooth_field(x, y, z, self.waves_sas)

    def head_box(self) -> Tuple[np.ndarray, np.ndarray]:
        """Bounding box (head coordinates, mm) of the scalp surface, with 2 mm to spare."""
        out = self.skull_mm[0] + self.skull_mm[1] + self.scalp_mm[0] + self.scalp_mm[1] + 2.0
        c = np.array(self.cerebral_radii)
        fc, fr = np.array(self.fossa_center), np.array(self.fossa_radii)
        lo = np.minimum(-c, fc - fr) - out
        hi = np.maximum(c, fc + fr) + out
        return lo, hi

    def cavity_box(self) -> Tuple[np.ndarray, np.ndarray]:
        c = np.array(self.cerebral_radii)
        fc, fr = np.array(self.fossa_center), np.array(self.fossa_radii)
        return np.minimum(-c, fc - fr), np.maximum(c, fc + fr)


def draw_anatomy(rng: np.random.Generator) -> Anatomy:
    """Draw one adult head from *rng* (sizes jittered by a few percent around the means)."""
    j = lambda v, f=0.03: float(v * (1 + rng.uniform(-f, f)))  # noqa: E731
    return Anatomy(
        cerebral_radii=(j(69.0), j(87.0), j(59.0)),
        fossa_center=(0.0, 36.0, -40.0),
        fossa_radii=(j(50.0), j(36.0), j(28.0)),
        union_blend_mm=12.0,
        skull_mm=(6.5, 1.0),
        scalp_mm=(5.5, 1.0),
        sas_mm=(1.3, 0.3),
        cortex_mm=3.0,
        sulcus_gap_mm=1.3,
        sulcus_depth_mm=(18.5, 4.0),
        fold_wavelength_mm=j(11.0, 0.05),
        cerebellum_center=(0.0, 40.0, -46.0),
        cerebellum_radii=(j(52.0), j(34.0), j(28.0)),
        folia_wavelength_mm=12.0,
        tentorium_gap_mm=1.6,
        waves_skull=random_waves(rng, 4, 140.0),
        waves_scalp=random_waves(rng, 4, 140.0),
        waves_sas=random_waves(rng, 4, 110.0),
        waves_depth=random_waves(rng, 4, 90.0),
        waves_fold=random_waves(rng, 14, 2 * np.pi),   # unit directions; scaled per use
        waves_folia=random_waves(rng, 10, 2 * np.pi),
        waves_tilt=random_waves(rng, 9, 70.0),
    )


# ---------------------------------------------------------------- deep structures

#: lateral ventricle centre line (right side, x > 0 is left in LPS: mirrored for the left)
#: frontal horn -> body -> atrium -> temporal horn, with radii (mm)
_LATERAL_VENTRICLE = np.array([
    # x,    y,     z,    r
    [10.0, -30.0, 8.0, 3.6],
    [11.0, -18.0, 14.0, 4.2],
    [12.0, -4.0, 16.0, 4.0],
    [14.0, 10.0, 14.0, 3.9],
    [18.0, 22.0, 8.0, 4.3],
    [22.0, 28.0, -2.0, 4.6],    # atrium
    [26.0, 22.0, -12.0, 3.4],
    [28.0, 10.0, -20.0, 2.6],
    [28.0, -2.0, -25.0, 2.1],
    [27.0, -10.0, -27.0, 1.8],  # tip of the temporal horn
])

_BRAINSTEM = np.array([
    # x,   y,    z,    r        midbrain -> pons -> medulla
    [0.0, 12.0, -8.0, 9.0],
    [0.0, 14.0, -20.0, 11.0],
    [0.0, 16.0, -32.0, 12.0],
    [0.0, 20.0, -45.0, 9.0],
    [0.0, 24.0, -56.0, 7.0],
])

#: (name, centre, radii, label) of the solid deep structures
_DEEP = [
    ("third_ventricle", (0.0, 2.0, -4.0), (2.3, 11.0, 8.5), THIRD_VENTRICLE),
    ("fourth_ventricle", (0.0, 27.0, -34.0), (8.8, 4.4, 11.4), FOURTH_VENTRICLE),
    ("R_thalamus", (-8.5, 6.0, 0.0), (6.0, 14.0, 7.5), GREY_MATTER),
    ("L_thalamus", (8.5, 6.0, 0.0), (6.0, 14.0, 7.5), GREY_MATTER),
    ("R_lentiform", (-23.0, -4.0, -2.0), (5.5, 13.0, 9.0), GREY_MATTER),
    ("L_lentiform", (23.0, -4.0, -2.0), (5.5, 13.0, 9.0), GREY_MATTER),
]

#: white matter joining brainstem and cerebellum around the fourth ventricle
_PEDUNCLES = ((0.0, 27.0, -34.0), (15.0, 11.0, 16.0))
#: where the hemispheres are joined (corpus callosum, diencephalon): no fissure there
_BRIDGE = ((0.0, 4.0, -8.0), (40.0, 26.0))   # centre, (half-length y, half-height z)
#: basal cistern around the circle of Willis (CSF; the brainstem passes through)
_CISTERN = ((0.0, -4.0, -47.0), (24.0, 20.0, 9.0))


def lateral_ventricle_tubes():
    """Centre lines and radii (mm) of the two C-shaped lateral ventricles (head coordinates)."""
    right = _LATERAL_VENTRICLE.copy()
    right[:, 3] *= 1.25
    right[:, 0] *= -1.0
    left = _LATERAL_VENTRICLE.copy()
    left[:, 3] *= 1.25
    return [(smooth_polyline(p[:, :3]), smooth_polyline(p[:, 3:])[:, 0]) for p in (right, left)]


def brainstem_tube():
    return smooth_polyline(_BRAINSTEM[:, :3]), smooth_polyline(_BRAINSTEM[:, 3:])[:, 0]


def smooth_polyline(p: np.ndarray, per_segment: int = 6) -> np.ndarray:
    """Catmull-Rom interpolation through the rows of *p* (a smooth curve through them)."""
    p = np.asarray(p, np.float64)
    ext = np.vstack([2 * p[0] - p[1], p, 2 * p[-1] - p[-2]])
    out = []
    t = np.linspace(0, 1, per_segment, endpoint=False)[:, None]
    for i in range(1, len(ext) - 2):
        p0, p1, p2, p3 = ext[i - 1], ext[i], ext[i + 1], ext[i + 2]
        out.append(0.5 * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * t ** 3))
    out.append(p[-1:])
    return np.vstack(out)


def _paint_ellipsoid(grid: Grid, array: np.ndarray, center, radii, value, inflate_mm=0.0):
    c, r = np.array(center), np.array(radii) + inflate_mm
    sl = grid.box_slices(c - r, c + r)
    z, y, x = grid.coords(sl)
    inside = sdf_ellipsoid(x, y, z, c, r) <= 0
    array[sl][inside] = value


# ---------------------------------------------------------------- the label map

def _fold_distance(an: Anatomy, x, y, z, center, wavelength_mm, waves, depth_mm=None, tilt=None):
    """Distance (mm) to the nearest sulcal sheet: zero set of a band-limited field on the sphere.

    The field f is evaluated on the sphere of radius R0 around *center*; the lateral distance
    at radius r is (r / R0) |f| / |grad_t f| (first order), grad_t the tangential gradient.
    With *tilt* (rows (kx, ky, kz, phase), three per component of a smooth tangent field w)
    the direction is moved to u + 0.007 depth_mm w(u) before f is read, so that the sheets
    lean and curve with depth instead of running straight to the centre.
    """
    r0 = 60.0
    k = 2 * np.pi / wavelength_mm
    px, py, pz = x - center[0], y - center[1], z - center[2]
    r = np.sqrt(px * px + py * py + pz * pz) + 1e-6
    ux, uy, uz = px / r, py / r, pz / r
    if tilt is not None and depth_mm is not None:
        a = 0.007 * depth_mm
        w = [smooth_field(ux * r0, uy * r0, uz * r0, tilt[3 * c:3 * c + 3]) for c in range(3)]
        ux, uy, uz = ux + a * w[0], uy + a * w[1], uz + a * w[2]
        n = np.sqrt(ux * ux + uy * uy + uz * uz)
        ux, uy, uz = ux / n, uy / n, uz / n
    f = 0.0
    gx = gy = gz = 0.0
    for dx, dy, dz, ph in waves:
        kx, ky, kz, ph = float(dx * k), float(dy * k), float(dz * k), float(ph)
        arg = (kx * ux + ky * uy + kz * uz) * r0 + ph
        f = f + np.cos(arg)
        s = np.sin(arg)
        gx = gx - kx * s
        gy = gy - ky * s
        gz = gz - kz * s
    radial = gx * ux + gy * uy + gz * uz
    gx, gy, gz = gx - radial * ux, gy - radial * uy, gz - radial * uz
    gt = np.sqrt(gx * gx + gy * gy + gz * gz) + 1e-6
    return np.abs(f) / gt * (r / r0)


def label_map(an: Anatomy, grid: Grid, vessels=(), sheath_mm: float = 0.5,
              chunk: int = 24, progress=None) -> np.ndarray:
    """Rasterize the head onto *grid* (head coordinates) as a uint8 label map [z, y, x].

    Parameters
    ----------
    an : the anatomy.
    grid : voxel grid in head coordinates (spacing_mm should be <= 1 for sulci to show).
    vessels : iterable of (points (N, 3), radius_mm (N,), label) tubes; their lumen
        overrides tissue and a *sheath_mm* layer of grey matter around them becomes CSF.
    chunk : z-slices evaluated at a time (bounds memory).
    progress : optional callable(fraction, message).

    Returns
    -------
    uint8 array [z, y, x] of label values (labels.py).
    """
    say = progress or (lambda f, m="": None)
    T = an.cortex_mm
    half_slot = T + 0.5 * an.sulcus_gap_mm
    labels = np.zeros(grid.shape, np.uint8)
    domain = np.zeros(grid.shape, bool)      # brain tissue may exist here
    core = np.zeros(grid.shape, bool)        # white-matter core (dilated into grey matter)
    cb_c, cb_r = np.array(an.cerebellum_center), np.array(an.cerebellum_radii)
    nz = grid.shape[0]
    for z0 in range(0, nz, chunk):
        sl = (slice(z0, min(z0 + chunk, nz)), slice(None), slice(None))
        z, y, x = grid.coords(sl)
        ic = an.sdf_inner_skull(x, y, z)
        sk = an.skull_thickness(x, y, z)
        lab = np.zeros(ic.shape, np.uint8)
        lab[ic <= sk + an.scalp_thickness(x, y, z)] = SCALP
        lab[ic <= sk] = SKULL
        lab[ic <= 0] = CSF
        labels[sl] = lab
        hull = ic + an.sas_thickness(x, y, z)          # brain hull, negative inside
        del sk, lab
        cb = sdf_ellipsoid(x, y, z, cb_c, cb_r)
        cist = sdf_ellipsoid(x, y, z, _CISTERN[0], _CISTERN[1])
        cerebrum = np.maximum(np.maximum(hull, -(cb - an.tentorium_gap_mm)), -cist)
        cerebellum = np.maximum(hull, cb)
        dom = (cerebrum <= 0) | (cerebellum <= 0)
        # white-matter core of the cerebrum: shrunken hull cut by sulci and the fissure
        depth = an.sulcus_depth_mm[0] + an.sulcus_depth_mm[1] * smooth_field(x, y, z, an.waves_depth)
        cor = cerebrum <= -T
        shell = cor & (cerebrum > -(T + depth))
        idx = np.nonzero(shell)
        if idx[0].size:
            dist = _fold_distance(an, x[0, 0, idx[2]], y[0, idx[1], 0], z[idx[0], 0, 0],
                                  (0.0, 0.0, 0.0), an.fold_wavelength_mm, an.waves_fold,
                                  depth_mm=-cerebrum[idx] - T, tilt=an.waves_tilt)
            cor[idx[0][dist < half_slot], idx[1][dist < half_slot], idx[2][dist < half_slot]] = False
        bridge = ((y - _BRIDGE[0][1]) / _BRIDGE[1][0]) ** 2 + ((z - _BRIDGE[0][2]) / _BRIDGE[1][1]) ** 2 <= 1
        cor &= ~((np.abs(x) < half_slot) & ~bridge)
        dom &= ~((np.abs(x) < 0.5 * an.sulcus_gap_mm) & ~bridge & (cerebrum <= 0))
        # cerebellum: grey-matter cortex over a folded white core (folia)
        cbc = cerebellum <= -T
        shell = cbc & (cerebellum > -(T + 8.0))
        idx = np.nonzero(shell)
        if idx[0].size:
            dist = _fold_distance(an, x[0, 0, idx[2]], y[0, idx[1], 0], z[idx[0], 0, 0],
                                  an.cerebellum_center, an.folia_wavelength_mm, an.waves_folia)
            cbc[idx[0][dist < half_slot], idx[1][dist < half_slot], idx[2][dist < half_slot]] = False
        domain[sl] = dom
        core[sl] = cor | cbc
        del ic, hull, cb, cist, cerebrum, cerebellum, depth
        say(0.5 * min(z0 + chunk, nz) / nz, "compartments")
    # brainstem and peduncles: white matter with a grey coat; they pass the tentorium and cistern
    bs_pts, bs_r = brainstem_tube()
    bs = rasterize_tubes(grid, [(bs_pts, bs_r)], floor=-T - 1)
    domain |= bs > 0
    core |= bs > T
    ped_c, ped_r = _PEDUNCLES
    ped = np.zeros(grid.shape, np.uint8)
    _paint_ellipsoid(grid, ped, ped_c, ped_r, 1, inflate_mm=T)
    domain |= ped > 0
    ped[:] = 0
    _paint_ellipsoid(grid, ped, ped_c, ped_r, 1)
    core |= ped > 0
    # deep structures belong to the core (no cortex grows around them)
    deep = np.zeros(grid.shape, np.uint8)
    for pts, rad in lateral_ventricle_tubes():
        lv = rasterize_tubes(grid, [(pts, rad)], floor=-1.0)
        deep[lv > 0] = LATERAL_VENTRICLES
    for _name, c, r, value in _DEEP:
        _paint_ellipsoid(grid, deep, c, r, value)
    core |= deep > 0
    core &= domain
    say(0.6, "cortex")
    # grey matter: every domain voxel within the cortical thickness of the white core
    box = bounding_box(domain, 0)[0]
    core_img = sitk.GetImageFromArray(core[box].astype(np.uint8))
    core_img.SetSpacing(tuple(float(s) for s in grid.spacing))
    dmap = sitk.GetArrayFromImage(sitk.SignedMaurerDistanceMap(
        core_img, insideIsPositive=False, squaredDistance=False, useImageSpacing=True))
    sub = labels[box]
    sub[domain[box] & (dmap <= T)] = GREY_MATTER
    del dmap, core_img
    labels[core] = WHITE_MATTER
    labels[deep > 0] = deep[deep > 0]
    say(0.8, "vessels")
    vessels = list(vessels)
    if vessels:
        for value in sorted({v[2] for v in vessels}):
            depth = rasterize_tubes(grid, [(p, r) for p, r, v in vessels if v == value],
                                    floor=-sheath_mm - 0.01)
            sheath = (depth > -sheath_mm) & (labels == GREY_MATTER)
            labels[sheath] = CSF
            labels[depth > 0] = value
    say(1.0, "labels")
    return labels


def enforce_nesting(labels: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Repair the few voxels where sampling broke the nesting (face neighbours).

    Skull touching a vessel becomes CSF (the vessel keeps its lumen); white matter touching CSF/skull/scalp/background becomes grey matter; grey matter
    touching skull/scalp/background becomes CSF; CSF touching scalp/background becomes skull
    and CSF touching a ventricle grey matter;
    skull touching background becomes scalp. Applied on the truth grid after subsampling.
    """
    from scipy import ndimage
    rules = [(SKULL, (ARTERIES, VEINS), CSF),
             (WHITE_MATTER, (0, SCALP, SKULL, CSF), GREY_MATTER),
             (GREY_MATTER, (0, SCALP, SKULL), CSF),
             (CSF, (0, SCALP), SKULL),
             (CSF, (LATERAL_VENTRICLES, THIRD_VENTRICLE, FOURTH_VENTRICLE), GREY_MATTER),
             (SKULL, (0,), SCALP)]
    st = ndimage.generate_binary_structure(3, 1)
    for _ in range(iterations):
        changed = 0
        for value, bad, new in rules:
            near = ndimage.binary_dilation(np.isin(labels, bad), st)
            fix = near & (labels == value)
            n = int(fix.sum())
            if n:
                labels[fix] = new
                changed += n
        if not changed:
            break
    return labels
