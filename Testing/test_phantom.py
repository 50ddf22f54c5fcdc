"""The digital head phantom: is its truth a plausible adult head, and do its images agree with it?

Every accuracy check of BrainMesh measures against this phantom, so a wrong truth would make
every other test meaningless. Measured on the session phantom (T1 grid 1.5 mm, MRA 0.6 mm):
at 1.5 mm a layer of thickness t reads as a whole number of voxels, so thickness medians are
checked against the adult ranges widened by nothing more than that quantisation.
"""

import json

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.errors import InputError

MODALITIES = ("T1", "T2", "MRA", "MRV")


# ---------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def truth(phantom_dir):
    img = sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz"))
    return img, sitk.GetArrayFromImage(img)


@pytest.fixture(scope="module")
def transforms(phantom_dir):
    return json.loads((phantom_dir / "truth" / "transforms.json").read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def images(phantom_dir):
    return {m: sitk.ReadImage(str(phantom_dir / f"{m}.nii.gz")) for m in MODALITIES}


@pytest.fixture(scope="module")
def centerlines(phantom_dir):
    from BrainMeshLib.io.vtkio import read_mesh
    from vtk.util.numpy_support import vtk_to_numpy
    pd = read_mesh(phantom_dir / "truth" / "centerlines.vtp")
    pts = vtk_to_numpy(pd.GetPoints().GetData()).astype(float)
    radius = vtk_to_numpy(pd.GetPointData().GetArray("Radius")).astype(float)
    cd = pd.GetCellData()
    types = vtk_to_numpy(cd.GetArray("Type"))
    names_arr = cd.GetAbstractArray("Name")
    names = [names_arr.GetValue(i) for i in range(pd.GetNumberOfCells())]
    cells = []
    for i in range(pd.GetNumberOfCells()):
        ids = pd.GetCell(i).GetPointIds()
        cells.append(np.array([ids.GetId(k) for k in range(ids.GetNumberOfIds())]))
    return dict(pd=pd, points=pts, radius=radius, types=types, names=names, cells=cells)


def _matrix(transforms, m):
    return np.array(transforms[m]["matrix"], float)


def _map(points, matrix):
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _continuous_index(img, points):
    """[z, y, x] continuous indices of physical points (identity-direction grids)."""
    o, s = np.array(img.GetOrigin()), np.array(img.GetSpacing())
    d = np.array(img.GetDirection()).reshape(3, 3)
    idx = (np.atleast_2d(points) - o) @ d / s
    return idx[:, ::-1]


def _sample(img, arr, points, order=1):
    return ndimage.map_coordinates(arr.astype(np.float32), _continuous_index(img, points).T,
                                   order=order, mode="nearest")


def _segment_radius(cl, i):
    """The radius of segment *i* (its interior points carry it; nodes carry the largest)."""
    ids = cl["cells"][i]
    inner = ids[1:-1] if len(ids) > 2 else ids
    return float(np.median(cl["radius"][inner]))


# ---------------------------------------------------------------- labels

def test_every_label_of_the_table_is_present_and_nothing_else(truth):
    """A stage tested on the phantom must meet every compartment, with the contract's values."""
    _img, lab = truth
    present = set(np.unique(lab).tolist())
    expected = {0} | {lab_.value for lab_ in L.LABELS}
    assert present == expected, f"labels present {sorted(present)}, expected {sorted(expected)}"
    assert lab.dtype == np.uint8, f"truth labels are {lab.dtype}, not uint8"


#: which labels may touch which (face neighbours); everything else breaks the nesting
_ALLOWED = {
    0: {1}, L.SCALP: {0, L.SKULL}, L.SKULL: {L.SCALP, L.CSF},
    L.CSF: {L.SKULL, L.GREY_MATTER, L.ARTERIES, L.VEINS},
    L.GREY_MATTER: {L.CSF, L.WHITE_MATTER, *L.VENTRICLES, L.ARTERIES, L.VEINS},
    L.WHITE_MATTER: {L.GREY_MATTER, *L.VENTRICLES, L.ARTERIES, L.VEINS},
    L.LATERAL_VENTRICLES: {L.GREY_MATTER, L.WHITE_MATTER, L.ARTERIES, L.VEINS},
    L.THIRD_VENTRICLE: {L.GREY_MATTER, L.WHITE_MATTER, L.ARTERIES, L.VEINS},
    L.FOURTH_VENTRICLE: {L.GREY_MATTER, L.WHITE_MATTER, L.ARTERIES, L.VEINS},
    L.ARTERIES: {L.CSF, L.GREY_MATTER, L.WHITE_MATTER, *L.VENTRICLES, L.VEINS},
    L.VEINS: {L.CSF, L.GREY_MATTER, L.WHITE_MATTER, *L.VENTRICLES, L.ARTERIES},
}


def test_compartments_nest_like_a_head(truth):
    """Scalp outside skull outside CSF outside grey outside white matter; ventricles and vessels
    inside; only scalp touches the air. Surface and volume meshing rely on this nesting."""
    _img, lab = truth
    bad = {}
    for axis in range(3):
        a = np.moveaxis(lab, axis, 0)
        p, q = a[:-1].ravel(), a[1:].ravel()
        diff = p != q
        pairs = np.unique(np.stack([p[diff], q[diff]], 1), axis=0, return_counts=True)
        for (u, v), n in zip(*pairs):
            if v not in _ALLOWED[int(u)]:
                key = (L.BY_VALUE[u].name if u else "background", L.BY_VALUE[v].name if v else "background")
                bad[key] = bad.get(key, 0) + int(n)
    assert not bad, f"compartments touch that must not (face neighbours, voxel pairs): {bad}"


def _layer_thickness_mm(lab, spacing, layer, inner, outer):
    """Median over the outer face of *layer* of the distance to the *inner* region (mm)."""
    inner_mask = np.isin(lab, inner)
    d = ndimage.distance_transform_edt(~inner_mask, sampling=spacing[::-1])
    layer_mask = lab == layer
    face = layer_mask & ndimage.binary_dilation(np.isin(lab, outer)) & ~np.isin(lab, outer)
    return float(np.median(d[face])), int(face.sum())


@pytest.mark.parametrize("layer, inner, outer, low, high", [
    ("scalp", (L.SKULL,), (0,), 4.0, 7.0),
    ("skull", L.INTRACRANIAL + (L.ARTERIES, L.VEINS), (L.SCALP,), 5.0, 8.0),
    ("csf", (L.GREY_MATTER, L.WHITE_MATTER), (L.SKULL,), 1.0, 4.0),
    ("grey_matter", (L.WHITE_MATTER,), (L.CSF,), 2.5, 3.5),
])
def test_layers_are_as_thick_as_in_adults(truth, layer, inner, outer, low, high):
    """Scalp 4-7 mm, skull 5-8 mm, subarachnoid CSF 1-4 mm, cortex 2.5-3.5 mm (Hsu et al. 2015):
    the thickness checks of the compartment stage compare against these."""
    img, lab = truth
    t, n = _layer_thickness_mm(lab, np.array(img.GetSpacing()), L.BY_NAME[layer].value, inner, outer)
    assert n > 500, f"{layer}: only {n} voxels on its outer face"
    assert low <= t <= high, f"{layer} is {t:.2f} mm thick (median), adults {low}-{high} mm"


def test_the_cortex_is_equally_thick_everywhere_on_a_fine_grid():
    """Cortical thickness 2.5-3.5 mm not only on average: measured at 0.4 mm over a block of
    the lateral convexity (crowns, walls and fundi of many sulci), nearly every point of the pial
    surface lies 2.5-3.5 mm from white matter. Cortical-thickness checks rely on it."""
    from BrainMeshLib.phantom.anatomy import Grid, draw_anatomy, label_map
    an = draw_anatomy(np.random.default_rng(0))
    h = 0.4
    lo, hi = np.array([25.0, -25.0, -5.0]), np.array([75.0, 15.0, 35.0])
    grid = Grid(tuple(lo), (h, h, h), tuple(int(round((hi[i] - lo[i]) / h)) + 1 for i in range(3)))
    lab = label_map(an, grid)
    wm = lab == L.WHITE_MATTER
    d = ndimage.distance_transform_edt(~wm, sampling=h)
    pial = (lab == L.GREY_MATTER) & ndimage.binary_dilation(lab == L.CSF)
    t = d[pial] + 0.5 * h            # the pial surface lies half a voxel beyond its face voxels
    assert pial.sum() > 5000, f"only {int(pial.sum())} pial voxels in the block"
    ok = float(np.mean((t >= 2.5 - h) & (t <= 3.5 + h)))
    assert ok > 0.9, (f"only {100 * ok:.0f} % of the pial surface is 2.5-3.5 mm from white matter "
                      f"(median {np.median(t):.2f} mm, 5-95 % {np.percentile(t, 5):.2f}-{np.percentile(t, 95):.2f})")
    sulcal = (lab == L.CSF) & (ndimage.distance_transform_edt(lab != 0, sampling=h) > 0) & \
        ndimage.binary_erosion(np.isin(lab, (L.CSF, L.GREY_MATTER)), iterations=int(2 / h))
    assert sulcal.sum() > 1000, "no CSF-filled sulci between the gyri of the block"


@pytest.mark.parametrize("name, low, high", [
    ("grey_matter", 710, 980), ("white_matter", 400, 600), ("lateral_ventricles", 10, 25),
    ("third_ventricle", 0.5, 1.5), ("fourth_ventricle", 1.0, 3.0), ("csf", 100, 250),
])
def test_compartment_volumes_are_adult(truth, name, low, high):
    """Volumes in adult ranges (GM 710-980 mL, WM 450-550, lateral ventricles ~16 mL, third ~0.9,
    fourth ~1.8; subarachnoid CSF 100-250 mL, more than the paper's 30 mL, as in real adults).
    Measured on the 1.5 mm truth: a voxel counts wholly for one label, so volumes are unbiased."""
    img, lab = truth
    ml = float(np.count_nonzero(lab == L.BY_NAME[name].value)) * float(np.prod(img.GetSpacing())) / 1000
    assert low <= ml <= high, f"{name}: {ml:.1f} mL, expected {low}-{high} mL"


def test_lateral_ventricles_are_two_curved_horns(truth):
    """Two separate C-shaped ventricles: the centroid of a banana lies outside it."""
    img, lab = truth
    comps, n = ndimage.label(lab == L.LATERAL_VENTRICLES)
    assert n == 2, f"{n} lateral-ventricle components, expected 2"
    for k in (1, 2):
        c = np.round(ndimage.center_of_mass(comps == k)).astype(int)
        assert comps[tuple(c)] != k, "a lateral ventricle is not curved (its centroid lies inside it)"


# ---------------------------------------------------------------- vessels

def test_centerlines_carry_radius_type_branch_and_name(centerlines):
    """Vessel stages compare their graph to this one by segment: the arrays must be there."""
    pd = centerlines["pd"]
    assert pd.GetNumberOfLines() == pd.GetNumberOfCells() > 50, "too few vessel segments"
    for arr in ("Type", "BranchId"):
        assert pd.GetCellData().GetArray(arr) is not None, f"the centerlines carry no {arr}"
    names = set(centerlines["names"])
    for must in ("R_ICA", "L_ICA", "basilar", "Acomm", "L_MCA_M1", "R_PCA_P2", "SSS_1", "straight",
                 "L_transverse", "R_sigmoid"):
        assert must in names, f"no segment named {must}"
    assert set(np.unique(centerlines["types"]).tolist()) == {0, 1}, "need arteries (0) and veins (1)"


def test_segments_meet_at_shared_junction_points(centerlines):
    """Junctions share one point id, so a graph built from the file is connected."""
    ends = np.concatenate([[c[0], c[-1]] for c in centerlines["cells"]])
    ids, counts = np.unique(ends, return_counts=True)
    junctions = int(np.count_nonzero(counts >= 3))
    assert junctions > 40, f"only {junctions} junctions with three or more segments"
    import vtk
    conn = vtk.vtkPolyDataConnectivityFilter()
    conn.SetInputData(centerlines["pd"])
    conn.SetExtractionModeToAllRegions()
    conn.Update()
    assert conn.GetNumberOfExtractedRegions() == 2, \
        f"{conn.GetNumberOfExtractedRegions()} connected vessel trees, expected 2 (arteries, veins)"


def test_radii_follow_murrays_law_and_adult_sizes(centerlines):
    """r_parent^3 = sum r_child^3 at every junction (flows add), ICA 2.0-2.5 mm, basilar ~1.5 mm,
    SSS 3-4 mm, and cortical branches down to 0.5 mm: the flow stage depends on these radii."""
    cl = centerlines
    r = {i: _segment_radius(cl, i) for i in range(len(cl["cells"]))}
    by = {n: i for i, n in enumerate(cl["names"])}
    inflow, outflow, touch_acomm = {}, {}, set()
    for i, c in enumerate(cl["cells"]):
        outflow.setdefault(int(c[0]), []).append(i)
        inflow.setdefault(int(c[-1]), []).append(i)
        if cl["names"][i] == "Acomm":
            touch_acomm |= {int(c[0]), int(c[-1])}
    worst = 0.0
    for node in set(inflow) & set(outflow):
        if node in touch_acomm:
            continue
        a = sum(r[i] ** 3 for i in inflow[node])
        b = sum(r[i] ** 3 for i in outflow[node])
        worst = max(worst, abs(a - b) / b)
    assert worst < 0.02, f"Murray's law broken by {100 * worst:.1f} % at a junction"
    assert 2.0 <= r[by["R_ICA"]] <= 2.5 and 2.0 <= r[by["L_ICA"]] <= 2.5, "ICA radius outside 2.0-2.5 mm"
    assert 1.3 <= r[by["basilar"]] <= 1.7, f"basilar radius {r[by['basilar']]:.2f} mm, expected ~1.5"
    sss = [r[i] for i, n in enumerate(cl["names"]) if n.startswith("SSS")]
    assert 3.0 <= min(sss) and max(sss) <= 4.0, f"SSS radius {min(sss):.2f}-{max(sss):.2f} mm, expected 3-4"
    art = [r[i] for i in range(len(r)) if cl["types"][i] == 0]
    assert 0.5 <= min(art) <= 0.65, f"smallest artery {min(art):.2f} mm: branches should reach 0.5 mm"


def test_inlets_and_outlets_are_open_ends_at_the_skull_base(centerlines, truth):
    """Blood enters through both ICAs and the basilar and leaves through both sigmoid sinuses:
    their lower ends are open (one segment) and lie low in the cranial cavity, where the flow
    stage puts its boundary conditions."""
    img, lab = truth
    cl = centerlines
    cavity = np.nonzero(np.isin(lab, L.INTRACRANIAL).any(axis=(1, 2)))[0]
    z_lo = img.GetOrigin()[2] + cavity[0] * img.GetSpacing()[2]
    z_hi = img.GetOrigin()[2] + cavity[-1] * img.GetSpacing()[2]
    ends = np.concatenate([[c[0], c[-1]] for c in cl["cells"]])
    for name, which in (("R_ICA", 0), ("L_ICA", 0), ("basilar", 0), ("R_sigmoid", -1), ("L_sigmoid", -1)):
        i = cl["names"].index(name)
        pid = cl["cells"][i][which]
        assert np.count_nonzero(ends == pid) == 1, f"the {name} end is not an open end"
        z = cl["points"][pid][2]
        height = (z - z_lo) / (z_hi - z_lo)
        assert height < 0.25, f"the {name} end is {100 * height:.0f} % up the cranial cavity, not at its base"
        others = [c[which] for k, c in enumerate(cl["cells"]) if cl["types"][k] == cl["types"][i]]
        assert z <= np.percentile(cl["points"][others][:, 2], 20), f"{name} is not among the lowest ends"


def test_arteries_and_veins_never_share_a_lumen(centerlines):
    """Where a cortical artery passes a vein their lumens stay at least 0.5 mm apart, so a
    segmentation of the angiograms can tell the two trees apart on a sub-millimetre grid."""
    from scipy.spatial import cKDTree
    cl = centerlines
    dense = {0: [], 1: []}
    for i, c in enumerate(cl["cells"]):
        p, _t, _l = _resample_polyline(cl["points"][c], 0.3)
        dense[int(cl["types"][i])].append((p, _segment_radius(cl, i), cl["names"][i]))
    vp = np.vstack([p for p, _r, _n in dense[1]])
    vr = np.concatenate([np.full(len(p), r) for p, r, _n in dense[1]])
    vn = np.concatenate([[n] * len(p) for p, _r, n in dense[1]])
    tree = cKDTree(vp)
    worst = (np.inf, "", "")
    for p, r, name in dense[0]:
        d, j = tree.query(p, k=16, distance_upper_bound=12.0)
        ok = np.isfinite(d)
        if ok.any():
            gap = d[ok] - r - vr[j[ok]]
            k = int(np.argmin(gap))
            if gap[k] < worst[0]:
                worst = (float(gap[k]), name, str(vn[j[ok]][k]))
    assert worst[0] >= 0.5, f"artery {worst[1]} and vein {worst[2]} lumens are {worst[0]:.2f} mm apart"


def test_vessels_stay_inside_the_cranial_cavity(centerlines, truth):
    """Inlets and outlets sit at the skull base inside CSF; no vessel pierces bone or scalp."""
    img, lab = truth
    got = _sample(img, lab, centerlines["points"], order=0).astype(int)
    outside = np.isin(got, (0, L.SCALP, L.SKULL))
    assert not outside.any(), f"{int(outside.sum())} centerline points lie outside the cranial cavity"


def _resample_polyline(p, step_mm=0.25):
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, s[-1], step_mm)
    return np.column_stack([np.interp(t, s, p[:, k]) for k in range(3)]), t, s[-1]


