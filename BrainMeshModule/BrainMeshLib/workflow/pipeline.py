"""The pipeline: reads inputs, runs the stages in order, writes every output.

The CLI and the Slicer logic both call these functions; neither re-implements them.
Each function validates all its inputs before it writes anything.
"""

from pathlib import Path
from typing import List, Optional

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.atomic import atomic_path, write_text
from BrainMeshLib.core.errors import InputError
from BrainMeshLib.core.progress import Progress, silent
from BrainMeshLib.core.run_paths import NAMES, RunPaths
from BrainMeshLib.io.freesurfer import align_freesurfer_labels, read_freesurfer_labels, with_freesurfer_brain
from BrainMeshLib.io.headgate import check_head, check_hounsfield
from BrainMeshLib.io.imageio import NIBABEL_SUFFIXES, read_image, validate_image, write_image
from BrainMeshLib.io.segio import read_seg_nrrd, write_label_seg_nrrd
from BrainMeshLib.io.tables import read_table_tsv
from BrainMeshLib.io.vtkio import read_mesh, write_mesh
from BrainMeshLib.phantom.writer import write_phantom
from BrainMeshLib.registration.rigid import CT_WINDOW_HU, register_files, register_rigid
from BrainMeshLib.segmentation.compartments import segment_compartments
from BrainMeshLib.slicer.mrml import SceneBuilder
from BrainMeshLib.slicer.scalars import FLOW_ARRAY
from BrainMeshLib.surfaces.checks import check_surfaces
from BrainMeshLib.surfaces.extraction import extract_surfaces
from BrainMeshLib.surfaces.metrics import merge_biometrics_tsv, surface_biometrics, write_surface_biometrics
from BrainMeshLib.vessels.vmtk_shim import require_vmtk
from BrainMeshLib.volume_mesh.exports import write_exports
from BrainMeshLib.volume_mesh.quality import mesh_quality, surface_quality, write_quality_tsv
from BrainMeshLib.volume_mesh.tetrahedra import mesh_notes, tetrahedralize
from BrainMeshLib.workflow.biometrics import volume_biometrics, write_biometrics_tsv
from BrainMeshLib.workflow.cache import file_digest, StageCache
from BrainMeshLib.workflow.lock import folder_lock
from BrainMeshLib.workflow.report import named_artery_rows, write_report
from BrainMeshLib.workflow.vessel_stage import run_flow, run_hexmesh, run_vessels, run_vessels_from_labels


#: the inputs registered to the T1, in the order the run registers them
REGISTERED = ("T2", "MRA", "MRV", "CT")


def run_compartments(t1, t2, out_dir: Path, progress: Optional[Progress] = None,
                     t2_transform=None, biometrics_name: str = NAMES.biometrics.name,
                     aseg=None, ribbon=None, ct=None, ct_transform=None) -> dict:
    """T1 (and T2) -> out_dir/labels.nii.gz, compartments.seg.nrrd, biometrics.tsv, quality.json.

    *t2_transform* (optional): rigid transform or .tfm path mapping T1 points to T2 points
    (``brainmesh register`` output); without it a T2 on another grid is registered here.
    *biometrics_name*: file name of the volume biometrics (``run`` keeps them apart and
    merges them with the surface biometrics into biometrics.tsv).
    *aseg* (optional): FreeSurfer aseg.mgz / aparc+aseg.mgz (and *ribbon*, ribbon.mgz) whose
    brain labels replace BrainMesh's inside the cranial cavity (:mod:`.freesurfer`); scalp,
    skull and the cavity stay BrainMesh's.
    *ct* (optional): a CT in Hounsfield units (and *ct_transform*, T1 points to CT points, a
    transform or .tfm path; without it a CT on another grid is registered here): the skull,
    the cavity's bony edge and the head's outline come from it.
    """

    progress = progress or silent()
    # every input is read and validated before anything is written
    t1_img = read_image(t1, "T1")
    t2_img = read_image(t2, "T2") if t2 is not None else None
    ct_img = read_image(ct, "CT") if ct is not None else None
    if ct_img is not None:
        check_hounsfield(ct_img, "CT")
    fs_labels = None
    if aseg is not None:
        fs_labels = read_freesurfer_labels(aseg, ribbon)
    elif ribbon is not None:
        raise InputError("--ribbon: needs --aseg (the ribbon refines an aseg's cortex)")
    import SimpleITK as sitk
    if isinstance(t2_transform, (str, Path)):
        t2_transform = sitk.ReadTransform(str(t2_transform))
    if isinstance(ct_transform, (str, Path)):
        ct_transform = sitk.ReadTransform(str(ct_transform))
    if ct_img is not None and ct_transform is None:
        ct_transform = register_rigid(t1_img, sitk.Clamp(ct_img, sitk.sitkFloat32, *CT_WINDOW_HU),
                                      progress=progress.sub("CT registration", 0.0, 0.1)).transform
    result = segment_compartments(t1_img, t2_img, t2_to_t1=t2_transform, ct=ct_img, ct_to_t1=ct_transform,
                                  progress=progress.sub("compartments", 0.1 if ct_img is not None else 0.0, 0.9))
    labels, quality = result.labels, dict(result.quality)
    if fs_labels is not None:
        progress(0.9, "FreeSurfer labels onto the T1")
        fs_on_t1, fs_quality = align_freesurfer_labels(fs_labels, labels)
        labels = with_freesurfer_brain(labels, fs_on_t1)
        quality["brain_labels"] = dict(fs_quality, source="FreeSurfer", aseg=str(aseg),
                                       ribbon=str(ribbon) if ribbon else None)
    out = Path(out_dir)
    layout = RunPaths(out)
    rows = volume_biometrics(labels)
    quality["flags"] = [f"{r['structure']} {r['quantity']} {r['value']} {r['unit']} outside "
                        f"{r['reference_low']}-{r['reference_high']}" for r in rows if r["status"] == "out-of-range"]
    paths = {
        "labels": write_image(labels, layout.labels),
        "segmentation": write_label_seg_nrrd(labels, layout.compartments_seg),
        "biometrics": write_biometrics_tsv(rows, out / biometrics_name),
        "quality": write_quality(quality, layout.quality),
    }
    progress(1.0, f"compartments written to {out}")
    return paths


