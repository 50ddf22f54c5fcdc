"""Smooth cubic curves through vessel centerlines: a cubic B-spline of (x, y, z, radius) per segment.

Centerlines from voxel data zig-zag by a fraction of a voxel; a hexahedral mesh swept along
them would inherit the kinks. Each segment is approximated by a smoothing cubic B-spline
(a chain of cubic Bezier pieces, :func:`bezier_pieces`) of its points and radii
(FITPACK's parametric smoothing spline, ``scipy.interpolate.splprep``), with the smoothing
chosen as the largest that keeps every input point within ``max_deviation_fraction`` of its
local radius (position and radius alike). The curve is then parameterized by arc length in
mm, so sections can be placed at even spacing. Rotation-minimizing frames along the curve
(double reflection, Wang et al. 2008) keep swept cross-sections from twisting.

References
----------
Dierckx P. Algorithms for smoothing data with periodic and parametric splines. Computer
Graphics and Image Processing 1982, 20(2):171-184. doi:10.1016/0146-664X(82)90043-0
Wang W, Juettler B, Zheng D, Liu Y. Computation of rotation minimizing frames. ACM Trans
Graph 2008, 27(1):2. doi:10.1145/1330511.1330513
Hsu C-Y et al. Technologies 2015, 3(2):126-141. doi:10.3390/technologies3020126
"""

from dataclasses import dataclass
from typing import List

import numpy as np
from scipy.interpolate import insert, splev, splprep


@dataclass
class SegmentCurve:
    """A smooth centerline with radius, parameterized by arc length s in [0, length_mm].

    Attributes
    ----------
    tck : tuple
        FITPACK spline of (x, y, z, radius) in its own parameter u in [0, 1].
    length_mm : float
        Arc length of the spline.
    max_deviation_fraction : float
        Largest distance from an input point to the curve (at its parameter), over its radius.
    """

    tck: tuple
    length_mm: float
    max_deviation_fraction: float
    _s_table: np.ndarray
    _u_table: np.ndarray

    def _u(self, s):
        return np.interp(np.asarray(s, float), self._s_table, self._u_table)

    def point(self, s) -> np.ndarray:
        """Centerline points (m, 3) in mm at arc lengths *s* (mm)."""
        v = np.array(splev(self._u(np.atleast_1d(s)), self.tck))
        return v[:3].T

    def radius(self, s) -> np.ndarray:
        """Radius (m,) in mm at arc lengths *s* (mm)."""
        return np.array(splev(self._u(np.atleast_1d(s)), self.tck))[3]

    def curvature(self, s) -> np.ndarray:
        """Curvature (1/mm) at arc lengths *s* (mm)."""
        u = self._u(np.atleast_1d(s))
        d1 = np.array(splev(u, self.tck, der=1))[:3].T
        d2 = np.array(splev(u, self.tck, der=2))[:3].T
        return np.linalg.norm(np.cross(d1, d2), axis=1) / np.linalg.norm(d1, axis=1) ** 3

    def tangent(self, s) -> np.ndarray:
        """Unit tangents (m, 3) at arc lengths *s* (mm), pointing from start to end."""
        d = np.array(splev(self._u(np.atleast_1d(s)), self.tck, der=1))[:3].T
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def fit_segment(points_mm: np.ndarray, radii_mm: np.ndarray, max_deviation_fraction: float = 0.1) -> SegmentCurve:
    """Fit a smoothing cubic B-spline to a centerline polyline and its radii.

    Parameters
    ----------
    points_mm : ndarray, shape (n, 3)
        Centerline points (mm), n >= 2.
    radii_mm : ndarray, shape (n,)
        Radius at each point (mm).
    max_deviation_fraction : float
        The fit stays within this fraction of the local radius of every input point.

    Returns
    -------
    SegmentCurve
    """
    p = np.asarray(points_mm, float)
    r = np.asarray(radii_mm, float)
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], steps > 1e-9])
    p, r = p[keep], r[keep]
    if len(p) < 4:            # too few points for a cubic: resample the polyline
        t0 = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        t = np.linspace(0, t0[-1], 5)
        p = np.c_[[np.interp(t, t0, p[:, i]) for i in range(3)]].T
        r = np.interp(t, t0, r)
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    u = arc / arc[-1]
    data = np.vstack([p.T, r])
    w = np.ones(len(p))
    w[[0, -1]] = 100.0                          # keep the ends on the junction nodes
    tol = max_deviation_fraction * r
    s_try = len(p) * float(np.mean(tol)) ** 2
    best = None
    for _ in range(8):
        tck, _ = splprep(data, u=u, w=w, k=3, s=s_try)
        dev = np.linalg.norm(np.array(splev(u, tck)) - data, axis=0)
        if np.all(dev <= tol):
            best = (tck, float(np.max(dev / r)))
            break
        s_try /= 4.0
    if best is None:
        tck, _ = splprep(data, u=u, k=3, s=0.0)
        dev = np.linalg.norm(np.array(splev(u, tck)) - data, axis=0)
        best = (tck, float(np.max(dev / r)))
    tck = best[0]
    uu = np.linspace(0.0, 1.0, 20 * len(p) + 50)
    xyz = np.array(splev(uu, tck))[:3].T
    s_tab = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
    return SegmentCurve(tck=tck, length_mm=float(s_tab[-1]), max_deviation_fraction=best[1],
                        _s_table=s_tab, _u_table=uu)