def _lumen_radius_mm(img, arr, dense, owner, tree, seg, points, r):
    """Radius of one segment from its lumen cross-section: partial-volume area / length.

    Voxels are attributed to the nearest centerline point of any vessel; only those nearest to
    the middle of this segment (2 radii away from its ends) count. The lumen fraction of a
    voxel is (I - background) / (lumen - background) with both levels measured locally.
    """
    sp = np.array(img.GetSpacing())
    path, t, length = _resample_polyline(points)
    keep = (t > 2 * r + 1) & (t < length - 2 * r - 1)
    if keep.sum() < 8:
        return None
    mid = path[keep]
    lo = np.floor(_continuous_index(img, mid.min(0) - r - 3 * sp.max())[0]).astype(int)
    hi = np.ceil(_continuous_index(img, mid.max(0) + r + 3 * sp.max())[0]).astype(int)
    lo, hi = np.maximum(lo, 0), np.minimum(hi + 1, arr.shape)
    zz, yy, xx = np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij")
    idx = np.column_stack([xx.ravel(), yy.ravel(), zz.ravel()])
    phys = np.array(img.GetOrigin()) + idx * sp
    vals = arr[zz.ravel(), yy.ravel(), xx.ravel()]
    d, j = tree.query(phys)
    mine = (owner[j] == seg) & np.isin(j, np.nonzero(owner == seg)[0][keep])
    core = mine & (d < 0.5 * r)
    shell = mine & (d > r + 1.5 * sp.max()) & (d < r + 3 * sp.max())
    if core.sum() < 3 or shell.sum() < 10:
        return None
    lumen, background = float(np.median(vals[core])), float(np.median(vals[shell]))
    inside = mine & (d < r + 1.5 * sp.max())
    frac = np.clip((vals[inside] - background) / (lumen - background), 0.0, 1.0)
    area_length = frac.sum() * np.prod(sp)
    return float(np.sqrt(area_length / (np.pi * (t[keep][-1] - t[keep][0] + 0.25))))


