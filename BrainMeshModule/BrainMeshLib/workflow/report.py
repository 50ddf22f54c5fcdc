"""The QC report: one HTML page a person reads to judge a run before using its meshes.

Slice overlays (axial, coronal, sagittal through the centre of the head) of the label map on
the T1, drawn in radiological orientation from the LPS-resampled volumes; off-screen VTK
renderings of the surfaces (the head, the brain, and a cut-away showing the nested
compartments); the biometrics table with in/out-of-range marks and the mesh-quality table.
Pictures are PNG files next to the page; the page loads nothing from the network.
"""

import html
import os
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np
import SimpleITK as sitk
import vtk

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.atomic import atomic_path, write_text
from BrainMeshLib.core.run_paths import RunPaths
from BrainMeshLib.workflow.viewer import write_viewer

PathLike = Union[str, os.PathLike]


def _lps_isotropic(image: sitk.Image, spacing_mm: float, interpolator, reference=None) -> sitk.Image:
    """*image* resampled onto an axis-aligned LPS grid of isotropic spacing (or *reference*)."""
    if reference is None:
        size = np.asarray(image.GetSize())
        corners = np.array([image.TransformIndexToPhysicalPoint([int(i * (s - 1)) for i, s in zip(c, size)])
                            for c in np.ndindex(2, 2, 2)])
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        n = [int(np.ceil((h - l) / spacing_mm)) + 1 for l, h in zip(lo, hi)]
        reference = sitk.Image(n, sitk.sitkUInt8)
        reference.SetOrigin(tuple(lo))
        reference.SetSpacing((spacing_mm,) * 3)
    return sitk.Resample(image, reference, sitk.Transform(), interpolator, 0.0, image.GetPixelID())


def _png(rgb: np.ndarray, path: Path) -> Path:
    img = sitk.GetImageFromArray(np.ascontiguousarray(rgb, dtype=np.uint8), isVector=True)
    with atomic_path(path) as tmp:
        sitk.WriteImage(img, str(tmp))
    return path