def write_quality(quality: dict, path: Path) -> Path:
    """The run's quality record (head gate, brain extraction, atlas, flags) as JSON, atomically."""
    import json
    return write_text(Path(path), json.dumps(quality, indent=2, sort_keys=True, default=str) + "\n")


def run_surfaces(labels, out_dir: Path, progress: Optional[Progress] = None) -> dict:
    """labels -> out_dir/surfaces/<name>.vtp (+ .stl), head_mesh.vtu (+ .msh), mesh_quality.tsv,
    surface_biometrics.tsv (rows also merged into biometrics.tsv when present), head.obj/.mtl,
    head.gltf.

    Returns dict with "surfaces" (name -> vtkPolyData), "grid", "checks", "quality_rows",
    "biometrics_rows" and "files" (name -> Path).
    """
    import numpy as np
    import SimpleITK as sitk

    progress = progress or silent()
    out_dir = Path(out_dir)
    layout = RunPaths(out_dir)
    if isinstance(labels, sitk.Image):
        image = validate_image(labels, "--labels", pixel_type=sitk.sitkUInt8, allow_constant=False)
    else:
        image = read_image(labels, "--labels", pixel_type=sitk.sitkUInt8, allow_constant=False)
    values = set(int(v) for v in np.unique(sitk.GetArrayViewFromImage(image)))
    unknown = sorted(values - set(L.BY_VALUE) - {0})
    if unknown:
        raise InputError(f"--labels: values {unknown} are not BrainMesh labels (0-10, docs/DESIGN.md)")
    if L.SCALP not in values and not (values & set(L.INTRACRANIAL)):
        raise InputError("--labels: no compartment label (1-8) to build surfaces from")
    surfaces = extract_surfaces(image, progress=progress.sub("surfaces", 0.0, 0.45))
    progress(0.45, "checking surfaces")
    checks = check_surfaces(surfaces)
    notes = []
    try:
        grid = tetrahedralize(surfaces, image, progress=progress.sub("tetrahedra", 0.5, 0.85))
        notes.extend(mesh_notes(grid))  # what the mesher had to do: fallbacks
    except (RuntimeError, ValueError) as exc:  # mesher refused the surfaces: keep them, say so, no tet mesh
        grid = None
        notes.append(f"tetrahedral mesh not built: {str(exc).strip().splitlines()[0]}")
        progress(0.85, f"warning: {notes[-1]}")
    quality = (mesh_quality(grid, image) if grid is not None else []) + surface_quality(checks)
    biometrics = surface_biometrics(surfaces)
    progress(0.9, "writing files")
    files = {}
    for name, poly in surfaces.items():
        files[str(NAMES.surface(name))] = write_mesh(poly, layout.surface(name))
    if grid is not None:
        files[str(NAMES.head_mesh)] = write_mesh(grid, layout.head_mesh)
    else:
        layout.head_mesh.unlink(missing_ok=True)  # never leave a stale mesh beside new surfaces
        layout.head_mesh_msh.unlink(missing_ok=True)
    files[str(NAMES.mesh_quality)] = write_quality_tsv(quality, layout.mesh_quality)
    files[str(NAMES.surface_biometrics)] = write_surface_biometrics(biometrics, layout.surface_biometrics)
    if layout.biometrics.is_file():
        files[str(NAMES.biometrics)] = merge_biometrics_tsv(biometrics, layout.biometrics)
    files.update(write_exports(surfaces, grid, out_dir))
    for problem in checks["problems"]:
        progress(0.99, f"warning: {problem}")
    for note in notes:
        progress(0.99, f"note: {note}")
    progress(1.0, f"{len(surfaces)} surfaces, "
             + (f"{grid.GetNumberOfCells()} tetrahedra" if grid is not None else "no tetrahedral mesh"))
    return {"surfaces": surfaces, "grid": grid, "checks": checks, "quality_rows": quality,
            "biometrics_rows": biometrics, "files": files, "notes": notes}


