"""`brainmesh spine`: stations -> stitched T2 -> spinal cord and CSF, their surfaces, biometrics.

Outputs (docs/DESIGN.md, "Additions (2026-12-24)"): DIR/stitched_T2.nii.gz (and its sidecar
stitched_T2.json), DIR/spine_labels.nii.gz (11 spinal cord, 12 spinal CSF),
DIR/surfaces/spinal_cord.vtp and spinal_csf.vtp, DIR/biometrics.tsv and DIR/spine_profile.tsv
(cord and CSF cross-sections along the canal). Every input is read and checked, and the
stations stitched and segmented, before anything is written.
"""

import json
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
import SimpleITK as sitk

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.io.imageio import read_image, write_image
from BrainMeshLib.io.tables import write_table_tsv
from BrainMeshLib.io.vtkio import write_mesh
from BrainMeshLib.registration.stitching import sidecar, stitch
from BrainMeshLib.segmentation.spine import segment_spine
from BrainMeshLib.surfaces.checks import check_surfaces
from BrainMeshLib.surfaces.extraction import extract_surfaces
from BrainMeshLib.workflow.biometrics import COLUMNS, read_reference_table

#: the head surface tree's labels that carry the spine's nesting (sac around cord)
_AS_TREE = {L.SPINAL_CSF: L.CSF, L.SPINAL_CORD: L.GREY_MATTER}
_TREE_NAME = {"csf": "spinal_csf", "grey_matter": "spinal_cord"}
#: voxels of background kept around the spine when its surfaces are built
_CROP_PAD = 6


def spine_surfaces(labels: sitk.Image, progress: Optional[Progress] = None):
    """Closed, nested surfaces of the spinal CSF space (the dural sac: CSF and cord) and the
    cord, by the head's surface machinery (the sac takes the place of the CSF, the cord that
    of the grey matter). Returns ({"spinal_csf", "spinal_cord"} -> vtkPolyData, check report
    of :func:`~BrainMeshLib.surfaces.checks.check_surfaces` under the tree's names)."""
    arr = sitk.GetArrayFromImage(labels)
    nz = np.argwhere(arr > 0)
    lo = np.maximum(nz.min(0) - _CROP_PAD, 0)
    hi = np.minimum(nz.max(0) + _CROP_PAD + 1, arr.shape)
    crop = sitk.RegionOfInterest(labels, [int(v) for v in (hi - lo)[::-1]], [int(v) for v in lo[::-1]])
    mapped = sitk.GetArrayFromImage(crop)
    lut = np.zeros(256, np.uint8)
    for a, b in _AS_TREE.items():
        lut[a] = b
    tree_img = sitk.GetImageFromArray(lut[mapped])
    tree_img.CopyInformation(crop)
    surfaces = extract_surfaces(tree_img, progress=progress)
    checks = check_surfaces(surfaces)
    return {_TREE_NAME[n]: poly for n, poly in surfaces.items() if n in _TREE_NAME}, checks


def _rows(result, labels: sitk.Image, reference=None) -> List[dict]:
    arr = sitk.GetArrayViewFromImage(labels)
    ml = float(np.prod(labels.GetSpacing())) / 1000.0
    refs = read_reference_table(reference)
    blank = {"reference_low": None, "reference_high": None, "status": "no-reference",
             "reference_kind": "", "source": "", "doi": ""}
    rows = []
    for lab in L.SPINE_LABELS:
        v = round(float((arr == lab.value).sum()) * ml, 3)
        row = {"structure": lab.name, "quantity": "volume", "value": v, "unit": "ml", **blank}
        ref = refs.get((lab.name, "volume"))
        if ref is not None:
            lo, hi = float(ref["reference_low"]), float(ref["reference_high"])
            row.update(reference_low=lo, reference_high=hi, status="in-range" if lo <= v <= hi else "out-of-range",
                       reference_kind=ref.get("reference_kind", ""), source=ref.get("source", ""),
                       doi=ref.get("doi", ""))
        rows.append(row)
    cord = [r["cord_area_mm2"] for r in result.profile if r["cord_area_mm2"] > 0]
    rows.append({"structure": "spinal_cord", "quantity": "length", "value": round(result.cord_length_mm, 2),
                 "unit": "mm", **blank})
    if cord:
        for q, v in (("cross_section_mean", np.mean(cord)), ("cross_section_max", np.max(cord)),
                     ("cross_section_median", np.median(cord))):
            rows.append({"structure": "spinal_cord", "quantity": q, "value": round(float(v), 2),
                         "unit": "mm2", **blank})
    canal = result.profile[-1]["distance_from_top_mm"] if result.profile else 0.0
    rows.append({"structure": "spinal_csf", "quantity": "canal_length", "value": round(float(canal), 2),
                 "unit": "mm", **blank})
    rows.append({"structure": "spinal_csf", "quantity": "joins_cranial_csf",
                 "value": int(result.reaches_cranium), "unit": "", **blank})
    return rows


