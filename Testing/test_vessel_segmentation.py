"""Arteries and veins from MRA and MRV: accuracy on the phantom, the real TOF, bad input.

Truth for the phantom is the swept-sphere tubes of truth/centerlines.vtp (the phantom draws
its vessels that way) rasterised on the grid each system was segmented on: the MRA grid
(0.6 x 0.6 x 0.9 mm at the 1.5 mm phantom) for arteries and the MRV grid for veins. That is
the fair grid: the T1-grid truth labels are 1.5 mm voxels, coarser than most arteries.
"""

import json

import numpy as np
import pytest
import SimpleITK as sitk
from vtk.util import numpy_support

from conftest import real_data


# ---------------------------------------------------------------- truth helpers

def t1_to(phantom_dir, modality: str) -> np.ndarray:
    """4x4 matrix mapping T1 physical points to *modality* physical points (transforms.json)."""
    return np.array(json.loads((phantom_dir / "truth" / "transforms.json").read_text(encoding="utf-8"))[modality]["matrix"])


def truth_tubes(centerlines, matrix=None, step_mm: float = 0.2):
    """[(points (n, 3) mm, radius_mm (n,), type)] of the truth, resampled every *step_mm*."""
    pts = numpy_support.vtk_to_numpy(centerlines.GetPoints().GetData()).astype(float)
    if matrix is not None:
        pts = pts @ matrix[:3, :3].T + matrix[:3, 3]
    rad = numpy_support.vtk_to_numpy(centerlines.GetPointData().GetArray("Radius")).astype(float)
    typ = numpy_support.vtk_to_numpy(centerlines.GetCellData().GetArray("Type"))
    out = []
    for c in range(centerlines.GetNumberOfCells()):
        ids = centerlines.GetCell(c).GetPointIds()
        ii = [ids.GetId(k) for k in range(ids.GetNumberOfIds())]
        p, r = pts[ii], rad[ii]
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        si = np.linspace(0, s[-1], max(2, int(s[-1] / step_mm) + 1))
        out.append((np.stack([np.interp(si, s, p[:, k]) for k in range(3)], 1), np.interp(si, s, r), int(typ[c])))
    return out


def rasterize(tubes, grid: sitk.Image, vtype: int) -> sitk.Image:
    """Binary image on *grid*: voxel centres inside a sphere of the tubes of type *vtype*."""
    arr = np.zeros(grid.GetSize(), bool)                        # x, y, z
    m = np.array(grid.GetDirection()).reshape(3, 3) @ np.diag(grid.GetSpacing())
    inv, o, size, sp = np.linalg.inv(m), np.array(grid.GetOrigin()), np.array(grid.GetSize()), np.array(grid.GetSpacing())
    for p, r, t in tubes:
        if t != vtype:
            continue
        for q, rr in zip((p - o) @ inv.T, r):
            h = np.ceil(rr / sp).astype(int) + 1
            lo = np.maximum(np.floor(q).astype(int) - h, 0)
            hi = np.minimum(np.floor(q).astype(int) + h + 1, size)
            if np.any(hi <= lo):
                continue
            g = np.stack(np.meshgrid(*[np.arange(lo[k], hi[k]) for k in range(3)], indexing="ij"), -1) - q
            arr[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] |= ((g @ m.T) ** 2).sum(-1) <= rr ** 2
    img = sitk.GetImageFromArray(arr.transpose(2, 1, 0).astype(np.uint8))
    img.CopyInformation(grid)
    return img


def dice(a: sitk.Image, b: sitk.Image) -> float:
    x, y = sitk.GetArrayViewFromImage(a) > 0, sitk.GetArrayViewFromImage(b) > 0
    return 2.0 * np.count_nonzero(x & y) / max(1, np.count_nonzero(x) + np.count_nonzero(y))


# ---------------------------------------------------------------- fixtures

_CACHE = {}