def _register_modality(t1_path: Path, moving_path: Path, name: str, out_dir: Path,
                       progress: Progress) -> List[Path]:
    """registration/<name>.tfm (+ .json quality record) and <name>_on_T1.nii.gz."""
    layout = RunPaths(out_dir)
    written = register_files(t1_path, moving_path, layout.transform(name),
                             out_volume=layout.on_t1(name), progress=progress)
    return [written["transform"], written["quality"], written["volume"]]


def _written(result) -> List[Path]:
    """The files a stage function returned ({"paths": ...}, {"files": ...} or name -> path)."""
    if isinstance(result, dict):
        for key in ("paths", "files"):
            if key in result and isinstance(result[key], dict):
                return [Path(p) for p in result[key].values()]
        return [Path(p) for p in result.values() if isinstance(p, (str, Path))]
    return [Path(p) for p in result]


def run_all(out_dir: Path, t1, t2=None, mra=None, mrv=None, progress: Optional[Progress] = None,
            aseg=None, ribbon=None, ct=None) -> dict:
    """Every stage on one subject, into *out_dir*; stages whose inputs did not change are reused.

    Stages (each keyed by the content of its inputs, see :mod:`.cache`): registration of
    T2/MRA/MRV to the T1 (registration/), compartments (labels.nii.gz, compartments.seg.nrrd),
    vessels (vessel_labels.nii.gz, vessels.seg.nrrd, surfaces/arteries.vtp, veins.vtp,
    centerlines.vtp/.mrk.json, branches.tsv), surfaces and tetrahedral mesh (surfaces/,
    head_mesh.vtu, mesh_quality.tsv, exports), hex mesh, flow and dye, biometrics.tsv (volume,
    surface and vessel rows), report.html and scene.mrml / scene.mrb.

    Parameters
    ----------
    out_dir : output folder (created); an existing BrainMesh folder is updated in place:
        only stages whose input files or options changed run again.
    t1 : path of the T1 (the reference grid and physical frame of every output);
    t2, mra, mrv : optional paths (any grid; registered to the T1).
    ct : optional CT path (Hounsfield units, any grid; registered to the T1): the skull and
        the head's outline from it (see :func:`run_compartments`).
    aseg, ribbon : optional FreeSurfer aseg.mgz (and ribbon.mgz): the brain labels inside the
        cranial cavity (see :func:`run_compartments`).

    Returns
    -------
    dict: "log" (list of (stage, "ran" | "reused")).
    """

    progress = progress or silent()
    out_dir = Path(out_dir)
    given = {k: Path(v) for k, v in {"T1": t1, "T2": t2, "MRA": mra, "MRV": mrv, "CT": ct}.items() if v is not None}
    for name, path in given.items():  # every input validated before anything is written
        image = read_image(path, name)
        if name == "T1":
            check_head(image, name)
        elif name == "CT":
            check_hounsfield(image, name)
    if aseg is not None:
        read_freesurfer_labels(aseg, ribbon)
    elif ribbon is not None:
        raise InputError("--ribbon: needs --aseg (the ribbon refines an aseg's cortex)")
    if "MRA" in given:   # the vessel stage's VMTK, before hours of the other stages
        require_vmtk()
    out_dir.mkdir(parents=True, exist_ok=True)
    with folder_lock(out_dir, what="brainmesh run"):   # one writer per folder
        return _run_all_stages(out_dir, given, progress, aseg, ribbon)


