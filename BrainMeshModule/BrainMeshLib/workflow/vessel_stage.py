"""The vessel pipeline: MRA/MRV -> vessel labels, surfaces, centerlines, graph; then hex mesh and flow.

Called by the ``brainmesh`` CLI (vessels, hexmesh, flow) and by the Slicer logic.
"""

from pathlib import Path
from typing import Optional

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.core.run_paths import RunPaths
from BrainMeshLib.flow.dye import dye_polydata, dye_table, run_dye
from BrainMeshLib.flow.network import flow_polydata, flow_table, solve_flow
from BrainMeshLib.hexmesh.builder import build_hexmesh, write_gmsh
from BrainMeshLib.hexmesh.quality import quality_rows, quality_table
from BrainMeshLib.io.imageio import read_image, validate_image, write_image
from BrainMeshLib.io.markups import write_centerlines_mrk_json
from BrainMeshLib.io.segio import write_label_seg_nrrd
from BrainMeshLib.io.vtkio import write_mesh
from BrainMeshLib.registration.rigid import register_rigid
from BrainMeshLib.vessels.anatomy import head_frame_from_image, HeadFrame, name_arteries, set_names
from BrainMeshLib.vessels.branches import branch_rows, system_volumes_ml, write_branches_tsv
from BrainMeshLib.vessels.centerlines import ARTERY, branches_to_polydata, CenterlineReport, extract_centerlines, VEIN
from BrainMeshLib.vessels.connectivity import join_pieces
from BrainMeshLib.vessels.graph import read_graph, VesselGraph
from BrainMeshLib.vessels.seeds import normalise_seeds, seeds_on_grid
from BrainMeshLib.vessels.segmentation import segment_arteries_and_veins
from BrainMeshLib.vessels.surfaces import mask_surface, transform_polydata, wall_surface
from BrainMeshLib.vessels.vmtk_shim import require_vmtk