@pytest.fixture(scope="session")
def phantom_vessels(phantom_dir, tmp_path_factory):
    """run_vessels on the phantom's MRA and MRV (output frame: the MRA), once per session.

    Cached in this module so that test_centerlines.py, importing the fixture, reuses it.
    """
    if "phantom" in _CACHE:
        return _CACHE["phantom"]
    from BrainMeshLib.core.progress import silent
    from BrainMeshLib.io.vtkio import read_mesh
    from BrainMeshLib.workflow.vessel_stage import run_vessels
    out = tmp_path_factory.mktemp("phantom_vessels")
    result = run_vessels(phantom_dir / "MRA.nii.gz", phantom_dir / "MRV.nii.gz", out, progress=silent())
    truth = read_mesh(phantom_dir / "truth" / "centerlines.vtp")
    mra = sitk.ReadImage(str(phantom_dir / "MRA.nii.gz"))
    mrv = sitk.ReadImage(str(phantom_dir / "MRV.nii.gz"))
    result.update(out=out, truth_centerlines=truth, mra=mra, mrv=mrv,
                  tubes_mra=truth_tubes(truth, t1_to(phantom_dir, "MRA")),
                  tubes_mrv=truth_tubes(truth, t1_to(phantom_dir, "MRV")))
    result["truth_arteries_mra"] = rasterize(result["tubes_mra"], mra, 0)
    result["truth_veins_mra"] = rasterize(result["tubes_mra"], mra, 1)
    result["truth_veins_mrv"] = rasterize(result["tubes_mrv"], mrv, 1)
    _CACHE["phantom"] = result
    return result


@pytest.fixture(scope="session")
def chris_vessels(tmp_path_factory):
    """run_vessels on the real TOF-MRA (no MRV: sinuses found by size and position)."""
    if "chris" in _CACHE:
        return _CACHE["chris"]
    from BrainMeshLib.core.progress import silent
    from BrainMeshLib.workflow.vessel_stage import run_vessels
    mra = real_data("chris_ccbync", "chris_MRA.nii.gz")
    out = tmp_path_factory.mktemp("chris_vessels")
    result = run_vessels(mra, None, out, progress=silent())
    result.update(out=out, mra=sitk.ReadImage(str(mra)))
    _CACHE["chris"] = result
    return result


@pytest.fixture(scope="session")
def phantom_mra_on_t1(phantom_dir, tmp_path_factory):
    """`brainmesh vessels --mra MRA.nii.gz --reference T1.nii.gz` on the phantom, no MRV, once per session.

    The output frame is the T1's: labels on the T1 grid, centerlines in T1 millimetres. The
    truth there is truth/labels.nii.gz, judged inside the MRA slab (the MRA images nothing
    outside it), and truth/centerlines.vtp (drawn in the T1 frame).
    """
    if "mra_on_t1" in _CACHE:
        return _CACHE["mra_on_t1"]
    from BrainMeshLib.cli import main
    out = tmp_path_factory.mktemp("phantom_mra_on_t1") / "out"
    code = main(["vessels", "--mra", str(phantom_dir / "MRA.nii.gz"), "--reference", str(phantom_dir / "T1.nii.gz"),
                 "--out", str(out), "--quiet"])
    t1 = sitk.ReadImage(str(phantom_dir / "T1.nii.gz"))
    truth = sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz"))
    mra = sitk.ReadImage(str(phantom_dir / "MRA.nii.gz"))
    m = t1_to(phantom_dir, "MRA")
    shape = sitk.GetArrayViewFromImage(t1).shape
    idx = np.indices(shape).reshape(3, -1).T[:, ::-1].astype(float)
    pts = np.array(t1.GetOrigin()) + (idx * np.array(t1.GetSpacing())) @ np.array(t1.GetDirection()).reshape(3, 3).T
    q = pts @ m[:3, :3].T + m[:3, 3]                                   # T1 voxel centres in the MRA frame
    assert np.allclose(np.array(mra.GetDirection()), np.eye(3).ravel()), "the phantom MRA is expected axis-aligned"
    ci = (q - np.array(mra.GetOrigin())) / np.array(mra.GetSpacing())
    in_slab = np.all((ci >= 0) & (ci <= np.array(mra.GetSize()) - 1), axis=1).reshape(shape)
    from BrainMeshLib.io.vtkio import read_mesh
    result = dict(code=code, out=out, t1=t1, truth=truth, mra=mra, in_slab=in_slab,
                  truth_centerlines=read_mesh(phantom_dir / "truth" / "centerlines.vtp"),
                  labels=sitk.ReadImage(str(out / "vessel_labels.nii.gz")) if code == 0 else None)
    _CACHE["mra_on_t1"] = result
    return result


