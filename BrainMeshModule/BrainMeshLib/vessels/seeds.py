"""User seeds ("seed here"): points that start the vessel segmentation where automatic seeding missed.

The automatic seeds are the largest, brightest tubes; a faint vessel that no seeded vessel
connects to is never reached by the fast-marching front and is left out. A user seed is a
point in LPS millimetres (Slicer: a markups fiducial list, .mrk.json) placed inside such a
vessel: it joins the seeds of its system (arteries by default, veins when the point is
labelled so), the front starts there too, and the connected piece it reaches is kept in the
tree even when it does not touch the rest.

References
----------
Sethian JA. A fast marching level set method for monotonically advancing fronts.
PNAS 1996;93(4):1591-1595. doi:10.1073/pnas.93.4.1591
Slicer markups JSON schema: https://github.com/Slicer/Slicer/tree/main/Modules/Loadable/Markups/Resources/Schema
"""

from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.markups import read_markups_document

#: the systems a seed can start
SYSTEMS = ("artery", "vein")

Seed = Tuple[float, float, float, str]


def normalise_seeds(seeds_lps: Optional[Sequence]) -> List[Seed]:
    """[(x, y, z, system)] from points (x, y, z) or (x, y, z, "artery" | "vein"); InputError on bad ones."""
    out: List[Seed] = []
    for k, s in enumerate(seeds_lps or []):
        s = tuple(s)
        system = "artery"
        if len(s) == 4:
            system = str(s[3]).strip().lower()
            s = s[:3]
        if len(s) != 3 or system not in SYSTEMS:
            raise InputError(f"seed {k + 1}: give (x, y, z) in LPS mm, optionally with system 'artery' or 'vein'")
        try:
            p = tuple(float(v) for v in s)
        except (TypeError, ValueError):
            raise InputError(f"seed {k + 1}: coordinates {s!r} are not numbers") from None
        if not np.all(np.isfinite(p)):
            raise InputError(f"seed {k + 1}: coordinates {p} are not finite")
        out.append((p[0], p[1], p[2], system))
    return out


def read_seed_points(path: Union[str, Path], with_system: bool = False) -> list:
    """Seed points of a Slicer markups fiducial file (.mrk.json), in LPS mm.

    Every control point of every markup with a "position" is a seed; a file in RAS
    ("coordinateSystem": "RAS") is converted to LPS. A point whose label or description
    starts with "vein" seeds the veins, any other the arteries.

    Parameters
    ----------
    path : str or Path
        The .mrk.json file.
    with_system : bool
        Return (x, y, z, system) instead of (x, y, z).

    Returns
    -------
    list of (x, y, z) (or (x, y, z, system)) tuples, LPS mm. InputError when the file is not
    markups JSON or holds no control point.
    """
    what = "--seeds"
    document = read_markups_document(path, what)
    points = []
    for markup in document["markups"]:
        system = str(markup.get("coordinateSystem", "LPS")).upper()
        if system not in ("LPS", "RAS"):
            raise InputError(f"{what}: {path}: coordinate system {system!r}; LPS or RAS expected")
        flip = np.array([-1.0, -1.0, 1.0]) if system == "RAS" else np.ones(3)
        for cp in markup.get("controlPoints", []) or []:
            if "position" not in cp:
                continue
            try:
                p = np.array(cp["position"], float).reshape(3) * flip
            except (TypeError, ValueError):
                raise InputError(f"{what}: {path}: control point {cp.get('label', '?')!r} has no 3D position") from None
            vessel = "vein" if any(str(cp.get(k, "")).strip().lower().startswith("vein")
                                   for k in ("label", "description")) else "artery"
            points.append((float(p[0]), float(p[1]), float(p[2]), vessel) if with_system
                          else (float(p[0]), float(p[1]), float(p[2])))
    if not points:
        raise InputError(f"{what}: {path}: no control point with a position")
    return points


def seeds_on_grid(points_lps: Sequence[Sequence[float]], grid: sitk.Image, what: str,
                  transform: Optional[sitk.Transform] = None, radius_mm: float = 1.0) -> sitk.Image:
    """A seed image on *grid*: a small ball around each point; InputError for a point outside.

    Parameters
    ----------
    points_lps : (x, y, z) in LPS mm of the output frame.
    grid : the image the system is segmented on (MRA or MRV).
    what : the image's role in messages ("MRA").
    transform : maps output-frame points to *grid* points (None: the same frame).
    radius_mm : radius of the seed ball (at least one voxel).

    Returns
    -------
    sitk.Image uint8 on *grid*, 1 at seed voxels.
    """
    arr = np.zeros(grid.GetSize()[::-1], np.uint8)
    size = np.array(grid.GetSize())
    sp = np.array(grid.GetSpacing())
    half = np.maximum(1, np.ceil(radius_mm / sp)).astype(int)
    for p in points_lps:
        q = transform.TransformPoint(tuple(map(float, p))) if transform is not None else tuple(map(float, p))
        idx = np.array(grid.TransformPhysicalPointToContinuousIndex(q))
        if np.any(idx < -0.5) or np.any(idx > size - 0.5):
            raise InputError(f"seed ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm LPS lies outside the {what}")
        c = np.clip(np.round(idx).astype(int), 0, size - 1)
        lo, hi = np.maximum(c - half, 0), np.minimum(c + half + 1, size)
        g = np.stack(np.meshgrid(*[np.arange(lo[k], hi[k]) for k in range(3)], indexing="ij"), -1)
        ball = (((g - idx) * sp) ** 2).sum(-1) <= max(radius_mm, float(sp.max())) ** 2
        sub = arr[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]]
        sub |= ball.transpose(2, 1, 0).astype(np.uint8)
    out = sitk.GetImageFromArray(arr)
    out.CopyInformation(grid)
    return out