# ---- vessels (owner: vessel segmentation) ----
def run_vessels(mra, mrv, out_dir: Path, reference=None, progress: Optional[Progress] = None,
                mra_transform=None, mrv_transform=None, seeds_lps=None) -> dict:
    """MRA (and MRV) -> out_dir/vessel_labels.nii.gz, vessels.seg.nrrd, surfaces/arteries.vtp,
    veins.vtp, centerlines.vtp, centerlines.mrk.json, branches.tsv.

    Parameters
    ----------
    mra, mrv : paths or images; *mrv* optional.
    reference : optional grid of the outputs (the T1); its physical space is the output frame.
    mra_transform, mrv_transform : optional rigid transforms (sitk.Transform or .tfm path)
        mapping reference points to MRA / MRV points (``brainmesh register`` output); when
        given, that registration is not repeated.
    seeds_lps : optional list of extra seeds ("seed here" for vessels the automatic seeding
        missed): points (x, y, z) in LPS mm of the output frame (the reference when given,
        else the MRA), or (x, y, z, system) with system "artery" (the default) or "vein".
        Each point starts the fast-marching front of its system (BrainMeshLib.vessels.seeds), and the
        vessel piece it reaches is kept in that system even when it is not connected to the
        rest of the tree. A vein seed lies in the MRV when one is given, else in the MRA. A
        point outside that image raises InputError. From a Slicer fiducial file:
        ``BrainMeshLib.vessels.seeds.read_seed_points(path, with_system=True)`` (CLI ``--seeds``).
    """
    import numpy as np
    import SimpleITK as sitk



    require_vmtk()   # before any work: without it every centerline would fail, one by one
    progress = progress or silent()
    out_dir = Path(out_dir)

    def load(x, what, **kw):
        if x is None:
            return None
        return validate_image(x, what, **kw) if isinstance(x, sitk.Image) else read_image(x, what, **kw)

    mra_img = load(mra, "MRA")
    mrv_img = load(mrv, "MRV")
    ref_img = load(reference, "--reference", allow_constant=True)
    # frames: the output frame is the reference (T1) when given, else the MRA's
    to_mra = to_mrv = None            # output points -> MRA / MRV points
    mra_to_mrv = None
    def transform_of(t):
        return sitk.ReadTransform(str(t)) if isinstance(t, (str, Path)) else t

    mra_transform, mrv_transform = transform_of(mra_transform), transform_of(mrv_transform)
    if ref_img is not None and mra_transform is not None:
        to_mra = mra_transform
    elif ref_img is not None:
        progress(0.02, "registering the MRA to the reference")
        to_mra = register_rigid(ref_img, mra_img, progress=progress.sub("register MRA", 0.02, 0.1)).transform
    if mrv_img is not None and to_mra is not None and mrv_transform is not None:
        # MRA points -> reference points -> MRV points
        mra_to_mrv = sitk.CompositeTransform([mrv_transform, to_mra.GetInverse()])
    elif mrv_img is not None:
        progress(0.1, "registering the MRV to the MRA")
        mra_to_mrv = register_rigid(mra_img, mrv_img, progress=progress.sub("register MRV", 0.1, 0.2)).transform
    if mra_to_mrv is not None:
        to_mrv = (sitk.CompositeTransform([mra_to_mrv, to_mra]) if to_mra is not None else mra_to_mrv)
    vein_grid_to = to_mrv if mrv_img is not None else to_mra
    # user seeds, on the grid of the image their system is segmented in
    seeds = normalise_seeds(seeds_lps)
    a_pts = [s[:3] for s in seeds if s[3] == "artery"]
    v_pts = [s[:3] for s in seeds if s[3] == "vein"]
    artery_seeds = seeds_on_grid(a_pts, mra_img, "MRA", to_mra) if a_pts else None
    vein_seeds = None
    if v_pts:
        vein_seeds = (seeds_on_grid(v_pts, mrv_img, "MRV", to_mrv) if mrv_img is not None
                      else seeds_on_grid(v_pts, mra_img, "MRA", to_mra))
    both = segment_arteries_and_veins(mra_img, mrv_img, mra_to_mrv, artery_seeds=artery_seeds, vein_seeds=vein_seeds,
                                      progress=progress.sub("segmentation", 0.2, 0.55))

    # labels on the output grid: the reference, else the MRA grid; a voxel is a vein where
    # the venous mask covers it, else an artery (one label per voxel)
    grid = ref_img if ref_img is not None else mra_img
    ident = sitk.Transform(3, sitk.sitkIdentity)

    def onto_grid(mask, transform):
        res = sitk.Resample(sitk.Cast(mask, sitk.sitkFloat32), grid, transform or ident, sitk.sitkLinear, 0.0)
        return sitk.GetArrayFromImage(res) >= 0.5

    lab = np.zeros(sitk.GetArrayViewFromImage(grid).shape, np.uint8)
    lab[onto_grid(both.arteries.mask, to_mra)] = L.ARTERIES
    if both.veins is not None:
        lab[onto_grid(both.veins, vein_grid_to)] = L.VEINS
    labels = sitk.GetImageFromArray(lab)
    labels.CopyInformation(grid)

    systems = [("arteries", both.arteries.mask, both.arteries, to_mra),
               ("veins", both.veins, both.vein_segmentation, vein_grid_to)]
    extra = {"notes": both.notes, "dropped_artery_pieces": [d.__dict__ for d in both.arteries.dropped[:50]],
             "user_seeds_lps_mm": [list(s) for s in seeds]}
    frame = head_frame_from_image(ref_img if ref_img is not None else mra_img)
    result = _vessel_outputs(labels, systems, out_dir, progress.sub("surfaces and centerlines", 0.6, 1.0), extra,
                             frame=frame)
    result.update(segmentation=both, to_mra=to_mra, to_mrv=to_mrv)
    return result