def run_spine(stations: Sequence, out_dir, *, rigid: bool = False, progress: Optional[Progress] = None) -> dict:
    """Stitch the stations, segment the spinal cord and CSF, write the outputs (module text).

    Parameters
    ----------
    stations : station files (T2, one sequence, acquisition order), two or more.
    out_dir : results folder (created).
    rigid : stitch with a rotation per station as well.

    Returns
    -------
    dict: "stitched", "labels" (sitk.Image), "result" (SpineResult), "surfaces", "checks",
    "rows", "files" (name -> Path).
    """
    progress = progress or silent()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    if len(stations) < 2:
        raise InputError(f"--stations: stitching needs at least two stations, got {len(stations)}")
    images = [read_image(p, what=f"station {k + 1}") for k, p in enumerate(stations)]
    st = stitch(images, rigid=rigid, progress=progress.sub("stitching", 0.0, 0.35))
    result = segment_spine(st.image, progress=progress.sub("spine", 0.35, 0.55))
    labels = result.labels
    if not (sitk.GetArrayViewFromImage(labels) == L.SPINAL_CSF).any():
        raise InputError("spine: no spinal CSF found in the stitched T2")
    if not (sitk.GetArrayViewFromImage(labels) == L.SPINAL_CORD).any():
        progress(0.55, "warning: no spinal cord found (voxels too coarse for it?); spinal CSF only")
    surfaces, checks = spine_surfaces(labels, progress=progress.sub("surfaces", 0.55, 0.95))
    rows = _rows(result, labels)
    files = {
        "stitched_T2": write_image(st.image, out / "stitched_T2.nii.gz"),
        "stitched_T2_json": write_text(out / "stitched_T2.json",
                                       json.dumps(sidecar(st, [str(p) for p in stations], rigid), indent=2) + "\n"),
        "spine_labels": write_image(labels, out / "spine_labels.nii.gz"),
    }
    for name, poly in surfaces.items():
        files[f"surfaces/{name}.vtp"] = write_mesh(poly, out / "surfaces" / f"{name}.vtp")
    files["biometrics"] = write_table_tsv({c: [r.get(c) for r in rows] for c in COLUMNS}, out / "biometrics.tsv",
                                          descriptions={"value": "measured value, in the row's unit",
                                                        "status": "in-range, out-of-range or no-reference"})
    if result.profile:
        files["spine_profile"] = write_table_tsv(
            result.profile, out / "spine_profile.tsv",
            units={"cord_area_mm2": "mm2", "csf_area_mm2": "mm2"},
            descriptions={"distance_from_top_mm": "along the canal's centreline from its top (the foramen "
                                                  "magnum when the brain station is one of the stations)",
                          "cord_area_mm2": "cord cross-section perpendicular to the canal",
                          "csf_area_mm2": "spinal CSF cross-section perpendicular to the canal"})
    progress(1.0, f"spine written to {out}")
    return {"stitched": st, "labels": labels, "result": result, "surfaces": surfaces, "checks": checks,
            "rows": rows, "files": files}
