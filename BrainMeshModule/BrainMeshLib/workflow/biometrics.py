"""Volume biometrics of a label map against literature reference values.

The volume of each compartment is its voxel count times the voxel volume (mm^3 -> mL). The
reference values live in ``Resources/biometrics_reference.tsv`` at the repository root
(:data:`BrainMeshLib.RESOURCES`; inside Slicer the same folder
ships with the extension), one row per structure and quantity with its source and DOI, so
that every number a user sees can be traced. Point values without a published range (the
paper's ventricle and subarachnoid volumes) carry an explicit BrainMesh tolerance, marked in
the ``reference_kind`` column.

References
----------
Hsu CY et al. Medical image processing for fully integrated subject specific whole brain
mesh generation. Technologies 3(2):126, 2015, Table 1. doi:10.3390/technologies3020126
"""

import os
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np
import SimpleITK as sitk

from BrainMeshLib import RESOURCES
from BrainMeshLib.core import labels as L
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.io.tables import read_table_tsv, write_table_tsv

PathLike = Union[str, os.PathLike]

#: the reference table: <repository>/Resources/biometrics_reference.tsv
REFERENCE_TABLE = RESOURCES / "biometrics_reference.tsv"

#: columns of biometrics.tsv (docs/DESIGN.md, then the source columns)
COLUMNS = ("structure", "quantity", "value", "unit", "reference_low", "reference_high", "status",
           "reference_kind", "source", "doi")

#: derived structures: name -> label values they sum
GROUPS = {
    "intracranial": L.INTRACRANIAL,
    "all_csf": L.ALL_CSF,
    "ventricles": L.VENTRICLES,
    "brain": (L.GREY_MATTER, L.WHITE_MATTER),
}


def read_reference_table(path: Optional[PathLike] = None) -> Dict[tuple, dict]:
    """(structure, quantity) -> reference row from the reference table (default
    :data:`REFERENCE_TABLE`)."""
    p = Path(path) if path is not None else REFERENCE_TABLE
    if not p.is_file():
        raise InputError(f"biometrics reference table: {p}: no such file")
    table = read_table_tsv(p, "biometrics reference table")
    return {(row["structure"], row["quantity"]): row for row in table.rows()}


def volume_biometrics(labels: sitk.Image, reference: Optional[PathLike] = None) -> List[dict]:
    """One row per compartment present (and per group: intracranial, all CSF, ventricles,
    brain): its volume in mL, the reference range and whether the value lies in it.

    Parameters
    ----------
    labels : label map with docs/DESIGN.md values (voxel spacing in mm).
    reference : optional path of a reference table (default :data:`REFERENCE_TABLE`).

    Returns
    -------
    list of dicts with the keys :data:`COLUMNS`; status is "in-range", "out-of-range" or
    "no-reference".
    """
    arr = sitk.GetArrayViewFromImage(labels)
    voxel_ml = float(np.prod(labels.GetSpacing())) / 1000.0
    counts = np.bincount(arr.ravel().astype(np.int64), minlength=max(L.BY_VALUE) + 1)
    refs = read_reference_table(reference)
    rows = []
    items = [(lab.name, (lab.value,)) for lab in L.LABELS if lab.value < len(counts) and counts[lab.value] > 0]
    items += [(name, values) for name, values in GROUPS.items() if sum(counts[v] for v in values) > 0]
    for name, values in items:
        volume = float(sum(int(counts[v]) for v in values)) * voxel_ml
        ref = refs.get((name, "volume"))
        row = {"structure": name, "quantity": "volume", "value": round(volume, 3), "unit": "ml",
               "reference_low": None, "reference_high": None, "status": "no-reference",
               "reference_kind": "", "source": "", "doi": ""}
        if ref is not None:
            lo, hi = float(ref["reference_low"]), float(ref["reference_high"])
            row.update(reference_low=lo, reference_high=hi,
                       status="in-range" if lo <= volume <= hi else "out-of-range",
                       reference_kind=ref.get("reference_kind", ""), source=ref.get("source", ""),
                       doi=ref.get("doi", ""))
        rows.append(row)
    return rows


def write_biometrics_tsv(rows: List[dict], path: PathLike) -> Path:
    """Write biometrics rows as a .tsv (docs/DESIGN.md columns first) with its Slicer schema."""
    columns = {c: [row.get(c) for row in rows] for c in COLUMNS}
    return write_table_tsv(columns, path, units={"value": "ml", "reference_low": "ml", "reference_high": "ml"},
                           descriptions={"value": "measured volume",
                                         "status": "in-range, out-of-range or no-reference",
                                         "reference_kind": "range: published range; point_tolerance_50pct: "
                                                           "published value +-50 % (BrainMesh tolerance)"})
