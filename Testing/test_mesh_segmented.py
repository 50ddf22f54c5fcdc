"""Meshing SEGMENTED labels: the surfaces and the tetrahedral mesh of what the user's run makes.

The other meshing tests mesh the phantom's truth labels, which are tidy. The labels our
compartment code produces from the phantom's T1 and T2 have one-voxel sulci, grey matter
touching bone and specks: two compartment improvements once passed their own tests and broke
the demo's tetrahedral mesh on such labels. This file meshes those labels (the session
fixture ``segmented_phantom``, 1.5 mm) once, through run_surfaces as ``brainmesh surfaces``
and ``brainmesh run`` do, and checks the surfaces and the mesh.
"""

import numpy as np
import pytest
import SimpleITK as sitk
from vtk.util import numpy_support as nps

from BrainMeshLib.core import labels as L
from BrainMeshLib.workflow.pipeline import run_surfaces
from BrainMeshLib.core.progress import silent
from BrainMeshLib.surfaces.fields import tissue_map

GAP_MM = 0.2


@pytest.fixture(scope="module")
def segmented_run(segmented_phantom, tmp_path_factory):
    """run_surfaces on the segmented session phantom, once for this file."""
    result, _ = segmented_phantom
    out = tmp_path_factory.mktemp("segmented_surfaces")
    return run_surfaces(result.labels, out, progress=silent()), result.labels


def test_every_surface_of_segmented_labels_is_closed_manifold_and_unfolded(segmented_run):
    """TetGen and solvers reject a surface with a hole, a fin or a fold; segmented labels,
    with their one-voxel sulci, are where folds come from."""
    run, _ = segmented_run
    report = run["checks"]["surfaces"]
    assert {"scalp", "skull", "csf", "grey_matter", "white_matter"} <= set(report), \
        f"compartment surfaces missing: only {sorted(report)}"
    for name, r in report.items():
        assert r["boundary_edges"] == 0, f"{name} has {r['boundary_edges']} boundary edges: not closed"
        assert r["nonmanifold_edges"] == 0, f"{name} has {r['nonmanifold_edges']} non-manifold edges"
        assert r["self_intersections"] == 0, \
            f"{name} folds through itself ({r['self_intersections']} triangle pairs)"
        assert r["enclosed_volume_mm3"] > 0, f"{name}: normals face inward"


def test_surfaces_of_segmented_labels_never_cross_and_keep_the_gap(segmented_run):
    """Grey matter that touches the skull in the labels must still leave the CSF surface a
    gap: crossing or touching surfaces are what made TetGen fail on the demo."""
    run, _ = segmented_run
    pairs = run["checks"]["pairs"]
    assert pairs, "no pair of nested surfaces was checked"
    for p in pairs:
        assert p["intersections"] == 0, \
            f"{p['a']} and {p['b']} cross each other ({p['intersections']} triangle pairs)"
        assert p["min_distance_mm"] >= GAP_MM * (1 - 1e-6), \
            f"{p['a']} and {p['b']} come {p['min_distance_mm']:.3f} mm close, under the {GAP_MM} mm gap"
        assert p["inside"], f"{p['b']} is not inside {p['a']}"
    assert run["checks"]["ok"], "; ".join(run["checks"]["problems"])


def test_segmented_labels_give_a_tetrahedral_head_mesh(segmented_run):
    """A run that ends without head_mesh.vtu gives the user no simulation mesh at all."""
    run, _ = segmented_run
    assert run["grid"] is not None, "TetGen built no tetrahedral mesh from the segmented labels"
    assert "head_mesh.vtu" in run["files"] and run["files"]["head_mesh.vtu"].stat().st_size > 0, \
        "head_mesh.vtu not written"
    assert run["grid"].GetNumberOfCells() > 1000, \
        f"the head mesh has only {run['grid'].GetNumberOfCells()} tetrahedra"


def test_each_compartment_of_the_mesh_has_its_label_volume_within_3_percent(segmented_run):
    """Simulations weigh each tissue by its volume; the mesh must hold the labelled tissue."""
    run, image = segmented_run
    grid = run["grid"]
    assert grid is not None, "no tetrahedral mesh to measure"
    pts = nps.vtk_to_numpy(grid.GetPoints().GetData()).astype(np.float64)
    cells = nps.vtk_to_numpy(grid.GetCells().GetConnectivityArray()).reshape(-1, 4)
    a, b, c, d = (pts[cells[:, k]] for k in range(4))
    vol = np.abs(np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a))) / 6.0
    label = nps.vtk_to_numpy(grid.GetCellData().GetArray("label"))
    arr = sitk.GetArrayFromImage(image)
    tissue = tissue_map(arr, np.asarray(image.GetSpacing())[::-1])
    voxel = float(np.prod(image.GetSpacing()))
    errors = {}
    for value in (L.SCALP, L.SKULL, L.CSF, L.GREY_MATTER, L.WHITE_MATTER):
        truth = float((tissue == value).sum()) * voxel
        mesh = float(vol[label == value].sum())
        errors[L.BY_VALUE[value].name] = mesh / truth - 1
    far = {k: f"{100 * v:+.1f} %" for k, v in errors.items() if abs(v) > 0.03}
    assert not far, f"mesh volumes differ from the label volumes by more than 3 %: {far}"