# ---------------------------------------------------------------- phantom

def test_the_arteries_overlap_the_true_arteries(phantom_vessels):
    """Volumes, meshes and flow are built on the arterial label: it must match the anatomy."""
    seg = phantom_vessels["segmentation"].arteries.mask
    d = dice(seg, phantom_vessels["truth_arteries_mra"])
    assert d >= 0.90, f"artery Dice {d:.3f} against the phantom truth on the MRA grid (need >= 0.90)"


def test_the_veins_overlap_the_true_veins(phantom_vessels):
    """The venous label (sinuses and cortical veins) must match the anatomy too."""
    seg = phantom_vessels["segmentation"].veins
    d = dice(seg, phantom_vessels["truth_veins_mrv"])
    assert d >= 0.90, f"vein Dice {d:.3f} against the phantom truth on the MRV grid (need >= 0.90)"


def test_no_artery_is_labelled_vein_or_back(phantom_vessels):
    """A sinus counted as artery (or a carotid as vein) falsifies flow and volumes."""
    labels = phantom_vessels["labels"]                       # MRA grid (no reference given)
    lab = sitk.GetArrayViewFromImage(labels)
    ta = sitk.GetArrayViewFromImage(phantom_vessels["truth_arteries_mra"]) > 0
    tv = sitk.GetArrayViewFromImage(phantom_vessels["truth_veins_mra"]) > 0
    art, vein = lab == 9, lab == 10
    a_as_v = np.count_nonzero(vein & ta & ~tv) / max(1, np.count_nonzero(ta))
    v_as_a = np.count_nonzero(art & tv & ~ta) / max(1, np.count_nonzero(art))
    assert a_as_v <= 0.05, f"{100 * a_as_v:.1f} % of the arterial volume is labelled vein"
    assert v_as_a <= 0.05, f"{100 * v_as_a:.1f} % of the arterial label is truly vein (venous contamination)"


def test_the_arterial_label_is_one_connected_tree(phantom_vessels):
    """Meshing and flow need one tree per system; dropped pieces are reported, not silent."""
    seg = phantom_vessels["segmentation"].arteries
    cc = sitk.ConnectedComponent(seg.mask, True)
    n = int(sitk.GetArrayViewFromImage(cc).max())
    assert n == 1, f"the arterial label has {n} separate pieces"
    for d in seg.dropped:
        assert d.reason, "a dropped piece carries no reason"


def test_the_cli_writes_the_vessels_on_the_reference_grid(phantom_mra_on_t1):
    """With --reference T1 the vessels must land on the head model's grid and frame, not the MRA's.

    Labels: the T1 grid exactly, arteries against the truth labels inside the MRA slab.
    Centerlines: in T1 millimetres, on the true centerlines (drawn in the T1 frame).
    """
    from scipy.spatial import cKDTree
    from BrainMeshLib.io.vtkio import read_mesh
    r = phantom_mra_on_t1
    assert r["code"] == 0, f"brainmesh vessels --reference exited with {r['code']}"
    lab, t1 = r["labels"], r["t1"]
    assert lab.GetSize() == t1.GetSize() and np.allclose(lab.GetOrigin(), t1.GetOrigin()) \
        and np.allclose(lab.GetSpacing(), t1.GetSpacing()) and np.allclose(lab.GetDirection(), t1.GetDirection()), \
        f"vessel labels on grid {lab.GetSize()} {lab.GetSpacing()}, not the T1's {t1.GetSize()} {t1.GetSpacing()}"
    ours = sitk.GetArrayViewFromImage(lab) == 9
    truth = sitk.GetArrayViewFromImage(r["truth"]) == 9
    s = r["in_slab"]
    d = 2.0 * np.count_nonzero(ours & truth & s) / max(1, np.count_nonzero(ours & s) + np.count_nonzero(truth & s))
    assert d >= 0.90, f"artery Dice {d:.3f} on the T1 grid inside the MRA slab (need >= 0.90)"
    cl = read_mesh(r["out"] / "centerlines.vtp")
    pts = numpy_support.vtk_to_numpy(cl.GetPoints().GetData()).astype(float)
    typ = numpy_support.vtk_to_numpy(cl.GetCellData().GetArray("Type"))
    ids = [cl.GetCell(c).GetPointIds() for c in range(cl.GetNumberOfCells()) if typ[c] == 0]
    art = pts[sorted({i.GetId(k) for i in ids for k in range(i.GetNumberOfIds())})]
    tp = np.concatenate([p for p, rr, t in truth_tubes(r["truth_centerlines"]) if t == 0])
    dist = float(np.mean(cKDTree(tp).query(art)[0]))
    voxel = min(r["mra"].GetSpacing())
    assert dist <= 0.5 * voxel, (f"arterial centerlines {dist:.2f} mm from the truth in the T1 frame "
                                 f"(need <= half an MRA voxel, {0.5 * voxel:.2f} mm): not mapped into the reference frame")