@pytest.mark.parametrize("modality, type_", [("MRA", 0), ("MRV", 1)])
def test_voxelized_vessels_have_the_true_radius(images, transforms, centerlines, modality, type_):
    """Radius measured in the image (lumen cross-section area from partial volume, over the
    centerline length) within 10 % of the truth for vessels at least two voxels in radius:
    radius errors enter the flow simulation to the fourth power."""
    from scipy.spatial import cKDTree
    img = images[modality]
    arr = sitk.GetArrayFromImage(img).astype(np.float32)
    h = float(np.prod(img.GetSpacing()) ** (1 / 3))
    cl = centerlines
    m = _matrix(transforms, modality)
    dense, owner = [], []
    for i, c in enumerate(cl["cells"]):
        p, _t, _l = _resample_polyline(_map(cl["points"][c], m))
        dense.append(p)
        owner.append(np.full(len(p), i))
    owner = np.concatenate(owner)
    tree = cKDTree(np.vstack(dense))
    errors = {}
    for i, c in enumerate(cl["cells"]):
        r = _segment_radius(cl, i)
        if cl["types"][i] != type_ or r < 2 * h:
            continue
        est = _lumen_radius_mm(img, arr, dense, owner, tree, i, _map(cl["points"][c], m), r)
        if est is not None:
            errors[cl["names"][i]] = (est - r) / r
    assert len(errors) >= 3, f"only {len(errors)} {modality} segments are two voxels in radius"
    worst = max(errors, key=lambda k: abs(errors[k]))
    assert abs(errors[worst]) < 0.10, \
        f"{modality}: {worst} radius off by {100 * errors[worst]:+.1f} % (all: " \
        + ", ".join(f"{k} {100 * v:+.0f}%" for k, v in errors.items()) + ")"


