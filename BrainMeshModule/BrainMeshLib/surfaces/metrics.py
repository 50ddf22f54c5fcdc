"""Surface biometrics: areas and enclosed volumes of the compartment surfaces.

The area of a closed triangle surface is the sum of its triangle areas; the volume it
encloses is the sum of the signed volumes of the tetrahedra each triangle makes with the
origin (divergence theorem). Each surface encloses its own compartment and every
compartment nested in it (the grey-matter surface is the pial surface and encloses the
brain). Reference values, with their sources, live in ``Resources/surface_reference.tsv``
(same format as ``biometrics_reference.tsv``); rows come out in the biometrics.tsv shape.

References
----------
Hsu C-W et al. Medical image processing for fully integrated subject specific whole brain
mesh generation. Technologies 2015;3(2):126, Table 1. doi:10.3390/technologies3020126
Zhang C, Chen T. Efficient feature extraction for 2D/3D objects in mesh representation.
ICIP 2001. doi:10.1109/ICIP.2001.958278
"""

import os
from pathlib import Path
from typing import Dict, List, Optional, Union

import vtk

from BrainMeshLib import RESOURCES
from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.surfaces.arrays import signed_volume_mm3, surface_area_mm2

PathLike = Union[str, os.PathLike]

#: the reference table: <repository>/Resources/surface_reference.tsv
REFERENCE_TABLE = RESOURCES / "surface_reference.tsv"

#: biometrics.tsv columns (as BrainMeshLib.workflow.biometrics.COLUMNS)
COLUMNS = ("structure", "quantity", "value", "unit", "reference_low", "reference_high", "status",
           "reference_kind", "source", "doi")

#: what each surface encloses, for the row's structure name of the enclosed volume
ENCLOSES = {"scalp": "head", "skull": "outer_skull", "csf": "intracranial",
            "grey_matter": "pial", "white_matter": "white_matter_surface"}


def read_surface_references(path: Optional[PathLike] = None) -> Dict[tuple, dict]:
    """(structure, quantity) -> reference row of the surface reference table."""
    p = Path(path) if path is not None else REFERENCE_TABLE
    if not p.is_file():
        return {}
    lines = [ln for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip()]
    header = lines[0].split("\t")
    rows = [dict(zip(header, ln.split("\t"))) for ln in lines[1:]]
    return {(r["structure"], r["quantity"]): r for r in rows}


def surface_biometrics(surfaces: Dict[str, vtk.vtkPolyData],
                       reference: Optional[PathLike] = None) -> List[dict]:
    """Rows in the biometrics.tsv shape: surface area (cm2) and enclosed volume (ml).

    Parameters
    ----------
    surfaces : name -> closed surface in mm (as from :func:`surfaces.extract_surfaces`).
    reference : optional path of a reference table (default :data:`REFERENCE_TABLE`).

    Returns
    -------
    list of dicts with keys :data:`COLUMNS`; quantity "surface_area" (unit cm2) and
    "enclosed_volume" (unit ml); status "in-range", "out-of-range" or "no-reference".
    """
    refs = read_surface_references(reference)
    rows = []
    for name, poly in surfaces.items():
        for quantity, value, unit in (("surface_area", surface_area_mm2(poly) / 100.0, "cm2"),
                                      ("enclosed_volume", signed_volume_mm3(poly) / 1000.0, "ml")):
            row = {"structure": name, "quantity": quantity, "value": round(value, 3), "unit": unit,
                   "reference_low": None, "reference_high": None, "status": "no-reference",
                   "reference_kind": "", "source": "", "doi": ""}
            ref = refs.get((name, quantity))
            if ref is not None:
                lo, hi = float(ref["reference_low"]), float(ref["reference_high"])
                row.update(reference_low=lo, reference_high=hi,
                           status="in-range" if lo <= value <= hi else "out-of-range",
                           reference_kind=ref.get("reference_kind", ""),
                           source=ref.get("source", ""), doi=ref.get("doi", ""))
            rows.append(row)
    return rows


def _tsv(rows: List[dict]) -> str:
    def fmt(v):
        return "" if v is None else (f"{v:.6g}" if isinstance(v, float) else str(v))
    return "\n".join(["\t".join(COLUMNS)] + ["\t".join(fmt(r.get(c)) for c in COLUMNS)
                                              for r in rows]) + "\n"


def write_surface_biometrics(rows: List[dict], path: PathLike) -> Path:
    """Write the surface rows as a tab-separated table (biometrics.tsv columns), atomically."""
    return write_text(path, _tsv(rows))


def merge_biometrics_tsv(rows: List[dict], path: PathLike) -> Path:
    """Add the surface rows to an existing biometrics.tsv (replacing earlier surface rows).

    The file keeps its header; its rows of the same (structure, quantity) are replaced.
    """
    path = Path(path)
    lines = path.read_text(encoding="utf-8").splitlines()
    header = lines[0].split("\t")
    mine = {(r["structure"], r["quantity"]) for r in rows}
    kept = [ln for ln in lines[1:] if ln.strip() and tuple(ln.split("\t")[:2]) not in mine]

    def fmt(v):
        return "" if v is None else (f"{v:.6g}" if isinstance(v, float) else str(v))
    added = ["\t".join(fmt(r.get(c)) for c in header) for r in rows]
    return write_text(path, "\n".join([lines[0]] + kept + added) + "\n")