# ---------------------------------------------------------------- real TOF

def _centroid_lps(mask: sitk.Image, region) -> np.ndarray:
    idx = np.argwhere(region)
    return np.array([mask.TransformIndexToPhysicalPoint((int(i[2]), int(i[1]), int(i[0]))) for i in idx]).mean(axis=0)


def test_the_real_arterial_tree_holds_carotids_basilar_and_middle_cerebrals(chris_vessels):
    """On a real TOF the tree must reach the named arteries a surgeon or a flow model needs.

    Checked by position in LPS: the internal carotids are the two thickest vessels at the
    bottom of the slab, left and right; the basilar is thick, on the midline, behind them;
    the middle cerebral arteries run laterally, far left and far right of the midline.
    """
    mask = chris_vessels["segmentation"].arteries.mask
    arr = sitk.GetArrayViewFromImage(mask) > 0
    assert int(sitk.GetArrayFromImage(sitk.ConnectedComponent(mask, True)).max()) == 1, \
        "the arterial label is not one connected tree"
    dist = sitk.GetArrayFromImage(sitk.SignedMaurerDistanceMap(mask, insideIsPositive=True,
                                                                   squaredDistance=False, useImageSpacing=True))
    pts = np.argwhere(arr)
    lps = np.array([mask.TransformIndexToPhysicalPoint((int(i[2]), int(i[1]), int(i[0]))) for i in pts[::7]])
    r = dist[tuple(pts[::7].T)]
    mid_x = np.median(lps[:, 0])
    z_lo = np.percentile(lps[:, 2], 25)
    low_thick = (lps[:, 2] <= z_lo) & (r >= 0.8)
    left = low_thick & (lps[:, 0] > mid_x + 8)     # LPS: +x is the patient's left
    right = low_thick & (lps[:, 0] < mid_x - 8)
    assert left.sum() > 5 and right.sum() > 5, "no thick inferior vessel on both sides (internal carotids)"
    ica_y = np.median(lps[left | right, 1])
    # basilar: at least three voxels across (distance >= one voxel), midline, behind the
    # carotids, running up and down over several millimetres
    voxel = min(mask.GetSpacing())
    basilar = (np.abs(lps[:, 0] - mid_x) < 6) & (lps[:, 1] > ica_y + 5) & (r >= 0.99 * voxel)
    assert basilar.sum() > 5, "no midline vessel behind the carotids (basilar)"
    assert np.ptp(lps[basilar, 2]) >= 5.0, "the midline vessel behind the carotids does not run up and down (basilar)"
    width = np.ptp(lps[:, 0])
    assert np.any(lps[:, 0] > mid_x + 0.3 * width) and np.any(lps[:, 0] < mid_x - 0.3 * width), \
        "the tree does not reach far laterally on both sides (middle cerebral arteries)"


def test_the_real_tree_has_at_least_twenty_branches(chris_vessels):
    """A graph of a few segments cannot carry a network flow model of the circle of Willis."""
    rows = [r for r in chris_vessels["rows"] if r["system"] == "artery"]
    assert len(rows) >= 20, f"only {len(rows)} arterial branch segments on the real TOF"