@pytest.mark.parametrize("modality, type_", [("MRA", 0), ("MRV", 1)])
def test_truth_transform_maps_vessels_onto_bright_voxels(images, transforms, centerlines, modality, type_):
    """T1-space centerlines mapped through transforms.json land on the bright lumen, and a 2 mm
    error in the transform loses it: registration accuracy is scored with these transforms."""
    img = images[modality]
    arr = sitk.GetArrayFromImage(img).astype(np.float32)
    cl = centerlines
    sel = np.concatenate([c[1:-1] for i, c in enumerate(cl["cells"]) if cl["types"][i] == type_])
    m = _matrix(transforms, modality)
    on = float(np.mean(_sample(img, arr, _map(cl["points"][sel], m))))
    head = arr[arr > 0.02 * arr.max()]
    background = float(np.median(head))
    shifted = m.copy()
    shifted[:3, 3] += np.array([2.0, -2.0, 2.0]) / np.sqrt(3)
    off = float(np.mean(_sample(img, arr, _map(cl["points"][sel], shifted))))
    assert on > 2.0 * background, f"{modality}: mean {on:.0f} on the mapped vessels, background {background:.0f}"
    assert off < 0.8 * on, f"{modality}: a 2 mm transform error keeps {off:.0f} of {on:.0f}: the check is blind"