def _run_all_stages(out_dir: Path, given: dict, progress: Progress, aseg, ribbon) -> dict:
    """:func:`run_all` once its inputs are validated and the folder is locked."""
    given = _readable_copies(given, out_dir)
    cache = StageCache(out_dir)
    t1_path = given["T1"]
    layout = RunPaths(out_dir)
    weights = {"register": 1.0, "compartments": 3.0, "vessels": 4.0, "surfaces": 3.0,
               "hexmesh": 1.5, "flow": 0.3, "biometrics": 0.1, "report": 0.5, "scene": 0.5}
    plan = [f"register {m}" for m in REGISTERED if m in given] + ["compartments"]
    if "MRA" in given:
        plan += ["vessels"]
    plan += _downstream_plan("MRA" in given, True)
    total = sum(weights[p.split()[0]] for p in plan)
    marks, acc = {}, 0.0
    for p in plan:
        marks[p] = (acc / total, (acc + weights[p.split()[0]]) / total)
        acc += weights[p.split()[0]]

    def sub(stage):
        return progress.sub(stage, *marks[stage])

    for name in REGISTERED:
        if name in given:
            p = sub(f"register {name}")
            cache.run(f"register_{name}", [t1_path, given[name]], {},
                      lambda name=name, p=p: _register_modality(t1_path, given[name], name, out_dir, p))

    p = sub("compartments")
    t2_tfm = layout.transform("T2") if "T2" in given else None
    ct_tfm = layout.transform("CT") if "CT" in given else None
    fs_inputs = [Path(x) for x in (aseg, ribbon) if x is not None]
    # (a run without a CT keeps the key it had before CT input existed: its cache stays valid)
    ct_inputs = [given["CT"], ct_tfm] if "CT" in given else []
    cache.run("compartments", [t1_path, given.get("T2"), t2_tfm] + fs_inputs + ct_inputs, {},
              lambda: _written(run_compartments(t1_path, given.get("T2"), out_dir, progress=p,
                                                t2_transform=t2_tfm, biometrics_name=NAMES.volume_biometrics.name,
                                                aseg=aseg, ribbon=ribbon, ct=given.get("CT"), ct_transform=ct_tfm)))

    if "MRA" in given:
        p = sub("vessels")
        mrv_tfm = layout.transform("MRV") if "MRV" in given else None
        cache.run("vessels", [given["MRA"], given.get("MRV"), t1_path, layout.transform("MRA"), mrv_tfm], {},
                  lambda: _written(run_vessels(given["MRA"], given.get("MRV"), out_dir, reference=t1_path,
                                               mra_transform=layout.transform("MRA"), mrv_transform=mrv_tfm,
                                               progress=p)))

    _write_run_inputs(out_dir, given)
    _run_downstream(cache, out_dir, given, sub, vessels="MRA" in given)
    ran = [s for s, what in cache.log if what == "ran"]
    reused = [s for s, what in cache.log if what == "reused"]
    progress(1.0, f"done in {out_dir}: ran {', '.join(ran) or 'nothing'}"
             + (f"; reused {', '.join(reused)}" if reused else ""))
    return {"log": cache.log}


def _readable_copies(given: dict, out_dir: Path) -> dict:
    """Inputs only nibabel reads (FreeSurfer .mgz) as NIfTI copies in out_dir/inputs/, so that
    every stage, the report and Slicer's storage nodes read them as they read any volume."""
    out = dict(given)
    for name, path in given.items():
        if path.name.lower().endswith(NIBABEL_SUFFIXES):
            out[name] = write_image(read_image(path, name, pixel_type=None), RunPaths(out_dir).input_copy(name))
    return out


def _downstream_plan(vessels: bool, scene: bool, compartments: bool = True) -> List[str]:
    """The stages after compartments and vessels, in order."""
    plan = (["surfaces"] if compartments else []) + (["hexmesh", "flow"] if vessels else [])
    return plan + (["biometrics"] + (["report", "scene"] if scene else []) if compartments else [])


