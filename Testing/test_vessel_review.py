"""The review loop: an edited vessel label map -> surfaces, centerlines, graph, branch table again.

In Slicer the user erases a false branch (or paints a missed one) in the vessel segmentation
and presses Update; BrainMeshLib.workflow.vessel_stage.run_vessels_from_labels redoes everything downstream
of the segmentation. Measured on the phantom's own vessel labels (run_vessels output, MRA
grid), cropped to the right middle cerebral territory to keep the test fast: one terminal
branch is erased, and the new centerlines are compared with those of the full run.
"""

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial import cKDTree
from vtk.util import numpy_support

from test_vessel_segmentation import phantom_vessels  # noqa: F401  (session fixture)


def _artery_segments(centerlines):
    from BrainMeshLib.vessels.graph import VesselGraph
    return [s for s in VesselGraph.from_polydata(centerlines).segments if s.system == "artery"]


def _artery_points(centerlines):
    segs = _artery_segments(centerlines)
    return np.concatenate([s.points for s in segs]) if segs else np.zeros((0, 3))


def _arclength(points):
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


@pytest.fixture(scope="module")
def review(phantom_vessels, tmp_path_factory):
    """Crop of the phantom vessel labels with one terminal artery erased, and the review run on it."""
    from BrainMeshLib.core.progress import silent
    from BrainMeshLib.workflow.vessel_stage import run_vessels_from_labels
    labels = phantom_vessels["labels"]
    arr = sitk.GetArrayFromImage(labels)
    art_x = np.argwhere(arr == 9)[:, 2]
    cut = int(art_x.min() + 0.2 * (art_x.max() - art_x.min()))        # right lateral fifth of the tree
    crop = sitk.RegionOfInterest(labels, [cut + 1, labels.GetSize()[1], labels.GetSize()[2]], [0, 0, 0])
    spacing = np.array(crop.GetSpacing())
    voxel = float(spacing.min())
    # interior of the crop: at least 5 mm from its cut face, 2 mm from the image border
    x_cut = crop.TransformIndexToPhysicalPoint((cut, 0, 0))[0]
    lo = np.array(crop.GetOrigin()) + 2.0
    hi = np.array(crop.TransformIndexToPhysicalPoint([s - 1 for s in crop.GetSize()])) - 2.0
    hi[0] = x_cut - 5.0

    def interior(p):
        return np.all((p >= lo) & (p <= hi), axis=-1)

    # the full run's artery segments inside the crop (their interior points)
    before = []
    for s in _artery_segments(phantom_vessels["centerlines"]):
        ok = interior(s.points)
        if ok.mean() >= 0.8:
            before.append((s, s.points[ok], s.radii[ok]))
    terminals = [s for s, p, r in before if s.kind == "bifurcation-terminal" and s.length_mm >= 10.0
                 and len(p) == len(s.points)]
    assert terminals, "no terminal artery of 10 mm or more inside the crop to erase"
    erased = max(terminals, key=lambda s: s.length_mm)
    # erase the branch from 2 mm beyond its parent's wall to its tip
    start_r = float(erased.radii[0])
    keep_from = _arclength(erased.points) >= start_r + 2.0
    c = sitk.GetArrayFromImage(crop)
    c[c == 10] = 0                                                      # arteries only: faster
    zyx = np.argwhere(c == 9)
    xyz = np.array(crop.GetOrigin()) + zyx[:, ::-1] * spacing           # identity direction (phantom MRA)
    assert np.allclose(crop.GetDirection(), np.eye(3).ravel()), "the phantom MRA is expected axis-aligned"
    d, i = cKDTree(erased.points[keep_from]).query(xyz)
    gone = d <= erased.radii[keep_from][i] + 1.0
    c[tuple(zyx[gone].T)] = 0
    edited = sitk.GetImageFromArray(c)
    edited.CopyInformation(crop)
    tmp = tmp_path_factory.mktemp("vessel_review")
    path = tmp / "edited_vessel_labels.nii.gz"
    sitk.WriteImage(edited, str(path))
    result = run_vessels_from_labels(path, tmp / "out", progress=silent())
    result.update(out=tmp / "out", erased=erased, erased_points=erased.points[keep_from],
                  erased_radii=erased.radii[keep_from], before=[b for b in before if b[0] is not erased],
                  interior=interior, voxel=voxel, edited=edited, erased_voxels=int(gone.sum()))
    return result