# ---------------------------------------------------------------- images

def _label_means(images, transforms, truth, modality):
    """Mean intensity per truth label (eroded by one voxel) of *modality* resampled onto the T1."""
    img_t1, lab = truth
    m = _matrix(transforms, modality)
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(m[:3, :3].ravel().tolist())
    tx.SetTranslation(m[:3, 3].tolist())
    res = sitk.GetArrayFromImage(sitk.Resample(images[modality], img_t1, tx, sitk.sitkLinear, 0.0,
                                               sitk.sitkFloat32))
    out = {}
    for lab_ in L.LABELS:
        core = ndimage.binary_erosion(lab == lab_.value)
        if lab_.value in (L.ARTERIES, L.VEINS) or core.sum() < 20:
            core = lab == lab_.value
        out[lab_.name] = float(res[core].mean())
    return out


def test_t1_and_t2_contrasts_are_those_of_3t_scans(images, transforms, truth):
    """T1: WM > GM > CSF, fat bright, bone dark; T2: CSF brightest, GM > WM, bone dark, vessels
    void. The compartment stage classifies tissues by exactly these orderings."""
    t1 = _label_means(images, transforms, truth, "T1")
    assert t1["white_matter"] > 1.1 * t1["grey_matter"] > 1.1 * t1["csf"], f"T1 means {t1}"
    assert t1["scalp"] > t1["white_matter"] and t1["skull"] < 0.5 * t1["csf"], f"T1 means {t1}"
    t2 = _label_means(images, transforms, truth, "T2")
    assert t2["lateral_ventricles"] > 1.5 * t2["grey_matter"] > 1.5 * t2["white_matter"], f"T2 means {t2}"
    assert t2["skull"] < 0.5 * t2["white_matter"], f"T2 means {t2}"
    assert t2["veins"] < t2["csf"] and t2["arteries"] < t2["csf"], f"T2 vessels are not flow voids: {t2}"