def fit_segment_for_sweep(points_mm: np.ndarray, radii_mm: np.ndarray, max_deviation_fraction: float = 0.25,
                          max_bend: float = 0.6, keep_volume: bool = True) -> SegmentCurve:
    """Fit as :func:`fit_segment`, smoothing more where needed so a swept disk cannot fold.

    A disk of radius r swept along a curve of curvature k folds on the inner side when
    k r >= 1; the deviation allowed is doubled (up to 4x) until max(k r) < *max_bend*.

    With *keep_volume*, the radius of the curve is scaled so that its tube, int pi r^2 ds
    along the smooth curve, has the volume of the tube of the input polyline and radii:
    smoothing shortens a zig-zag centerline (by 1-2 % on TOF centerlines) and evens out
    the radii, and the mesh should hold the volume the centerline model (and the network
    flow model built on it) describes.
    """
    frac = max_deviation_fraction
    for _ in range(3):
        curve = fit_segment(points_mm, radii_mm, frac)
        s = np.linspace(0.0, curve.length_mm, 200)
        if np.max(curve.curvature(s) * curve.radius(s)) < max_bend:
            break
        frac *= 2.0
    if keep_volume:
        p, r = np.asarray(points_mm, float), np.asarray(radii_mm, float)
        ds = np.linalg.norm(np.diff(p, axis=0), axis=1)
        # a frustum per polyline piece: pi/3 (r0^2 + r0 r1 + r1^2) ds
        v_poly = float(np.sum(np.pi / 3 * (r[:-1] ** 2 + r[:-1] * r[1:] + r[1:] ** 2) * ds))
        s = np.linspace(0.0, curve.length_mm, 400)
        rs = curve.radius(s)
        v_fit = float(np.sum(np.pi / 3 * (rs[:-1] ** 2 + rs[:-1] * rs[1:] + rs[1:] ** 2) * np.diff(s)))
        if v_fit > 0 and v_poly > 0:
            t, c, k = curve.tck
            c = [np.asarray(ci, float).copy() for ci in c]
            c[3] = c[3] * np.sqrt(v_poly / v_fit)
            curve.tck = (t, c, k)
    return curve


def bezier_pieces(curve: SegmentCurve) -> List[np.ndarray]:
    """The cubic Bezier pieces of the curve's B-spline: a list of (4, 4) control points (x, y, z, r).

    Obtained by inserting every interior knot until it has multiplicity 3 (Boehm's algorithm,
    ``scipy.interpolate.insert``); piece i is controlled by points 3i .. 3i+3.
    """
    t, c, k = curve.tck
    tck = (t, [np.asarray(ci) for ci in c], k)
    interior = np.unique(t[k + 1:-k - 1])
    for knot in interior:
        mult = int(np.sum(np.isclose(tck[0], knot)))
        if mult < 3:
            tck = insert(knot, tck, m=3 - mult)
    ctrl = np.array(tck[1]).T[: len(tck[0]) - 4]
    n_pieces = (len(ctrl) - 1) // 3
    return [ctrl[3 * i:3 * i + 4] for i in range(n_pieces)]


def rotation_minimizing_frames(points: np.ndarray, tangents: np.ndarray, first_normal: np.ndarray) -> np.ndarray:
    """Normals of the rotation-minimizing frame along a sampled curve (double reflection method).

    Parameters
    ----------
    points, tangents : ndarray, shape (m, 3)
        Curve samples and unit tangents.
    first_normal : ndarray, shape (3,)
        Reference direction at the first sample (made normal to the first tangent).

    Returns
    -------
    ndarray, shape (m, 3)
        Unit normals; the binormal is cross(tangent, normal).
    """
    m = len(points)
    nrm = np.zeros((m, 3))
    r0 = first_normal - np.dot(first_normal, tangents[0]) * tangents[0]
    nrm[0] = r0 / np.linalg.norm(r0)
    for i in range(m - 1):
        v1 = points[i + 1] - points[i]
        c1 = np.dot(v1, v1)
        if c1 < 1e-24:
            nrm[i + 1] = nrm[i]
            continue
        rl = nrm[i] - (2.0 / c1) * np.dot(v1, nrm[i]) * v1
        tl = tangents[i] - (2.0 / c1) * np.dot(v1, tangents[i]) * v1
        v2 = tangents[i + 1] - tl
        c2 = np.dot(v2, v2)
        ri = rl - (2.0 / c2) * np.dot(v2, rl) * v2 if c2 > 1e-24 else rl
        ri = ri - np.dot(ri, tangents[i + 1]) * tangents[i + 1]
        nrm[i + 1] = ri / np.linalg.norm(ri)
    return nrm