def _run_downstream(cache, out_dir: Path, given: dict, sub, vessels: bool, compartments: bool = True,
                    skip=()) -> dict:
    """Surfaces and tetrahedra, hex mesh and flow, biometrics, report and scene (each cached).

    *given*: the run's input paths by modality (report and scene need the T1; without it they
    are left out); *sub(stage)*: the progress of one stage; *vessels*: hex mesh and flow too;
    *compartments*: surfaces, biometrics, report and scene (the folder has labels.nii.gz);
    *skip*: stages to leave out. Returns stage -> seconds of the stages that ran.
    """
    import time

    plan = [s for s in _downstream_plan(vessels, "T1" in given, compartments) if s not in skip]
    seconds = {}
    layout = RunPaths(out_dir)

    def run(stage, inputs, compute):
        started = time.perf_counter()
        if cache.run(stage, inputs, {}, compute):
            seconds[stage] = time.perf_counter() - started

    if "surfaces" in plan:
        p = sub("surfaces")
        # biometrics.tsv, which run_surfaces also updates, is the biometrics stage's output, not this one's
        run("surfaces", [layout.labels],
            lambda: [f for f in _written(run_surfaces(layout.labels, out_dir, progress=p))
                     if f.name != layout.biometrics.name])
    centerlines = layout.centerlines
    if "hexmesh" in plan:
        p = sub("hexmesh")
        run("hexmesh", [centerlines], lambda: _written(run_hexmesh(centerlines, out_dir, progress=p)))
    if "flow" in plan:
        p = sub("flow")
        run("flow", [centerlines], lambda: _written(run_flow(centerlines, out_dir, progress=p)))
    if "biometrics" in plan:
        p = sub("biometrics")
        bio_inputs = [layout.volume_biometrics, layout.surface_biometrics]
        if layout.vessel_labels.is_file():
            bio_inputs.append(layout.vessel_labels)
        run("biometrics", bio_inputs, lambda: [_merge_biometrics(out_dir, p)])
    if "report" in plan:
        t1_path = given["T1"]
        p = sub("report")
        run("report", [t1_path] + _report_inputs(out_dir), lambda: _write_run_report(out_dir, t1_path, p))
    if "scene" in plan:
        p = sub("scene")
        run("scene", _scene_inputs(out_dir, given), lambda: write_run_scene(out_dir, given, p))
    return seconds



#: the single stages whose results the review loop may reuse, and their cache inputs in a results folder
RECORDED_STAGES = {"surfaces": NAMES.labels.name, "hexmesh": NAMES.centerlines.name, "flow": NAMES.centerlines.name}


def record_stage(out_dir: Path, stage: str, input_path: Path, result) -> None:
    """Record a stage run on its own (``brainmesh surfaces``, the Slicer module's stage buttons)
    in the folder's stage cache, under the key ``run`` and ``update`` give it, so that a later
    review reuses it instead of recomputing it. Stages other than RECORDED_STAGES are ignored.
    """
    if stage not in RECORDED_STAGES:
        return
    cache = StageCache(out_dir)
    outputs = [f for f in _written(result) if f.name != NAMES.biometrics.name and Path(f).is_file()]
    cache.record(stage, cache.key(stage, [Path(input_path)], {}), outputs)

#: the run's input paths, kept so that the review loop can rebuild report and scene
RUN_INPUTS = Path(NAMES.run_inputs)


def _write_run_inputs(out_dir: Path, given: dict) -> None:
    import json

    write_text(out_dir / RUN_INPUTS,
               json.dumps({k: str(Path(v).resolve()) for k, v in given.items()}, indent=1, sort_keys=True) + "\n")