def test_boundaries_carry_partial_volume(images, truth):
    """A T1 voxel on the grey/white boundary mixes both tissues, as in a scanner: on average
    white-matter voxels next to grey matter are darker than deep white matter and grey-matter
    voxels next to white matter brighter than the rest of the cortex. Segmentation accuracy
    at 1 mm depends on modelling this."""
    img_t1, lab = truth
    t1 = sitk.GetArrayFromImage(images["T1"]).astype(float)   # the T1 shares the truth grid
    gm, wm = lab == L.GREY_MATTER, lab == L.WHITE_MATTER
    wm_edge, gm_edge = wm & ndimage.binary_dilation(gm), gm & ndimage.binary_dilation(wm)
    wm_core = ndimage.binary_erosion(wm, iterations=2)
    gm_core = gm & ~ndimage.binary_dilation(wm, iterations=2)
    contrast = t1[wm_core].mean() - t1[gm_core].mean()
    assert contrast > 0, "no grey/white contrast on the T1"
    darker = (t1[wm_core].mean() - t1[wm_edge].mean()) / contrast
    brighter = (t1[gm_edge].mean() - t1[gm_core].mean()) / contrast
    assert darker > 0.05 and brighter > 0.05, \
        (f"boundary voxels are not mixed: white matter at the edge {100 * darker:.0f} % of the contrast "
         f"darker, grey matter {100 * brighter:.0f} % brighter (expected > 5 %; a 1.5 mm box gives ~12 %)")


def test_angiograms_show_their_own_vessels(images, transforms, truth):
    """TOF-MRA: arteries bright, static tissue suppressed, other veins dark; MRV: veins bright,
    arteries dim. The vessel stage separates arteries from veins this way."""
    mra = _label_means(images, transforms, truth, "MRA")
    assert mra["arteries"] > 2.0 * mra["grey_matter"], f"MRA means {mra}"
    assert mra["arteries"] > 1.5 * mra["veins"], f"MRA means {mra}"
    mrv = _label_means(images, transforms, truth, "MRV")
    assert mrv["veins"] > 3.0 * mrv["white_matter"] and mrv["veins"] > 2.0 * mrv["arteries"], f"MRV means {mrv}"


def test_noise_is_the_requested_fraction_of_the_reference_signal(images, transforms, truth):
    """Rician noise sigma = 3 % of the reference signal (1000): in air the magnitude is Rayleigh,
    mean = sigma sqrt(pi / 2). Denoising and segmentation tests rely on the stated level."""
    img_t1, lab = truth
    far = sitk.GetImageFromArray((ndimage.distance_transform_edt(lab == 0) > 5).astype(np.uint8))
    far.CopyInformation(img_t1)
    for m in MODALITIES:
        inv = np.linalg.inv(_matrix(transforms, m))
        tx = sitk.AffineTransform(3)
        tx.SetMatrix(inv[:3, :3].ravel().tolist())
        tx.SetTranslation(inv[:3, 3].tolist())
        air = sitk.GetArrayFromImage(sitk.Resample(far, images[m], tx, sitk.sitkNearestNeighbor, 0)) > 0
        vals = sitk.GetArrayFromImage(images[m])[air].astype(float)
        assert vals.size > 1000, f"{m}: too little air to measure the noise"
        sigma = vals.mean() / np.sqrt(np.pi / 2)
        assert abs(sigma - 30.0) < 3.0, f"{m}: noise sigma {sigma:.1f}, expected 30 (3 % of 1000)"


def test_a_smooth_bias_field_of_the_requested_amplitude_shades_each_image(images, transforms, truth):
    """With the default 20 % bias the white matter is not flat: its local mean varies by a few
    tens of percent across the head, slowly, as a receive coil makes it. Bias correction is
    tested on exactly this."""
    for m in ("T1", "T2"):
        img_t1, lab = truth
        mat = _matrix(transforms, m)
        tx = sitk.AffineTransform(3)
        tx.SetMatrix(mat[:3, :3].ravel().tolist())
        tx.SetTranslation(mat[:3, 3].tolist())
        res = sitk.GetArrayFromImage(sitk.Resample(images[m], img_t1, tx, sitk.sitkLinear, 0.0, sitk.sitkFloat32))
        wm = ndimage.binary_erosion(lab == L.WHITE_MATTER, iterations=2)
        num = ndimage.uniform_filter(np.where(wm, res, 0.0), 7)
        den = ndimage.uniform_filter(wm.astype(float), 7)
        local = num[den > 0.5] / den[den > 0.5]
        spread = (np.percentile(local, 97.5) - np.percentile(local, 2.5)) / np.median(local)
        assert 0.1 < spread < 0.6, f"{m}: white matter varies by {100 * spread:.0f} % across the head, " \
            "expected a 20 % bias field to make it vary by 10-60 %"