def slice_overlays(t1: sitk.Image, labels: sitk.Image, out_dir: PathLike,
                   alpha: float = 0.45) -> Dict[str, Path]:
    """Axial, coronal and sagittal overlays of the label map on the T1 (PNG files).

    Radiological orientation: the patient's right on the image's left; superior up in the
    coronal and sagittal views, anterior up in the axial view.
    """
    out_dir = Path(out_dir)
    spacing = float(min(min(t1.GetSpacing()), 1.0))
    t1_iso = _lps_isotropic(sitk.Cast(t1, sitk.sitkFloat32), spacing, sitk.sitkLinear)
    lab_iso = _lps_isotropic(sitk.Cast(labels, sitk.sitkUInt8), spacing, sitk.sitkNearestNeighbor, t1_iso)
    t = sitk.GetArrayFromImage(t1_iso)      # (z=S, y=P, x=L)
    lab = sitk.GetArrayFromImage(lab_iso)
    lo, hi = np.percentile(t[t > 0], [1, 99.5]) if (t > 0).any() else (0.0, 1.0)
    grey = np.clip((t - lo) / max(hi - lo, 1e-6), 0, 1) * 255
    lut = np.zeros((256, 3))
    for lbl in L.LABELS:
        lut[lbl.value] = lbl.color
    where = np.argwhere(lab > 0)
    cz, cy, cx = (where.mean(axis=0).astype(int) if len(where) else np.array(t.shape) // 2)
    views = {
        "axial": (grey[cz], lab[cz]),                       # rows P (anterior up), cols L
        "coronal": (grey[::-1, cy, :], lab[::-1, cy, :]),   # rows S up, cols L
        "sagittal": (grey[::-1, :, cx], lab[::-1, :, cx]),  # rows S up, cols P (anterior left)
    }
    paths = {}
    for name, (g, l) in views.items():
        rgb = np.repeat(g[..., None], 3, axis=2)
        m = l > 0
        rgb[m] = (1 - alpha) * rgb[m] + alpha * lut[l[m]]
        paths[name] = _png(rgb, out_dir / f"slices_{name}.png")
    return paths


def _render(surfaces: Dict[str, vtk.vtkPolyData], path: Path, view: str, size=(640, 520),
            clip: bool = False) -> Path:
    renderer = vtk.vtkRenderer()
    renderer.SetBackground(1, 1, 1)
    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetSize(*size)
    window.AddRenderer(renderer)
    for name, poly in surfaces.items():
        data = poly
        if clip:
            plane = vtk.vtkPlane()
            center = next(iter(surfaces.values())).GetCenter()
            plane.SetOrigin(center)
            plane.SetNormal(-1, 0, 0)       # keep the patient's right half (x < centre in LPS)
            f = vtk.vtkClipPolyData()
            f.SetClipFunction(plane)
            f.SetInputData(poly)
            f.Update()
            data = f.GetOutput()
        mapper = vtk.vtkPolyDataMapper()
        mapper.SetInputData(data)
        mapper.ScalarVisibilityOff()
        actor = vtk.vtkActor()
        actor.SetMapper(mapper)
        label = L.BY_NAME.get(name)
        actor.GetProperty().SetColor(*(label.color_float if label else (0.8, 0.8, 0.8)))
        if clip:
            actor.GetProperty().BackfaceCullingOff()
        renderer.AddActor(actor)
    cam = renderer.GetActiveCamera()
    # LPS: +x left, +y posterior, +z superior
    positions = {"left": ((1, 0, 0), (0, 0, 1)), "right": ((-1, 0, 0), (0, 0, 1)),
                 "top": ((0, 0, 1), (0, -1, 0)), "front": ((0, -1, 0), (0, 0, 1))}
    direction, up = positions[view]
    cam.SetFocalPoint(0, 0, 0)
    cam.SetPosition(*direction)
    cam.SetViewUp(*up)
    renderer.ResetCamera()
    cam.Zoom(1.3)
    window.Render()
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(window)
    grab.ReadFrontBufferOff()
    grab.Update()
    writer = vtk.vtkPNGWriter()
    writer.SetInputConnection(grab.GetOutputPort())
    with atomic_path(path) as tmp:
        writer.SetFileName(str(tmp))
        writer.Write()
    window.Finalize()
    return path


def surface_renderings(surfaces: Dict[str, vtk.vtkPolyData], out_dir: PathLike) -> Dict[str, Path]:
    """Off-screen renderings (PNG): the head from the left, the pial surface from the top,
    and every compartment cut along the mid-sagittal plane, seen from the left."""
    out_dir = Path(out_dir)
    paths = {}
    if "scalp" in surfaces:
        paths["head"] = _render({"scalp": surfaces["scalp"]}, out_dir / "render_head.png", "left")
    brain = {k: surfaces[k] for k in ("grey_matter",) if k in surfaces}
    if brain:
        paths["brain"] = _render(brain, out_dir / "render_brain.png", "top")
    if surfaces:
        paths["cutaway"] = _render(surfaces, out_dir / "render_cutaway.png", "left", clip=True)
    return paths


def _table(rows: List[dict], columns: List[str], status_col: Optional[str] = None) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = []
    for r in rows:
        cells = []
        cls = ""
        for c in columns:
            v = r.get(c)
            if isinstance(v, float):
                text = f"{v:.4g}"
            else:
                text = "" if v is None else str(v)
            if c == status_col:
                mark = {"in-range": "&#10003; in range", "out-of-range": "&#9888; out of range",
                        "no-reference": "&ndash; no reference"}.get(text, html.escape(text))
                cls = {"in-range": "ok", "out-of-range": "bad"}.get(text, "")
                cells.append(f"<td class='{cls}'>{mark}</td>")
            elif c == "fraction_ok":
                ok = v is not None and float(v) >= 0.999
                cells.append(f"<td class='{'ok' if ok else 'bad'}'>{html.escape(text)}</td>")
            else:
                cells.append(f"<td>{html.escape(text)}</td>")
        # an out-of-range biometric shows as a highlighted row, where a reviewer looks first
        flagged = status_col is not None and str(r.get(status_col)) == "out-of-range"
        body.append(("<tr class='bad'>" if flagged else "<tr>") + "".join(cells) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _vessel_section(rows: Optional[List[dict]]) -> str:
    if not rows:
        return ""
    return ("<h2>Vessels</h2>\n<p>Named arteries of the centerline graph (branches.tsv, flow.tsv).</p>\n"
            + _table(rows, ["artery", "branches", "length_mm", "mean_radius_mm", "flow_ml_min"]))


def _quality_section(quality: Optional[dict]) -> str:
    """The quality record as a short list: what ran, how well the atlas registered, the flags."""
    if not quality:
        return ""
    items = []
    for key, value in sorted(quality.items()):
        if key == "flags":
            continue
        if isinstance(value, dict):
            value = ", ".join(f"{k} {v}" for k, v in sorted(value.items()))
        items.append(f"<li>{html.escape(key.replace('_', ' '))}: {html.escape(str(value))}</li>")
    flags = quality.get("flags") or []
    flag_html = ("<p class='bad'>Look here first: " + "; ".join(html.escape(f) for f in flags) + "</p>"
                 if flags else "<p class='ok'>Every compartment within its reference range.</p>")
    return f"<h2>Quality record</h2>\n{flag_html}\n<ul>{''.join(items)}</ul>"


def named_artery_rows(branch_rows: List[dict], flow_rows: Optional[List[dict]] = None) -> List[dict]:
    """One row per named artery from branches.tsv (and flow.tsv) rows: its branches, length
    (mm), length-weighted mean radius (mm) and the flow of its longest piece (mL/min)."""
    flow_of = {str(r.get("branch_id")): r.get("flow_ml_min") for r in (flow_rows or [])}
    by_name: Dict[str, List[dict]] = {}
    for r in branch_rows:
        name = r.get("name")
        if isinstance(name, str) and name:
            by_name.setdefault(name, []).append(r)
    out = []
    for name in sorted(by_name):
        rows = by_name[name]
        length = sum(float(r["length_mm"]) for r in rows)
        radius = sum(float(r["length_mm"]) * float(r["mean_radius_mm"]) for r in rows) / max(length, 1e-9)
        longest = max(rows, key=lambda r: float(r["length_mm"]))
        q = flow_of.get(str(longest["branch_id"]))
        out.append({"artery": name, "branches": " ".join(str(r["branch_id"]) for r in rows),
                    "length_mm": length, "mean_radius_mm": radius,
                    "flow_ml_min": abs(float(q)) if q not in (None, "") else None})
    return out


def write_report(out_dir: PathLike, t1: Optional[sitk.Image], labels: sitk.Image,
                 surfaces: Dict[str, vtk.vtkPolyData], biometrics_rows: List[dict],
                 quality_rows: List[dict], title: str = "BrainMesh report",
                 run_quality: Optional[dict] = None, vessel_rows: Optional[List[dict]] = None,
                 centerlines_flow: Optional[vtk.vtkPolyData] = None, t2: Optional[sitk.Image] = None) -> Path:
    """Write out_dir/report.html with its pictures (report_files/*.png) next to it.

    Parameters
    ----------
    out_dir : folder of the run.
    t1 : the T1 (any grid); None draws the overlays on a blank background.
    labels : label map (docs/DESIGN.md values).
    surfaces : name -> surface (mm), as from :func:`surfaces.extract_surfaces`.
    biometrics_rows : rows of biometrics.tsv (structure quantity value unit reference_low
        reference_high status ...).
    quality_rows : rows of mesh_quality.tsv (mesh measure min mean max fraction_ok).
    run_quality : optional quality record of the compartments (quality.json): shown first,
        with its flags, so that a reviewer knows where to look.
    centerlines_flow : optional centerlines with flow (centerlines_flow.vtp): in the viewer,
        coloured by flow.
    t2 : optional T2 on the T1's grid: the viewer's other background.
    vessel_rows : optional rows of :func:`named_artery_rows` (the named arteries: branches,
        length, radius, flow); a "Vessels" section when given.

    Returns
    -------
    Path of report.html.
    """
    out_dir = Path(out_dir)
    pics = RunPaths(out_dir).report_files
    pics.mkdir(parents=True, exist_ok=True)
    if t1 is None:
        t1 = sitk.Cast(labels, sitk.sitkFloat32) * 0.0
    slices = slice_overlays(t1, labels, pics)
    viewer = write_viewer(pics, t1, labels, surfaces, centerlines_flow, t2) or (
        "<p class='note'>No interactive viewer: its NiiVue bundle was not built (scripts/viewer_bundle.sh "
        "needs npm at set-up). The pictures below are the report.</p>")
    renders = surface_renderings(surfaces, pics) if surfaces else {}
    legend = "".join(f"<span class='sw' style='background:rgb{lbl.color}'></span>{lbl.name} "
                     for lbl in L.LABELS)

    def img(p, alt):
        rel = os.path.relpath(p, out_dir).replace(os.sep, "/")
        return f"<figure><img src='{html.escape(rel)}' alt='{html.escape(alt)}'><figcaption>{html.escape(alt)}</figcaption></figure>"

    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; color: #222; }}
figure {{ display: inline-block; margin: 0.4em; }} img {{ max-width: 420px; border: 1px solid #ccc; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }} td, th {{ border: 1px solid #bbb; padding: 2px 8px; }}
th {{ background: #eee; }} .ok {{ color: #176317; }} .bad {{ color: #a01010; font-weight: bold; }}
.sw {{ display: inline-block; width: 1em; height: 1em; border: 1px solid #888; margin: 0 4px 0 10px; vertical-align: middle; }}
.views {{ display: flex; gap: 0.5em; }} .view {{ flex: 1; max-width: 640px; height: 460px; border: 1px solid #ccc; }}
.controls label {{ margin-right: 1em; }} tr.bad td {{ background: #fde8e8; }}
body.teaching > :not(#viewer):not(h1) {{ display: none; }}
body.teaching .view {{ max-width: none; height: 80vh; }}
</style></head><body>
<h1>{html.escape(title)}</h1>
{_quality_section(run_quality)}
{viewer}
<h2>Label map on the T1</h2>
<p>Radiological orientation (the patient's right on the left). {legend}</p>
{''.join(img(p, f'{k} slice') for k, p in slices.items())}
<h2>Surfaces</h2>
{''.join(img(p, {'head': 'scalp surface, from the left', 'brain': 'pial (grey-matter) surface, from above', 'cutaway': 'all compartments, right half, from the left'}[k]) for k, p in renders.items())}
<h2>Biometrics</h2>
{_table(biometrics_rows, ['structure', 'quantity', 'value', 'unit', 'reference_low', 'reference_high', 'status'], 'status')}
<h2>Mesh quality</h2>
{_table(quality_rows, ['mesh', 'measure', 'min', 'mean', 'max', 'fraction_ok'])}
{_vessel_section(vessel_rows)}
</body></html>
"""
    return write_text(RunPaths(out_dir).report, page)