def _read_run_inputs(out_dir: Path) -> dict:
    import json
    try:
        given = json.loads((out_dir / RUN_INPUTS).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    order = ["T1"] + list(REGISTERED)   # run_all's order: the scene lists volumes (and its key hashes them) in it
    return {k: Path(given[k]) for k in sorted(given, key=lambda k: (order.index(k) if k in order else 9, k))
            if Path(given[k]).is_file()}


def _edited_labels(edited, reference, what: str, allowed) -> "object":
    """An edited label map (image, NIfTI/NRRD path or a Slicer .seg.nrrd) on *reference*'s grid."""
    import numpy as np
    import SimpleITK as sitk


    if isinstance(edited, sitk.Image):
        image = validate_image(edited, what, pixel_type=sitk.sitkUInt8, allow_constant=True)
    elif str(edited).endswith(".seg.nrrd"):
        image, _segments = read_seg_nrrd(edited, reference=reference, what=what)
    else:
        image = read_image(edited, what, pixel_type=sitk.sitkUInt8, allow_constant=True)
    if (image.GetSize() != reference.GetSize()
            or not np.allclose(image.GetSpacing(), reference.GetSpacing(), atol=1e-4)
            or not np.allclose(image.GetOrigin(), reference.GetOrigin(), atol=1e-3)
            or not np.allclose(image.GetDirection(), reference.GetDirection(), atol=1e-5)):
        image = sitk.Resample(image, reference, sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    values = set(int(v) for v in np.unique(sitk.GetArrayViewFromImage(image))) - {0}
    unknown = sorted(values - set(allowed))
    if unknown:
        raise InputError(f"{what}: label values {unknown} do not belong here (allowed: {sorted(allowed)})")
    return image


def run_update(out_dir: Path, labels=None, vessel_labels=None, progress: Optional[Progress] = None,
               skip=()) -> dict:
    """The review loop: an edited segmentation replaces its stage's result, and only the stages
    that depend on it run again.

    A reviewer corrects a segment (in Slicer's Segment Editor, or any label editor) and
    passes the edited label map here. Its compartments (or vessels) become the folder's
    labels.nii.gz (vessel_labels.nii.gz) and the stage record is moved to them, so a later
    ``brainmesh run`` with the same inputs keeps the edit; then surfaces and tetrahedra (for
    compartments) or vessel surfaces, centerlines and graph (for vessels), hex mesh, flow,
    biometrics, report and scene run through the stage cache: a stage whose inputs are
    byte-identical to the last run is reused.

    Parameters
    ----------
    out_dir : a results folder of ``brainmesh run`` / ``compartments`` / ``vessels`` (or of
        the Slicer modules).
    labels : edited compartments: label image or path (NIfTI/NRRD on the T1 grid, or a
        .seg.nrrd as Slicer saves it; resampled onto the T1 grid by nearest neighbour).
    vessel_labels : edited vessels (labels 9 and 10), same forms; put on the grid of the
        folder's labels.nii.gz (else of its vessel_labels.nii.gz).
    skip : downstream stages to leave out (e.g. ("hexmesh", "flow") when switched off).

    Returns
    -------
    dict: "log" (list of (stage, "edited" | "unchanged" | "ran" | "reused")), "seconds"
    (stage -> wall time of the stages that ran), "paths" (the files those stages wrote).
    """
    import time

    import SimpleITK as sitk
    import numpy as np


    progress = progress or silent()
    out_dir = Path(out_dir)
    layout = RunPaths(out_dir)
    current_path, current_vessels = layout.labels, layout.vessel_labels
    if labels is None and vessel_labels is None:
        raise InputError("nothing to update: give the edited --labels or --vessel-labels")
    if labels is not None and not current_path.is_file():
        raise InputError(f"--out: {out_dir} holds no compartments (labels.nii.gz) to update: run brainmesh first")
    if vessel_labels is not None and not current_vessels.is_file():
        raise InputError(f"--out: {out_dir} holds no vessels (vessel_labels.nii.gz) to update: run brainmesh first")
    with folder_lock(out_dir, what="brainmesh update"):   # one writer per folder
        grid_path = current_path if current_path.is_file() else current_vessels
        grid = sitk.ReadImage(str(grid_path), sitk.sitkUInt8)
        # every edited input is read and checked before anything is written
        compartments = (_edited_labels(labels, grid, "--labels", [v for v in L.BY_VALUE if 0 < v < L.ARTERIES])
                        if labels is not None else None)
        vessels = (_edited_labels(vessel_labels, grid, "--vessel-labels", [L.ARTERIES, L.VEINS])
                   if vessel_labels is not None else None)
        cache = StageCache(out_dir)
        given = _read_run_inputs(out_dir)
        has_compartments, has_vessels = current_path.is_file(), layout.centerlines.is_file() or vessels is not None
        plan = (["compartments"] if compartments is not None else []) + (["vessels"] if vessels is not None else [])
        plan += [s for s in _downstream_plan(has_vessels, "T1" in given, has_compartments) if s not in skip]
        step = {stage: (i / len(plan), (i + 1) / len(plan)) for i, stage in enumerate(plan)}
        seconds = {}

        def sub(stage):
            return progress.sub(stage, *step[stage])

        def unchanged(stage, image, path):
            """The edit equals the reviewer's last edit of this stage, or the file when that is the
            stage's recorded result."""
            edit = sitk.GetArrayFromImage(image)   # copies: a view of a temporary image would dangle
            last = layout.edited(path.name)
            if last.is_file() and np.array_equal(edit, sitk.GetArrayFromImage(sitk.ReadImage(str(last), sitk.sitkUInt8))):
                return True
            recorded = cache.records.get(stage, {}).get("outputs", {}).get(path.name)
            return (np.array_equal(edit, sitk.GetArrayFromImage(sitk.ReadImage(str(path), sitk.sitkUInt8)))
                    and recorded in (None, file_digest(path)))

        if compartments is not None:
            started = time.perf_counter()
            sub("compartments")(0.0, "taking the edited compartments")
            if unchanged("compartments", compartments, current_path):
                cache.log.append(("compartments", "unchanged"))
            else:  # also a labels.nii.gz edited in place: its stage record follows the edit
                outputs = [write_image(compartments, current_path),
                           write_label_seg_nrrd(compartments, layout.compartments_seg)]
                rows = volume_biometrics(compartments)
                outputs.append(write_biometrics_tsv(rows, layout.volume_biometrics))
                if not layout.surface_biometrics.is_file():  # a folder of `brainmesh compartments`
                    outputs.append(write_biometrics_tsv(rows, layout.biometrics))
                cache.adopt("compartments", outputs)
                write_image(compartments, layout.edited(layout.labels.name))
                cache.log.append(("compartments", "edited"))
                seconds["compartments"] = time.perf_counter() - started
        if has_compartments and not layout.volume_biometrics.is_file():  # folders written stage by stage
            write_biometrics_tsv(volume_biometrics(sitk.ReadImage(str(current_path), sitk.sitkUInt8)),
                                 layout.volume_biometrics)
        if vessels is not None:
            started = time.perf_counter()
            p = sub("vessels")
            if unchanged("vessels", vessels, current_vessels):
                cache.log.append(("vessels", "unchanged"))
                p(1.0, "the vessels are as they were")
            else:
                edited = write_image(vessels, layout.edited(layout.vessel_labels.name))
                cache.adopt("vessels", _written(run_vessels_from_labels(edited, out_dir, reference=grid_path,
                                                                        progress=p)))
                cache.log.append(("vessels", "edited"))
                seconds["vessels"] = time.perf_counter() - started
        seconds.update(_run_downstream(cache, out_dir, given, sub, vessels=has_vessels,
                                       compartments=has_compartments, skip=skip))
        ran = [s for s, what in cache.log if what in ("ran", "edited")]
        paths = {rel: out_dir / rel for s in ran for rel in cache.records.get(s, {}).get("outputs", {})}
        progress(1.0, f"updated {out_dir}: {', '.join(ran) or 'nothing changed'}")
        return {"log": cache.log, "seconds": seconds, "paths": paths}

def _merge_biometrics(out_dir: Path, progress: Progress) -> Path:
    """biometrics.tsv = volume rows (compartments and, when present, vessels) + surface rows."""
    import shutil

    import SimpleITK as sitk


    progress(0.0, "biometrics")
    layout = RunPaths(out_dir)
    target = layout.biometrics
    volume = layout.volume_biometrics
    vessels = layout.vessel_labels
    if vessels.is_file():
        rows = [r for r in volume_biometrics(sitk.ReadImage(str(vessels), sitk.sitkUInt8))
                if r["structure"] in ("arteries", "veins")]
        tmp = layout.biometrics_merge
        shutil.copyfile(volume, tmp)
        merge_biometrics_tsv(rows, tmp)
    else:
        tmp = volume
    with atomic_path(target) as t:
        shutil.copyfile(tmp, t)
    surface = layout.surface_biometrics
    if surface.is_file():
        merge_biometrics_tsv(read_table_tsv(surface).rows(), target)
    progress(1.0, f"{target.name} written")
    return target


def _report_inputs(out_dir: Path) -> List[Path]:
    layout = RunPaths(out_dir)
    files = [p for p in (layout.labels, layout.biometrics, layout.mesh_quality, layout.quality,
                         layout.branches, layout.flow, layout.centerlines_flow, layout.on_t1("T2"))
             if p.is_file()]
    return files + sorted(layout.surfaces_dir.glob("*.vtp"))


def _write_run_report(out_dir: Path, t1_path: Path, progress: Progress) -> List[Path]:
    import json

    import SimpleITK as sitk


    progress(0.0, "report")
    layout = RunPaths(out_dir)
    labels = sitk.ReadImage(str(layout.labels), sitk.sitkUInt8)
    vessel_labels = layout.vessel_labels
    if vessel_labels.is_file():  # vessels drawn over the compartments in the overlays
        v = sitk.ReadImage(str(vessel_labels), sitk.sitkUInt8)
        labels = sitk.Mask(labels, sitk.Equal(v, 0)) + v
    surfaces = {p.stem: read_mesh(p) for p in sorted(layout.surfaces_dir.glob("*.vtp"))}
    rows = lambda path: read_table_tsv(path).rows() if path.is_file() else []  # noqa: E731
    quality = layout.quality
    flow = read_mesh(layout.centerlines_flow) if layout.centerlines_flow.is_file() else None
    t2 = sitk.ReadImage(str(layout.on_t1("T2")), sitk.sitkFloat32) if layout.on_t1("T2").is_file() else None
    html = write_report(out_dir, sitk.ReadImage(str(t1_path), sitk.sitkFloat32), labels, surfaces,
                        rows(layout.biometrics), rows(layout.mesh_quality),
                        run_quality=json.loads(quality.read_text(encoding="utf-8")) if quality.is_file() else None,
                        vessel_rows=named_artery_rows(rows(layout.branches), rows(layout.flow)),
                        centerlines_flow=flow, t2=t2)
    progress(1.0, f"wrote {html}")
    return [html] + sorted(layout.report_files.glob("*"))


def _scene_inputs(out_dir: Path, given: dict) -> List[Path]:
    """Every file the scene references (its key changes when any of them does)."""
    files = list(given.values())
    left_out = tuple(d.name for d in (NAMES.cache_dir, NAMES.report_files, NAMES.curves_dir))
    for p in sorted(out_dir.rglob("*")):
        rel = p.relative_to(out_dir).parts
        if (p.is_file() and not p.name.startswith(".") and rel[0] not in left_out
                and not p.name.startswith(NAMES.scene_mrml.stem)
                and p.suffix in (".gz", ".nrrd", ".vtp", ".vtu", ".tsv", ".tfm", ".json")):
            files.append(p)
    return files


def write_run_scene(out_dir: Path, given: dict, progress: Progress) -> List[Path]:
    """scene.mrml + scene.mrb of everything the run wrote, under one subject-hierarchy folder.

    Volumes sit under their registration transforms (so they show aligned with the T1);
    compartments and vessels are segmentations referenced to the T1; surfaces, vessel
    surfaces, the tetrahedral and hexahedral meshes and the flow-coloured centerlines are
    models; centerlines are curves with a Radius measurement; tables carry units.
    """
    progress(0.0, "building the scene")
    layout = RunPaths(out_dir)
    builder = SceneBuilder("BrainMesh")
    for name, path in given.items():
        builder.add_volume(name, path)
    for name in REGISTERED:
        tfm = layout.transform(name)
        if name in given and tfm.is_file():
            builder.add_transform(f"{name} to T1", tfm, applies_to=[name])
    for seg, title in ((layout.compartments_seg, "compartments"), (layout.vessels_seg, "vessels")):
        if seg.is_file():
            builder.add_segmentation(title, seg, reference_volume="T1")
    for vtp in sorted(layout.surfaces_dir.glob("*.vtp")):
        builder.add_model(vtp.stem, vtp, folder="surfaces")
    for mesh, title, color in ((layout.head_mesh, "head tetrahedral mesh", (200, 180, 160)),
                               (layout.hexmesh, "vessel hexahedral mesh", (230, 80, 80))):
        if mesh.is_file():
            builder.add_model(title, mesh, color=color, folder="meshes")
    if layout.centerlines_flow.is_file():   # coloured by flow (mL/min)
        builder.add_model("centerlines with flow", layout.centerlines_flow, color=(255, 255, 0),
                          folder="flow", scalars=FLOW_ARRAY)
    if layout.dye.is_file() and layout.dye_vtp.is_file():   # the artificial angiogram
        builder.add_dye_sequence("dye", layout.dye, layout.dye_vtp, folder="flow")
    for table in (layout.biometrics, layout.mesh_quality, layout.branches, layout.flow, layout.dye, layout.hex_quality):
        if table.is_file():
            builder.add_table(table.stem, table)
    if layout.centerlines_mrk.is_file():
        builder.add_curves("centerlines", layout.centerlines_mrk)
    builder.write(layout.scene_mrml, layout.scene_mrb)  # curves go to centerlines/<curve>.mrk.json
    progress(1.0, "scene written")
    extra = [f for f in (layout.dye_sequence, layout.dye_frame, layout.color_table) if f.is_file()]
    return ([layout.scene_mrml, layout.scene_mrb] + extra
            + sorted(layout.curves_dir.glob("*.mrk.json")))


#: T1 voxel size of the demo phantom (mm): the whole demo in a few minutes on 2 cores
DEMO_SPACING_MM = 1.5


def run_demo(out_dir: Path, seed: int = 0, spacing_mm: Optional[float] = DEMO_SPACING_MM,
             progress: Optional[Progress] = None) -> dict:
    """The README's first command: the digital head phantom, then every stage on it.

    Writes *out_dir*/phantom/ (the phantom and its truth, see ``brainmesh phantom``) and
    the run's outputs in *out_dir* itself.
    """

    progress = progress or silent()
    out_dir = Path(out_dir)
    phantom_dir = RunPaths(out_dir).phantom_dir
    p = progress.sub("phantom", 0.0, 0.2)
    StageCache(out_dir).run("phantom", [], {"seed": seed, "spacing_mm": spacing_mm},
                            lambda: list(write_phantom(phantom_dir, seed=seed, spacing_mm=spacing_mm,
                                                       progress=p).values()))
    return run_all(out_dir, t1=phantom_dir / "T1.nii.gz", t2=phantom_dir / "T2.nii.gz",
                   mra=phantom_dir / "MRA.nii.gz", mrv=phantom_dir / "MRV.nii.gz",
                   progress=progress.sub("run", 0.2, 1.0))