def test_the_superior_sagittal_sinus_is_partly_bright_on_tof(images, transforms, centerlines):
    """On real TOF-MRA the slow, in-plane sagittal sinus keeps some signal near the torcula
    while the other sinuses are dark; a vessel stage must not call it an artery."""
    img = images["MRA"]
    arr = sitk.GetArrayFromImage(img).astype(np.float32)
    cl = centerlines
    m = _matrix(transforms, "MRA")
    size = np.array(img.GetSize())

    def mean_on(name):
        vals = []
        for i, c in enumerate(cl["cells"]):
            if cl["names"][i] == name:
                idx = _continuous_index(img, _map(cl["points"][c[1:-1]], m))[:, ::-1]
                inside = np.all((idx >= 0) & (idx <= size - 1), axis=1)
                vals.append(_sample(img, arr, _map(cl["points"][c[1:-1]], m))[inside])
        vals = np.concatenate(vals)
        assert vals.size > 5, f"no {name} inside the MRA slab"
        return float(np.mean(vals))

    last = max(int(n[4:]) for n in cl["names"] if n.startswith("SSS_"))
    sss, transverse = mean_on(f"SSS_{last}"), min(mean_on("R_transverse"), mean_on("L_transverse"))
    assert sss > 2.0 * transverse, f"MRA: posterior SSS {sss:.0f} vs transverse sinus {transverse:.0f}"