def test_the_real_tree_names_both_carotids_the_basilar_and_both_m1_in_their_places(chris_vessels):
    """Issue 26: L_ICA, R_ICA, basilar, L_MCA_M1 and R_MCA_M1 on the real TOF, in the right order
    in space (LPS: the patient's left is +x): the left ICA left of the basilar and of the right
    ICA, each M1 running out laterally from the top of its ICA."""
    from BrainMeshLib.vessels.graph import read_graph
    g = read_graph(chris_vessels["paths"]["centerlines"])
    pts = {}
    for s in g.segments:
        if s.name:
            pts.setdefault(s.name, []).append(s.points)
    pts = {k: np.vstack(v) for k, v in pts.items()}
    need = ["L_ICA", "R_ICA", "basilar", "L_MCA_M1", "R_MCA_M1"]
    assert all(n in pts for n in need), f"named on the real TOF: {sorted(pts)}; missing {[n for n in need if n not in pts]}"
    x = {k: float(np.mean(v[:, 0])) for k, v in pts.items()}
    assert x["L_ICA"] > x["basilar"] > x["R_ICA"], f"mean x (LPS mm): {x}"
    top = {t: pts[f"{t}_ICA"][np.argmax(pts[f"{t}_ICA"][:, 2])] for t in ("L", "R")}
    assert x["L_MCA_M1"] > top["L"][0] + 5.0, f"the left M1 (mean x {x['L_MCA_M1']:.1f}) is not lateral to its ICA's top {top['L']}"
    assert x["R_MCA_M1"] < top["R"][0] - 5.0, f"the right M1 (mean x {x['R_MCA_M1']:.1f}) is not lateral to its ICA's top {top['R']}"
    inlets = json.loads(chris_vessels["paths"]["report"].read_text(encoding="utf-8"))["anatomy"]["inlets"]
    assert {"L_ICA", "R_ICA"} <= set(inlets), inlets


def test_the_real_centerlines_fall_into_few_pieces_and_each_piece_apart_says_why(chris_vessels):
    """Issue 26: pieces <= max(4, 5 % of the branches); a piece left apart is listed with its reason."""
    from BrainMeshLib.vessels.graph import read_graph
    g = read_graph(chris_vessels["paths"]["centerlines"])
    comps = g.components()
    limit = max(4, 0.05 * len(g.segments))
    assert len(comps) <= limit, f"{len(comps)} centerline pieces for {len(g.segments)} branches (limit {limit:.1f})"
    summary = json.loads(chris_vessels["paths"]["report"].read_text(encoding="utf-8"))
    for system, key in (("artery", "arteries"), ("vein", "veins")):
        n = sum(1 for c in comps if g.segments[c[0]].system == system)
        apart = [j for j in summary["centerline_joins"].get(key, []) if j["action"] == "apart"]
        assert len(apart) == max(n - 1, 0), f"{system}: {n} pieces but {len(apart)} listed apart: {apart}"
        assert all(j["reason"] for j in apart)


def test_no_scalp_or_sinus_piece_is_inside_the_real_arterial_label(chris_vessels):
    """Bright scalp fat and the sinuses are bright in a TOF but are not arteries."""
    seg = chris_vessels["segmentation"]
    art = sitk.GetArrayViewFromImage(seg.arteries.mask) > 0
    if seg.veins is not None:
        ven = sitk.GetArrayViewFromImage(seg.veins) > 0
        assert not np.any(art & ven), "sinus voxels inside the arterial label"
    # scalp: within 5 mm of the outer edge (left, right, front, back) of the imaged head
    mra = chris_vessels["mra"]
    nz = np.argwhere(sitk.GetArrayViewFromImage(mra) > 0)
    corners = np.array([mra.TransformIndexToPhysicalPoint((int(i[2]), int(i[1]), int(i[0])))
                        for i in (nz.min(axis=0), nz.max(axis=0))])
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    idx = np.argwhere(art)
    lps = np.array([mra.TransformIndexToPhysicalPoint((int(i[2]), int(i[1]), int(i[0]))) for i in idx[::5]])
    edge = np.any((lps[:, :2] < lo[:2] + 5) | (lps[:, :2] > hi[:2] - 5), axis=1)
    assert edge.mean() < 0.02, f"{100 * edge.mean():.1f} % of the arterial label lies at the outer edge of the head (scalp)"


# ---------------------------------------------------------------- bad input