def run_vessels_from_labels(labels, out_dir: Path, reference=None, progress: Optional[Progress] = None) -> dict:
    """The review loop: an edited vessel label map -> the same outputs as :func:`run_vessels`.

    Everything downstream of the segmentation is redone from the label map (label 9
    arteries, 10 veins; other values are ignored): surfaces/arteries.vtp and veins.vtp
    (contoured from the masks, :func:`BrainMeshLib.vessels.surfaces.mask_surface`), centerlines
    with radii, the graph, branches.tsv, vessel_labels.nii.gz, vessels.seg.nrrd,
    centerlines.mrk.json and vessels.json, all under *out_dir* with the names of
    :func:`run_vessels`. No image intensity is needed, so an erased branch disappears and a
    painted tube becomes a branch exactly as drawn.

    Parameters
    ----------
    labels : path or sitk.Image
        The edited vessel label map (e.g. vessel_labels.nii.gz after editing), in LPS mm of
        the output frame.
    out_dir : path
        Output folder (files are replaced atomically).
    reference : path or sitk.Image, optional
        Grid for vessel_labels.nii.gz and vessels.seg.nrrd (nearest-neighbour resampling);
        surfaces and centerlines are always computed on the grid of *labels*. Both must be in
        the same physical (LPS) space.
    progress : Progress, optional

    Returns
    -------
    dict with "paths" (same keys as :func:`run_vessels`: labels, seg, arteries, veins,
    centerlines, markups, branches, report), "labels", "centerlines", "surfaces", "rows",
    "centerline_report", "summary". Raises InputError when the map holds no voxel of label
    9 or 10, or when no centerline can be extracted.
    """
    import numpy as np
    import SimpleITK as sitk



    require_vmtk()
    progress = progress or silent()
    what = "vessel labels"
    if isinstance(labels, sitk.Image):
        lab_img = validate_image(labels, what, allow_constant=True)
    else:
        lab_img = read_image(labels, what, allow_constant=True, pixel_type=None)
    arr = sitk.GetArrayFromImage(lab_img)
    if not np.all(np.isfinite(arr)) or not np.allclose(arr, np.round(arr)):
        raise InputError(f"{what}: values are not whole numbers; give a label map (9 arteries, 10 veins)")
    arr = np.round(arr).astype(np.int64)
    if not np.any((arr == L.ARTERIES) | (arr == L.VEINS)):
        raise InputError(f"{what}: no voxel has label {L.ARTERIES} (arteries) or {L.VEINS} (veins)")
    progress(0.02, "reading the edited vessel labels")

    def system_mask(value):
        m = sitk.GetImageFromArray((arr == value).astype(np.uint8))
        m.CopyInformation(lab_img)
        return m if np.any(arr == value) else None

    clean = sitk.GetImageFromArray(np.where(np.isin(arr, (L.ARTERIES, L.VEINS)), arr, 0).astype(np.uint8))
    clean.CopyInformation(lab_img)
    notes = []
    ignored = sorted(set(np.unique(arr).tolist()) - {0, L.ARTERIES, L.VEINS})
    if ignored:
        notes.append(f"labels {ignored} ignored (only {L.ARTERIES} arteries and {L.VEINS} veins are vessels)")
    out_labels = clean
    if reference is not None:
        ref_img = (validate_image(reference, "--reference", allow_constant=True) if isinstance(reference, sitk.Image)
                   else read_image(reference, "--reference", allow_constant=True))
        out_labels = sitk.Resample(clean, ref_img, sitk.Transform(3, sitk.sitkIdentity),
                                   sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    systems = [("arteries", system_mask(L.ARTERIES), None, None), ("veins", system_mask(L.VEINS), None, None)]
    extra = {"notes": notes + ["recomputed from an edited vessel label map"]}
    frame = head_frame_from_image(ref_img) if reference is not None else HeadFrame()
    return _vessel_outputs(out_labels, systems, out_dir, progress.sub("surfaces and centerlines", 0.05, 1.0), extra,
                           frame=frame)


def _vessel_outputs(labels, systems, out_dir: Path, progress: Progress, summary_extra: dict,
                    frame: Optional[HeadFrame] = None) -> dict:
    """The common tail of :func:`run_vessels` and :func:`run_vessels_from_labels`.

    Surfaces and centerlines per system on the grid it was segmented on, mapped into the
    output frame; the branch table; then every output file, written only once everything
    is computed.

    Parameters
    ----------
    labels : sitk.Image
        uint8 label map (9 arteries, 10 veins) on the output grid.
    systems : list of (name, mask, segmentation, to_grid)
        name "arteries" or "veins"; mask on its segmentation grid (None: system absent);
        segmentation a VesselSegmentation whose intensity and wall level give a sub-voxel
        wall (None: the mask is contoured); to_grid maps output-frame points to the
        segmentation grid's points (None: identity).
    summary_extra : dict
        Added to vessels.json.
    frame : HeadFrame, optional
        The head's axes for the anatomical names (BrainMeshLib.vessels.anatomy).
    """
    import json

    import numpy as np
    import SimpleITK as sitk



    out_dir = Path(out_dir)
    progress(0.0, "surfaces")
    report = CenterlineReport()
    vtypes = {"arteries": ARTERY, "veins": VEIN}
    spans = {"arteries": (0.05, 0.7), "veins": (0.7, 0.93)}
    out_systems, surfaces, joins = [], {}, {}
    for name, mask, seg, to_grid in systems:
        if mask is None or not np.any(sitk.GetArrayViewFromImage(mask)):
            continue
        if seg is not None and seg.wall_map is not None and seg.image is not None:
            surf = wall_surface(seg.image, seg.wall_map, mask, seg.width)
        else:
            surf = mask_surface(mask)
        lo, hi = spans[name]
        pieces = extract_centerlines(surf, mask, progress=progress.sub(f"{name} centerlines", lo, hi), report=report)
        pieces, joins[name] = join_pieces(pieces, mask)
        inverse = to_grid.GetInverse() if to_grid is not None else None
        if inverse is not None:
            surf = transform_polydata(surf, inverse)
            pieces = [(tuple(np.array([inverse.TransformPoint(tuple(map(float, p))) for p in b]).reshape(-1, 3)
                             for b in br), rad, ends,
                       np.array([inverse.TransformPoint(tuple(map(float, p))) for p in npts]).reshape(-1, 3), nr)
                      for br, rad, ends, npts, nr in pieces]
        surfaces[name] = surf
        out_systems.append((vtypes[name], pieces))
    centerlines = branches_to_polydata(out_systems)
    if centerlines.GetNumberOfCells() == 0:
        raise InputError("no vessels found: no centerline could be extracted from the vessel segmentation")
    progress(0.93, "naming the arteries")
    graph = VesselGraph.from_polydata(centerlines)
    naming = name_arteries(graph, frame)
    set_names(centerlines, naming.names, graph)
    rows = branch_rows(centerlines)

    progress(0.95, "writing")
    layout = RunPaths(out_dir)
    paths = {"labels": write_image(labels, layout.vessel_labels),
             "seg": write_label_seg_nrrd(labels, layout.vessels_seg, label_values=[L.ARTERIES, L.VEINS])}
    for name, surf in surfaces.items():
        paths[name] = write_mesh(surf, layout.surface(name))
    paths["centerlines"] = write_mesh(centerlines, layout.centerlines)
    paths["markups"] = write_centerlines_mrk_json(centerlines, layout.centerlines_mrk)
    paths["branches"] = write_branches_tsv(rows, layout.branches)
    volumes = system_volumes_ml(labels)
    summary = {"volumes_ml": volumes, "n_branches": len(rows), **summary_extra,
               "centerline_pieces_done": report.pieces_done, "centerline_failures": report.failures,
               "centerline_recovered": report.recovered,
               "centerline_pieces": {vt: len([c for c in graph.components() if graph.segments[c[0]].system == vt])
                                     for vt in ("artery", "vein")},
               "centerline_joins": joins,
               "anatomy": {"frame": (frame or HeadFrame()).source, "notes": naming.notes,
                           "flow_inlets": ("the named inlets " + ", ".join(sorted(naming.inlets)) if naming.inlets
                                           else "no inlet named: the flow takes the inferior terminals by size"),
                           "inlets": {k: [round(float(v), 3) for v in graph.nodes[n].position]
                                      for k, n in sorted(naming.inlets.items())},
                           "named_branches": {nm: [int(graph.segments[k].id) for k, v in enumerate(naming.names) if v == nm]
                                              for nm in sorted(set(naming.names) - {""})}}}
    paths["report"] = write_text(layout.vessels_json, json.dumps(summary, indent=2, default=str) + "\n")
    progress(1.0, f"arteries {volumes['artery']:.1f} mL, veins {volumes['vein']:.1f} mL, {len(rows)} branches")
    return {"paths": paths, "labels": labels, "centerlines": centerlines, "surfaces": surfaces,
            "rows": rows, "centerline_report": report, "summary": summary}


# ---- hex mesh and flow (owner: hex mesh and hemodynamics) ----
def run_hexmesh(centerlines, out_dir: Path, progress: Optional[Progress] = None) -> dict:
    """centerlines.vtp -> out_dir/hexmesh.vtu, hexmesh.msh, hexmesh_boundary.vtp, hex_quality.tsv.

    Structured O-grid hexahedra per segment with conformal junction blocks (BrainMeshLib.hexmesh.builder,
    default options: lumen and a wall of 10 % of the radius). hexmesh.vtu has cell data
    region (1 lumen, 2 wall); hexmesh_boundary.vtp the boundary quads with cell data boundary
    (1 inlet, 2 outlet, 3 lumen wall, 4 outer wall, 5 wall end, 6 open junction);
    hexmesh.msh (gmsh 2.2) the same as physical groups. hex_quality.tsv: scaled Jacobian and
    skew (whole mesh, lumen, wall), then segments_meshed, junctions_meshed and
    lumen_volume_ratio (lumen volume over the tube volume implied by the centerlines).
    """
    progress = progress or silent()
    out_dir = Path(out_dir)
    progress(0.0, "reading the centerlines")
    graph = VesselGraph.from_polydata(centerlines) if hasattr(centerlines, "GetLines") else read_graph(centerlines)
    result = build_hexmesh(graph, progress=progress.sub("hexmesh", 0.0, 0.8))
    if result.grid.GetNumberOfCells() == 0:
        raise InputError("hexmesh: no vessel segment could be meshed: " + "; ".join(result.notes[:3]))
    ratio = result.lumen_volume_mm3 / result.tube_volume_mm3 if result.tube_volume_mm3 > 0 else float("nan")
    extra = [
        {"mesh": "hexmesh", "measure": "segments_meshed", "min": result.segments_meshed,
         "mean": result.segments_meshed, "max": result.segments_total,
         "fraction_ok": result.segments_meshed / max(result.segments_total, 1)},
        {"mesh": "hexmesh", "measure": "junctions_meshed", "min": result.junctions_meshed,
         "mean": result.junctions_meshed, "max": result.junctions_total,
         "fraction_ok": result.junctions_meshed / max(result.junctions_total, 1)},
        {"mesh": "hexmesh", "measure": "lumen_volume_ratio", "min": ratio, "mean": ratio, "max": ratio,
         "fraction_ok": float(abs(ratio - 1) <= 0.05)},
    ]
    table = quality_table(quality_rows(result.grid, extra=extra))
    progress(0.85, "writing")
    out_dir.mkdir(parents=True, exist_ok=True)
    layout = RunPaths(out_dir)
    paths = {layout.hexmesh.name: write_mesh(result.grid, layout.hexmesh),
             layout.hexmesh_boundary.name: write_mesh(result.boundary, layout.hexmesh_boundary)}
    write_gmsh(result, layout.hexmesh_msh)
    paths[layout.hexmesh_msh.name] = layout.hexmesh_msh
    paths[layout.hex_quality.name] = write_text(layout.hex_quality, table)
    progress(1.0, f"{result.grid.GetNumberOfCells()} hexahedra, {result.segments_meshed}/{result.segments_total} "
                  f"segments, {result.junctions_meshed}/{result.junctions_total} junctions")
    return {"paths": paths, "result": result, "notes": result.notes}


def run_flow(centerlines, out_dir: Path, progress: Optional[Progress] = None) -> dict:
    """centerlines.vtp -> out_dir/flow.tsv, dye.tsv, centerlines_flow.vtp, dye.vtp.

    Poiseuille network flow with the defaults of BrainMeshLib.flow.network (717 mL/min, 72/28 split
    over the named inlets L_ICA, R_ICA, L_VA, R_VA or basilar when the centerlines carry names,
    Murray's-law terminal resistances to 0 mmHg at the outlets, veins solved separately) and a 1 s dye bolus over 10 s in 0.1 s steps
    (BrainMeshLib.flow.dye). centerlines: a path or a vtkPolyData. centerlines_flow.vtp carries
    point data Pressure_mmHg and cell data Flow_mL_min, Velocity_mm_s; dye.vtp carries one
    point array Concentration_tNNN per time step (field data TimeValues) for animation.
    Everything is computed before the first file is written.
    """
    progress = progress or silent()
    out_dir = Path(out_dir)
    progress(0.0, "reading the centerlines")
    graph = VesselGraph.from_polydata(centerlines) if hasattr(centerlines, "GetLines") else read_graph(centerlines)
    progress(0.2, f"Poiseuille flow on {len(graph.segments)} segments")
    flow = solve_flow(graph, outlet_rule="murray")
    progress(0.4, "dye transport, 10 s")
    dye = run_dye(flow)
    progress(0.7, "writing")
    layout = RunPaths(out_dir)
    texts = {layout.flow: flow_table(flow), layout.dye: dye_table(dye)}
    meshes = {layout.centerlines_flow: flow_polydata(flow), layout.dye_vtp: dye_polydata(dye)}
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for path, text in texts.items():
        paths[path.name] = write_text(path, text)
    for path, mesh in meshes.items():
        paths[path.name] = write_mesh(mesh, path)
    progress(1.0, f"inflow {flow.total_inflow_ml_min('artery'):.1f} mL/min, "
                  f"junction mass error {flow.junction_mass_error():.1e}")
    return {"paths": paths, "flow": flow, "dye": dye, "notes": flow.notes}
