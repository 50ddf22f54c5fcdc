"""Branch table: per-segment metrics of the vessel graph, and the volumes of the two systems.

The centerlines (one polyline per segment, node to node) become a graph
(:class:`BrainMeshLib.vessels.graph.VesselGraph`): nodes at bifurcations and terminals, segments
between them. Each segment is described by its length, its length-weighted mean and
minimum radius (maximal inscribed sphere), its tortuosity (arc length over chord) and its
kind: bifurcation-bifurcation, bifurcation-terminal or terminal-terminal. These are the
rows of branches.tsv (docs/DESIGN.md). Hsu et al. (2015) measured about 36 mL of arteries and
36 mL of veins in their subject (45 and 70 mL reported in the literature).

References
----------
Hsu CY, Ghaffari M, Alaraj A, Flannery M, Zhou XJ, Linninger A. Medical image processing for
fully integrated subject specific whole brain mesh generation. Technologies 2015;3(2):126-141.
doi:10.3390/technologies3020126
Bullitt E, Gerig G, Pizer SM, Lin W, Aylward SR. Measuring tortuosity of the intracerebral
vasculature from MRA images. IEEE Trans Med Imaging 2003;22(9):1163-1171.
doi:10.1109/TMI.2003.816964
"""

from pathlib import Path
from typing import Dict, List

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core import labels as L
from BrainMeshLib.io.tables import write_table_tsv
from BrainMeshLib.vessels.graph import VesselGraph


#: branches.tsv columns of docs/DESIGN.md, in order
COLUMNS = ("branch_id", "system", "start_node", "end_node", "kind", "length_mm",
           "mean_radius_mm", "min_radius_mm", "tortuosity", "name")


def branch_rows(centerlines) -> List[Dict[str, object]]:
    """Rows of branches.tsv from centerline polydata (one row per segment).

    Parameters
    ----------
    centerlines : vtkPolyData
        LPS mm, one polyline cell per segment, point data "Radius" (mm), cell data "Type"
        (0 artery, 1 vein) and "BranchId"; segments meet at shared point ids.

    Returns
    -------
    list of dict with the keys of :data:`COLUMNS` (lengths and radii in mm; name: the
    anatomical name of cell data "Name", "" where unnamed).
    """
    graph = VesselGraph.from_polydata(centerlines)
    rows = []
    for seg in graph.segments:
        rows.append({
            "branch_id": int(seg.id), "system": seg.system,
            "start_node": int(seg.start_node), "end_node": int(seg.end_node),
            "kind": seg.kind, "length_mm": float(seg.length_mm),
            "mean_radius_mm": float(seg.mean_radius_mm), "min_radius_mm": float(seg.min_radius_mm),
            "tortuosity": float(seg.tortuosity) if np.isfinite(seg.tortuosity) else float("nan"),
            "name": seg.name,
        })
    return rows


def system_volumes_ml(labels: sitk.Image) -> Dict[str, float]:
    """Arterial and venous volumes (mL) of a label map with labels 9 and 10."""
    arr = sitk.GetArrayViewFromImage(labels)
    voxel_ml = float(np.prod(labels.GetSpacing())) / 1000.0
    return {"artery": float(np.count_nonzero(arr == L.ARTERIES)) * voxel_ml,
            "vein": float(np.count_nonzero(arr == L.VEINS)) * voxel_ml}


def write_branches_tsv(rows: List[Dict[str, object]], path: Path) -> Path:
    """Write branches.tsv (docs/DESIGN.md columns, units in the Slicer schema) atomically."""
    table = [{k: r[k] for k in COLUMNS} for r in rows] if rows else {k: [] for k in COLUMNS}
    return write_table_tsv(table, path, descriptions={"name": "anatomical name (docs/DESIGN.md); empty where unnamed"})
