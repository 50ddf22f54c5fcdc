"""The 1 mm phantom, labels to tetrahedra: the voxel size of a clinical T1, the case of the
meshing benchmark (benchmarks/meshing.py), and the one where the contouring grid is coarser
than the labels (surfaces.contour_spacing_for: 1.75 mm) and the white-matter blades are
thickened. The other surface tests run on 1.5 mm labels, contoured on their own grid.

One run (phantom truth labels, surfaces, Gmsh tetrahedra: about a minute on 2 cores) shared
by every test of this file.
"""

import numpy as np
import pytest
import SimpleITK as sitk

from BrainMeshLib.volume_mesh.quality import mesh_quality
from BrainMeshLib.phantom.writer import make_phantom
from BrainMeshLib.core.progress import silent
from BrainMeshLib.surfaces.checks import check_surfaces
from BrainMeshLib.surfaces.arrays import clean_triangles, polydata_arrays, signed_volume_mm3
from BrainMeshLib.surfaces.contouring import _contour
from BrainMeshLib.surfaces.distances import point_to_surface_mm
from BrainMeshLib.surfaces.extraction import extract_surfaces
from BrainMeshLib.surfaces.fields import tissue_map
from BrainMeshLib.surfaces.tree import surface_label_sets
from BrainMeshLib.volume_mesh.tetrahedra import tetrahedralize

GAP_MM = 0.2


@pytest.fixture(scope="module")
def run_1mm():
    labels = make_phantom(seed=0, spacing_mm=1.0, progress=silent()).labels
    surfaces = extract_surfaces(labels, gap_mm=GAP_MM)
    grid = tetrahedralize(surfaces, labels)
    return {"labels": labels, "surfaces": surfaces, "checks": check_surfaces(surfaces, gap_mm=GAP_MM),
            "quality": {r["measure"]: r for r in mesh_quality(grid, labels)}}


def _truth(run, name):
    """(voxel mask of what surface *name* encloses, padded by 2, its voxel-face surface)."""
    labels = run["labels"]
    spacing = np.asarray(labels.GetSpacing())[::-1]
    tissue = np.pad(tissue_map(sitk.GetArrayFromImage(labels), spacing), 2)
    mask = np.isin(tissue, surface_label_sets(np.unique(tissue))[name]["union"])
    return mask, clean_triangles(_contour(mask.astype(np.float32) - 0.5, spacing, np.array([-2, -2, -2]), labels))


def _mean_distance_mm(poly, truth) -> float:
    """Symmetric mean distance (mm) between two surfaces."""
    pts, _ = polydata_arrays(poly)
    tpts, _ = polydata_arrays(truth)
    return 0.5 * float(point_to_surface_mm(pts, truth).mean() + point_to_surface_mm(tpts, poly).mean())


def test_the_1mm_surfaces_are_clean_and_keep_the_gap(run_1mm):
    report = run_1mm["checks"]
    assert set(run_1mm["surfaces"]) >= {"scalp", "skull", "csf", "grey_matter", "white_matter",
                                        "lateral_ventricles", "third_ventricle", "fourth_ventricle"}
    assert report["ok"], "; ".join(report["problems"])
    assert min(p["min_distance_mm"] for p in report["pairs"]) >= GAP_MM


def test_each_1mm_surface_encloses_its_truth_volume_within_3_percent(run_1mm):
    voxel = float(np.prod(run_1mm["labels"].GetSpacing()))
    for name, poly in run_1mm["surfaces"].items():
        mask, _ = _truth(run_1mm, name)
        err = signed_volume_mm3(poly) / (mask.sum() * voxel) - 1
        assert abs(err) <= 0.03, f"{name} surface encloses {100 * err:+.1f} % of its truth volume"


def test_the_1mm_surfaces_lie_within_half_a_millimetre_of_the_truth_surface(run_1mm):
    """Measured on the 1.75 mm contouring grid: scalp, skull, CSF 0.12, grey matter 0.35, white
    matter 0.41 (0.46 with the blades thickened to 4/3 of the grid step, 0.38 on a 1.5 mm grid),
    lateral ventricles 0.31 (0.52 when they kept the whole field gap inside the white-matter
    surface where it runs along their wall), third ventricle 0.30, fourth 0.16 mm."""
    far = {}
    for name in ("scalp", "skull", "csf", "grey_matter", "white_matter", "lateral_ventricles",
                 "third_ventricle", "fourth_ventricle"):
        d = _mean_distance_mm(run_1mm["surfaces"][name], _truth(run_1mm, name)[1])
        if d > 0.5:
            far[name] = round(d, 3)
    assert not far, f"mean distance to the truth surface above 0.5 mm: {far}"


def test_the_1mm_tetrahedra_meet_the_quality_bounds_and_keep_the_label_volumes(run_1mm):
    q = run_1mm["quality"]
    assert q["both_bounds"]["fraction_ok"] >= 0.999, \
        f"{100 * q['both_bounds']['fraction_ok']:.3f} % of the tetrahedra within radius-edge 2 and dihedral 10 deg"
    off = {k: round(v["mean"], 4) for k, v in q.items() if k.startswith("volume_error_") and abs(v["mean"]) > 0.03}
    assert not off, f"tet-mesh label volumes off by more than 3 %: {off}"