def test_a_constant_mra_is_refused_with_exit_2(tmp_path, capsys):
    """A blank volume must give one clear line, not a crash or an empty tree."""
    from BrainMeshLib.cli import main
    img = sitk.Image(40, 40, 30, sitk.sitkFloat32) + 100.0
    path = tmp_path / "blank.nii.gz"
    sitk.WriteImage(img, str(path))
    before = path.read_bytes()
    code = main(["vessels", "--mra", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, f"exit status {code} for a constant MRA (want 2)"
    assert len(err) == 1 and "MRA" in err[0], f"the message is not one line naming the MRA: {err}"
    assert path.read_bytes() == before, "the input was modified"
    assert not any((tmp_path / "out").glob("*.nii.gz")), "half-written output left behind"


def test_a_noise_mra_says_no_vessels_found_with_exit_2(tmp_path, capsys):
    """Pure noise has no tubes: the user must hear 'no vessels found', exit 2."""
    from BrainMeshLib.cli import main
    rng = np.random.default_rng(0)
    img = sitk.GetImageFromArray(rng.normal(100, 10, (40, 48, 48)).astype(np.float32))
    img.SetSpacing((0.6, 0.6, 0.9))
    path = tmp_path / "noise.nii.gz"
    sitk.WriteImage(img, str(path))
    code = main(["vessels", "--mra", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, f"exit status {code} for a noise MRA (want 2)"
    assert len(err) == 1 and "no vessels found" in err[0], f"unclear message: {err}"
    assert not (tmp_path / "out" / "vessel_labels.nii.gz").exists(), "output written for a noise volume"


# ---------------------------------------------------------------- user seeds ("seed here")

_SMALL_TUBE = ((3.0, 9.0, 10.0), (42.0, 9.0, 12.0), 1.0)      # start, end (LPS mm), radius mm


def _two_tubes_mra(path, spacing_mm: float = 0.5, size=(90, 70, 50)):
    """A small MRA with two tubes apart: a big bright one (seeded automatically) and a small dim one.

    Intensity: tissue 100 with noise 15; big tube (radius 2 mm) 1000; small tube
    (_SMALL_TUBE, radius 1 mm) 450, dimmer than the automatic seeds' level and not connected
    to the big one, so the automatic segmentation leaves it out.
    """
    xyz = np.indices(size[::-1]).reshape(3, -1).T[:, ::-1] * spacing_mm
    img = np.full(len(xyz), 100.0)

    def tube(a, b, r, value):
        a, b = np.asarray(a, float), np.asarray(b, float)
        t = np.clip((xyz - a) @ (b - a) / np.dot(b - a, b - a), 0, 1)
        d = np.linalg.norm(xyz - (a + t[:, None] * (b - a)), axis=1)
        return np.clip(r + 0.5 * spacing_mm - d, 0, spacing_mm) / spacing_mm * (value - 100.0), d <= r

    big, _ = tube((3, 25, 12), (42, 25, 12), 2.0, 1000.0)
    small, inside = tube(*_SMALL_TUBE, 450.0)
    img += big + small + np.random.default_rng(1).normal(0, 15, len(xyz))
    im = sitk.GetImageFromArray(img.reshape(size[::-1]).astype(np.float32))
    im.SetSpacing((spacing_mm,) * 3)
    sitk.WriteImage(im, str(path))
    truth = sitk.GetImageFromArray(inside.reshape(size[::-1]).astype(np.uint8))
    truth.CopyInformation(im)
    return truth


def _fiducials(path, points, coordinate_system="LPS", labels=None):
    doc = {"@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
                      "Schema/markups-schema-v1.0.3.json#",
           "markups": [{"type": "Fiducial", "coordinateSystem": coordinate_system,
                        "controlPoints": [{"id": str(k + 1), "label": (labels or [f"F-{k + 1}"] * len(points))[k],
                                           "position": list(map(float, p))} for k, p in enumerate(points)]}]}
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def seeded_tubes(tmp_path_factory):
    """The two-tube MRA through the CLI, without and with a seed (RAS fiducial) in the small tube."""
    from BrainMeshLib.cli import main
    tmp = tmp_path_factory.mktemp("seeds")
    truth = _two_tubes_mra(tmp / "mra.nii.gz")
    a, b, _ = _SMALL_TUBE
    mid = 0.5 * (np.array(a) + np.array(b))
    ras = mid * [-1, -1, 1]
    seeds = _fiducials(tmp / "seeds.mrk.json", [ras], coordinate_system="RAS")
    codes = {"auto": main(["vessels", "--mra", str(tmp / "mra.nii.gz"), "--out", str(tmp / "auto"), "--quiet"]),
             "seeded": main(["vessels", "--mra", str(tmp / "mra.nii.gz"), "--seeds", str(seeds),
                             "--out", str(tmp / "seeded"), "--quiet"])}
    return dict(tmp=tmp, truth=truth, codes=codes)


def test_a_seed_brings_in_a_vessel_the_automatic_seeding_missed(seeded_tubes):
    """"Seed here": a vessel the automatic seeds miss must join the arteries once the user seeds it."""
    from BrainMeshLib.io.vtkio import read_mesh
    from scipy.spatial import cKDTree
    assert seeded_tubes["codes"] == {"auto": 0, "seeded": 0}, f"exit codes {seeded_tubes['codes']}"
    truth = sitk.GetArrayViewFromImage(seeded_tubes["truth"]) > 0
    recall = {}
    for run in ("auto", "seeded"):
        lab = sitk.GetArrayFromImage(sitk.ReadImage(str(seeded_tubes["tmp"] / run / "vessel_labels.nii.gz")))
        recall[run] = np.count_nonzero((lab == 9) & truth) / np.count_nonzero(truth)
    assert recall["auto"] < 0.2, f"the automatic run already finds {100 * recall['auto']:.0f} % of the small tube: nothing to test"
    assert recall["seeded"] >= 0.8, f"with a seed only {100 * recall['seeded']:.0f} % of the small tube is artery (need >= 80 %)"
    cl = read_mesh(seeded_tubes["tmp"] / "seeded" / "centerlines.vtp")
    pts = numpy_support.vtk_to_numpy(cl.GetPoints().GetData())
    a, b, _ = _SMALL_TUBE
    axis = np.array(a) + np.linspace(0.15, 0.85, 30)[:, None] * (np.array(b) - np.array(a))
    d, _ = cKDTree(pts).query(axis)
    assert np.mean(d) <= 0.5, f"the seeded tube's centerline lies {np.mean(d):.2f} mm from its axis (need <= 0.5 mm)"


def test_a_seed_outside_the_image_is_refused_with_exit_2(tmp_path, capsys):
    """A seed placed in the wrong frame must be reported in one line before any work, exit 2."""
    from BrainMeshLib.cli import main
    _two_tubes_mra(tmp_path / "mra.nii.gz", size=(40, 40, 30))
    seeds = _fiducials(tmp_path / "seeds.mrk.json", [(5.0, 5.0, 5.0), (500.0, 5.0, 5.0)])
    code = main(["vessels", "--mra", str(tmp_path / "mra.nii.gz"), "--seeds", str(seeds),
                 "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, f"exit status {code} for a seed outside the MRA (want 2)"
    assert len(err) == 1 and "seed" in err[0] and "outside" in err[0], f"unclear message: {err}"
    assert not (tmp_path / "out" / "vessel_labels.nii.gz").exists(), "output written despite a bad seed"


def test_seed_files_are_read_in_lps_whatever_frame_slicer_wrote(tmp_path):
    """Slicer writes fiducials in LPS or RAS; a RAS file read as LPS would put the seed in the mirror vessel."""
    from BrainMeshLib.vessels.seeds import read_seed_points
    lps = read_seed_points(_fiducials(tmp_path / "a.mrk.json", [(1.0, 2.0, 3.0)]))
    ras = read_seed_points(_fiducials(tmp_path / "b.mrk.json", [(1.0, 2.0, 3.0)], coordinate_system="RAS"))
    vein = read_seed_points(_fiducials(tmp_path / "c.mrk.json", [(1.0, 2.0, 3.0)], labels=["vein 1"]), with_system=True)
    assert lps == [(1.0, 2.0, 3.0)], f"LPS file read as {lps}"
    assert ras == [(-1.0, -2.0, 3.0)], f"RAS (1, 2, 3) read as {ras}, not LPS (-1, -2, 3)"
    assert vein == [(1.0, 2.0, 3.0, "vein")], f"a point labelled 'vein' read as {vein}"