def test_each_modality_has_its_own_grid_and_a_rigid_misalignment(images, transforms, phantom_dir):
    """T2, MRA and MRV come on their own grids and up to 10 degrees / 10 mm off the T1, as real
    series do, so the registration stage has real work."""
    s = json.loads((phantom_dir / "truth" / "phantom.json").read_text(encoding="utf-8"))["spacing_mm"]
    expected = {"T1": (1, 1, 1), "T2": (1, 1, 1.5), "MRA": (0.4, 0.4, 0.6), "MRV": (0.5, 1, 0.5)}
    for m, sp in expected.items():
        got = images[m].GetSpacing()
        assert np.allclose(got, np.array(sp) * s, atol=1e-4), f"{m} spacing {got}, expected {np.array(sp) * s}"
    t1_z = images["T1"].GetSize()[2] * images["T1"].GetSpacing()[2]
    mra_z = images["MRA"].GetSize()[2] * images["MRA"].GetSpacing()[2]
    assert mra_z < 0.7 * t1_z, f"the MRA covers {mra_z:.0f} mm of {t1_z:.0f}: it should be a slab"
    assert np.allclose(_matrix(transforms, "T1"), np.eye(4)), "the T1 transform is not the identity"
    for m in ("T2", "MRA", "MRV"):
        mat = _matrix(transforms, m)
        R = mat[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0, f"{m}: not a rotation"
        angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        assert abs(angle - transforms[m]["rotation_deg"]) < 1e-6, f"{m}: matrix and rotation_deg disagree"
        assert 1.0 <= angle <= 10.0, f"{m}: rotation {angle:.1f} degrees, expected up to 10"
        shift = np.linalg.norm(transforms[m]["translation_mm"])
        assert 1.0 <= shift <= 10.0, f"{m}: translation {shift:.1f} mm, expected up to 10"
        assert images[m].GetOrigin() != images["T1"].GetOrigin(), f"{m} shares the T1 grid"


def test_bad_arguments_are_refused_with_one_clear_line(tmp_path):
    """Out-of-range noise, bias, spacing or seed: InputError, and nothing is written."""
    from BrainMeshLib.phantom.writer import write_phantom
    out = tmp_path / "never"
    for kw in (dict(noise=-0.01), dict(noise=0.5), dict(bias=0.9), dict(bias=-0.1),
               dict(spacing_mm=0.1), dict(spacing_mm=float("nan")), dict(seed=-1), dict(seed=1.5)):
        with pytest.raises(InputError) as err:
            write_phantom(out, **kw)
        assert "\n" not in str(err.value), f"{kw}: the message spans several lines"
    assert not out.exists(), "a refused phantom left output behind"


def test_progress_is_reported_and_cancelling_writes_nothing(tmp_path):
    """The Slicer logic shows the phantom's progress and may cancel it: fractions rise, and a
    cancelled phantom leaves no files behind."""
    from BrainMeshLib.core.errors import Cancelled
    from BrainMeshLib.phantom.writer import write_phantom
    from BrainMeshLib.core.progress import Progress
    seen = []

    def callback(stage, fraction, message):
        seen.append(fraction)
        return fraction > 0.5

    out = tmp_path / "cancelled"
    with pytest.raises(Cancelled):
        write_phantom(out, spacing_mm=4.0, progress=Progress(callback=callback, quiet=True))
    assert len(seen) >= 3 and all(b >= a for a, b in zip(seen, seen[1:])), f"progress fractions {seen}"
    assert not out.exists() or not any(out.rglob("*")), "a cancelled phantom left files behind"


def test_a_person_can_check_the_phantom_in_a_picture(images, truth, output_dir):
    """Numbers can hide a head that looks wrong: Testing/_output/phantom.png shows the truth
    and the four images (mid slices; maximum-intensity projections for MRA and MRV)."""
    matplotlib = pytest.importorskip("matplotlib")   # test extra (see pyproject)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    _img, lab = truth
    colors = np.zeros((11, 3))
    for lab_ in L.LABELS:
        colors[lab_.value] = lab_.color_float
    fig, ax = plt.subplots(2, 5, figsize=(20, 8))
    nz, ny, nx = lab.shape
    ax[0, 0].imshow(lab[nz // 2 + 5], cmap=ListedColormap(colors), vmin=0, vmax=10, interpolation="nearest")
    ax[1, 0].imshow(lab[::-1, :, nx // 2 + 3], cmap=ListedColormap(colors), vmin=0, vmax=10, interpolation="nearest")
    ax[0, 0].set_title("truth labels")
    for k, m in enumerate(MODALITIES, start=1):
        a = sitk.GetArrayFromImage(images[m]).astype(np.float32)
        sp = images[m].GetSpacing()
        if m in ("MRA", "MRV"):
            top, side = a.max(axis=0), a.max(axis=2)[::-1]
        else:
            top, side = a[a.shape[0] // 2 + 3], a[::-1, :, a.shape[2] // 2 + 3]
        hi = np.percentile(a, 99.8)
        ax[0, k].imshow(top, cmap="gray", vmin=0, vmax=hi, aspect=sp[1] / sp[0])
        ax[1, k].imshow(side, cmap="gray", vmin=0, vmax=hi, aspect=sp[2] / sp[1])
        ax[0, k].set_title(m + (" (MIP)" if m in ("MRA", "MRV") else ""))
    for a in ax.ravel():
        a.set_axis_off()
    fig.tight_layout()
    path = output_dir / "phantom.png"
    fig.savefig(path, dpi=60)
    plt.close(fig)
    assert path.stat().st_size > 20_000, f"{path} is nearly empty"


# ---------------------------------------------------------------- CLI and determinism

@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The same small phantom written by the CLI and by the API."""
    from BrainMeshLib.cli import main
    from BrainMeshLib.phantom.writer import write_phantom
    a = tmp_path_factory.mktemp("cli")
    b = tmp_path_factory.mktemp("api")
    rc = main(["phantom", "--out", str(a), "--spacing", "2", "--seed", "3", "--quiet"])
    write_phantom(b, seed=3, spacing_mm=2.0)
    return rc, a, b


_FILES = ("T1.nii.gz", "T2.nii.gz", "MRA.nii.gz", "MRV.nii.gz", "truth/labels.nii.gz",
          "truth/transforms.json", "truth/centerlines.vtp", "truth/phantom.json")


def test_the_command_line_writes_every_file(two_runs):
    """`brainmesh phantom --out DIR --spacing 2` is the README's way to get test data."""
    rc, a, _b = two_runs
    assert rc == 0, f"brainmesh phantom exited {rc}"
    missing = [f for f in _FILES if not (a / f).is_file()]
    assert not missing, f"brainmesh phantom did not write {missing}"
    leftovers = [p.name for p in a.rglob(".tmp-*")]
    assert not leftovers, f"temporary files left behind: {leftovers}"


def test_same_seed_gives_byte_identical_files(two_runs):
    """Reproducible truth: a failing check can be rerun on exactly the same data."""
    _rc, a, b = two_runs
    differ = [f for f in _FILES if (a / f).read_bytes() != (b / f).read_bytes()]
    assert not differ, f"two runs with the same seed differ in {differ}"
    for f in _FILES:
        if f.endswith(".gz"):
            head = (a / f).read_bytes()[:10]
            assert head[4:8] == b"\0\0\0\0", f"{f}: the gzip header carries a time stamp"


def test_bad_command_line_input_exits_2_and_writes_nothing(tmp_path, capsys):
    """A user typo gives exit status 2 with one line, not a traceback or a half phantom."""
    from BrainMeshLib.cli import main
    out = tmp_path / "bad"
    rc = main(["phantom", "--out", str(out), "--noise", "2"])
    err = capsys.readouterr().err.strip()
    assert rc == 2, f"--noise 2 exited {rc}, expected 2"
    assert len(err.splitlines()) == 1, f"expected one line on stderr, got: {err!r}"
    assert not out.exists(), "a refused phantom left output behind"