def test_an_erased_branch_is_gone_from_the_centerlines(review):
    """The user erased a false branch: it must not come back in the graph, the mesh or the flow."""
    ours = _artery_points(review["centerlines"])
    assert review["erased_voxels"] > 20, "the erased branch held almost no voxel: the test erased nothing"
    d, _ = cKDTree(ours).query(review["erased_points"])
    near = float(np.mean(d <= np.maximum(review["erased_radii"], 1.0)))
    assert near <= 0.10, (f"{100 * near:.0f} % of the erased {review['erased'].length_mm:.1f} mm branch still has "
                          "a centerline along it (need <= 10 %)")
    tips = [s.points[-1] for s in _artery_segments(review["centerlines"]) if s.kind == "bifurcation-terminal"]
    tip = review["erased"].points[-1]
    far = min(np.linalg.norm(np.array(tips) - tip, axis=1)) if tips else np.inf
    assert far > 3.0, f"a vessel end {far:.1f} mm from the erased branch's tip remains"


def test_the_other_branches_remain_where_they_were(review):
    """Erasing one branch must not move or drop the rest of the tree the user did not touch."""
    ours = cKDTree(_artery_points(review["centerlines"]))
    lost, dists = [], []
    for s, p, r in review["before"]:
        if s.length_mm < 5.0:
            continue
        d, _ = ours.query(p)
        dists.append(d)
        if np.mean(d <= np.maximum(r, 1.0)) < 0.9:
            lost.append((s.id, round(s.length_mm, 1)))
    assert len(dists) >= 8, f"only {len(dists)} untouched branches of 5 mm or more inside the crop to judge"
    assert not lost, f"untouched branches (id, length mm) lost after the edit: {lost}"
    mean = float(np.mean(np.concatenate(dists)))
    assert mean <= 0.5 * review["voxel"], (f"the untouched centerlines moved by {mean:.2f} mm on average "
                                           f"(need <= half a voxel, {0.5 * review['voxel']:.2f} mm)")


def test_the_untouched_radii_stay_within_ten_percent(review):
    """Flow goes as r^4: the review loop must give the radii of the full run on untouched vessels."""
    pts = numpy_support.vtk_to_numpy(review["centerlines"].GetPoints().GetData()).astype(float)
    rad = numpy_support.vtk_to_numpy(review["centerlines"].GetPointData().GetArray("Radius")).astype(float)
    before = [(p, r) for s, p, r in review["before"] if s.length_mm >= 5.0]
    bp = np.concatenate([p for p, r in before])
    br = np.concatenate([r for p, r in before])
    d, i = cKDTree(pts).query(bp)
    ok = (d <= 0.5) & (br >= 2 * review["voxel"])
    assert ok.sum() > 20, "too few matched centerline points in vessels of radius >= 2 voxels"
    err = float(np.median(np.abs(rad[i[ok]] - br[ok]) / br[ok]))
    assert err <= 0.10, f"median radius change {100 * err:.1f} % on untouched vessels (need <= 10 %)"


def test_the_review_writes_the_outputs_of_a_vessel_run(review, phantom_vessels):
    """Slicer reloads the same files after Update: names and contents must follow run_vessels."""
    assert set(review["paths"]) <= set(phantom_vessels["paths"]), \
        f"unexpected outputs {set(review['paths']) - set(phantom_vessels['paths'])}"
    for key in ("labels", "seg", "arteries", "centerlines", "markups", "branches", "report"):
        assert key in review["paths"] and review["paths"][key].exists(), f"the review did not write {key}"
        assert review["paths"][key].name == phantom_vessels["paths"][key].name, f"{key} has another file name"
    rows = (review["out"] / "branches.tsv").read_text(encoding="utf-8").splitlines()[1:]
    assert len(rows) == len(review["rows"]) > 5, f"branches.tsv holds {len(rows)} rows for {len(review['rows'])} branches"
    written = sitk.GetArrayFromImage(sitk.ReadImage(str(review["paths"]["labels"])))
    assert np.array_equal(written, sitk.GetArrayFromImage(review["edited"])), \
        "vessel_labels.nii.gz differs from the edited label map"


def test_a_label_map_without_vessels_is_refused_and_nothing_written(tmp_path):
    """Updating from an empty or wrong label map must say so in one line, not write an empty tree."""
    from BrainMeshLib.core.errors import InputError
    from BrainMeshLib.workflow.vessel_stage import run_vessels_from_labels
    img = sitk.Image(30, 30, 20, sitk.sitkUInt8)
    img[10:20, 10:20, 5:15] = 3                                          # a tissue label, no vessel
    path = tmp_path / "labels.nii.gz"
    sitk.WriteImage(img, str(path))
    with pytest.raises(InputError) as exc:
        run_vessels_from_labels(path, tmp_path / "out")
    assert "label 9" in str(exc.value) and "\n" not in str(exc.value), f"unclear message: {exc.value}"
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir()), "output written for no vessels"
