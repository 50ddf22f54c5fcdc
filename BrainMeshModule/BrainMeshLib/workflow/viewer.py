"""The report's interactive viewer: NiiVue (WebGL2) with the T1 (or T2), its labels, the surfaces and
the centerlines by flow, offline.

NiiVue (Taylor et al., npm @niivue/niivue, BSD-2-Clause) is bundled at set-up into one classic
script (scripts/viewer_bundle.sh; a browser runs no ES module from file://), copied beside the
report. The data go into report_files/viewer_data.js as data: URLs, which a page opened from
file:// may read (it may not fetch files next to it): the T1 as 8-bit, the labels, and each
surface decimated to at most :data:`MAX_TRIANGLES` triangles as binary STL. Without the bundle
the report keeps its static pictures and says why.
"""

import base64
import json
import shutil
import tempfile
from pathlib import Path
from typing import Dict, Optional

import numpy as np
import SimpleITK as sitk
import vtk

from BrainMeshLib import RESOURCES
from BrainMeshLib.core import labels as L
from BrainMeshLib.io.vtkio import ras_lps_flip
from BrainMeshLib.slicer.scalars import FLOW_ARRAY

#: the bundle scripts/viewer_bundle.sh builds
BUNDLE = RESOURCES / "viewer" / "niivue.iife.js"
#: triangles kept per surface in the viewer (a laptop draws a few hundred thousand at ease)
MAX_TRIANGLES = 40000
#: the T1 is shown on a grid no finer than this (mm) when it holds more than VOLUME_MAX_VOXELS
VOLUME_SPACING_MM, VOLUME_MAX_VOXELS = 1.5, 12_000_000
#: outer layers drawn see-through, so that the brain shows inside them
OPACITY = {"scalp": 0.25, "skull": 0.35, "csf": 0.3}


def _data_url(path: Path) -> str:
    return "data:application/octet-stream;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _t1_for_viewer(t1: sitk.Image) -> sitk.Image:
    """The T1 as 8-bit (1st-99.5th percentile), on a coarser grid when it is large."""
    image = sitk.Cast(t1, sitk.sitkFloat32)
    if np.prod(image.GetSize()) > VOLUME_MAX_VOXELS:
        factor = [max(1.0, VOLUME_SPACING_MM / s) for s in image.GetSpacing()]
        size = [max(1, int(round(n / f))) for n, f in zip(image.GetSize(), factor)]
        spacing = [s * n / m for s, n, m in zip(image.GetSpacing(), image.GetSize(), size)]
        image = sitk.Resample(image, size, sitk.Transform(), sitk.sitkLinear, image.GetOrigin(), spacing,
                              image.GetDirection(), 0.0, sitk.sitkFloat32)
    a = sitk.GetArrayViewFromImage(image)
    lo, hi = np.percentile(a[a > a.min()] if (a > a.min()).any() else a, [1, 99.5])
    out = sitk.GetImageFromArray(np.clip((a - lo) / max(hi - lo, 1e-6) * 255.0, 0, 255).astype(np.uint8))
    out.CopyInformation(image)
    return out


def _stl(surface: vtk.vtkPolyData, path: Path) -> Path:
    """*surface* decimated to at most MAX_TRIANGLES triangles, as binary STL in RAS mm (NiiVue's world)."""
    poly = surface
    n = poly.GetNumberOfPolys()
    if n > MAX_TRIANGLES:
        dec = vtk.vtkQuadricDecimation()
        dec.SetInputData(poly)
        dec.SetTargetReduction(1.0 - MAX_TRIANGLES / n)
        dec.Update()
        poly = dec.GetOutput()
    writer = vtk.vtkSTLWriter()
    writer.SetFileTypeToBinary()
    # LPS (ITK, BrainMesh) -> RAS (NIfTI world, which NiiVue draws in)
    writer.SetInputData(ras_lps_flip(poly))
    writer.SetFileName(str(path))
    writer.Write()
    return path


def _trk(lines: vtk.vtkPolyData, cell_array: str, path: Path) -> Optional[Path]:
    """The polylines of *lines* as a TrackVis .trk file (RAS mm) with the magnitude of
    *cell_array* as each streamline's property (a flow's sign is only the polyline's direction),
    which NiiVue colours by (its "dps0" fibre colour); None when empty."""
    values = lines.GetCellData().GetArray(cell_array)
    if values is None or lines.GetNumberOfCells() == 0:
        return None
    header = bytearray(1000)
    header[0:6] = b"TRACK\0"
    np.frombuffer(header, np.float32, 3, 12)[:] = 1.0            # voxel size 1 mm: voxmm = mm
    np.frombuffer(header, np.int16, 1, 238)[:] = 1               # one property per streamline
    header[240:240 + len(cell_array[:19])] = cell_array[:19].encode("ascii")
    np.frombuffer(header, np.float32, 16, 440)[:] = np.eye(4, dtype=np.float32).ravel()   # vox_to_ras
    header[948:952] = b"RAS\0"
    np.frombuffer(header, np.int32, 1, 988)[:] = lines.GetNumberOfCells()
    np.frombuffer(header, np.int32, 1, 992)[:] = 2
    np.frombuffer(header, np.int32, 1, 996)[:] = 1000
    body = []
    pts = np.array([lines.GetPoint(i) for i in range(lines.GetNumberOfPoints())], np.float32)
    pts[:, :2] *= -1.0                                           # LPS -> RAS
    for c in range(lines.GetNumberOfCells()):
        ids = lines.GetCell(c).GetPointIds()
        track = pts[[ids.GetId(k) for k in range(ids.GetNumberOfIds())]] + 0.5   # TrackVis voxmm: corner at -0.5
        body += [np.int32(len(track)).tobytes(), track.astype("<f4").tobytes(),
                 np.float32(abs(values.GetTuple1(c))).tobytes()]
    path.write_bytes(bytes(header) + b"".join(body))
    return path


def _label_colormap() -> dict:
    """NiiVue's label colour map of docs/DESIGN.md's labels (index 0 transparent)."""
    top = max(lbl.value for lbl in L.LABELS)
    r, g, b, a, names = [0] * (top + 1), [0] * (top + 1), [0] * (top + 1), [0] * (top + 1), [""] * (top + 1)
    for lbl in L.LABELS:
        r[lbl.value], g[lbl.value], b[lbl.value] = (int(c) for c in lbl.color)
        a[lbl.value], names[lbl.value] = 255, lbl.name
    return {"R": r, "G": g, "B": b, "A": a, "I": list(range(top + 1)), "labels": names}


def write_viewer(files_dir: Path, t1: sitk.Image, labels: sitk.Image,
                 surfaces: Dict[str, vtk.vtkPolyData],
                 centerlines_flow: Optional[vtk.vtkPolyData] = None,
                 t2: Optional[sitk.Image] = None) -> Optional[str]:
    """Write the viewer's script and data into *files_dir*; return its HTML section, or None
    when the NiiVue bundle was not built. *centerlines_flow*: the flow stage's centerlines
    (cell data :data:`FLOW_ARRAY`, mL/min), drawn as tubes coloured by flow with a colour bar.
    *t2*: the T2 on the T1's grid (registration/T2_on_T1), offered as the other background."""
    if not BUNDLE.is_file():
        return None
    files_dir = Path(files_dir)
    files_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(BUNDLE, files_dir / "niivue.iife.js")
    names = [n for n in surfaces if surfaces[n].GetNumberOfPolys() > 0]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sitk.WriteImage(_t1_for_viewer(t1), str(tmp / "t1.nii.gz"))
        sitk.WriteImage(sitk.Cast(labels, sitk.sitkUInt8), str(tmp / "labels.nii.gz"))
        if t2 is not None:
            sitk.WriteImage(_t1_for_viewer(t2), str(tmp / "t2.nii.gz"))
        data = {"t1": _data_url(tmp / "t1.nii.gz"), "labels": _data_url(tmp / "labels.nii.gz"),
                "meshes": [{"name": n, "url": _data_url(_stl(surfaces[n], tmp / f"{n}.stl")),
                            "rgba255": list(L.BY_NAME[n].color) + [255] if n in L.BY_NAME else [200, 200, 200, 255],
                            "opacity": OPACITY.get(n, 1.0)} for n in names],
                "colormap": _label_colormap(), "flow": None,
                "t2": _data_url(tmp / "t2.nii.gz") if t2 is not None else None}
        trk = _trk(centerlines_flow, FLOW_ARRAY, tmp / "flow.trk") if centerlines_flow is not None else None
        if trk is not None:
            data["flow"] = _data_url(trk)
    (files_dir / "viewer_data.js").write_text("window.BRAINMESH_VIEWER = " + json.dumps(data) + ";\n", encoding="utf-8")
    boxes = "".join(f"<label><input type='checkbox' class='mesh' data-index='{i}' checked> {n}</label> "
                    for i, n in enumerate(names))
    if data["flow"] is not None:
        boxes += (f"<label><input type='checkbox' class='mesh' data-index='{len(names)}' checked> centerlines by "
                  "flow (mL/min, colour bar)</label>")
    return f"""<section id="viewer">
<h2>Interactive viewer</h2>
<p class="controls"><button id="teaching" type="button">Teaching view</button>
<label><input type="checkbox" id="overlay" checked> labels over the T1</label>
<label>slice <input type="range" id="slice" min="0" max="1000" value="500"></label>
<select id="plane"><option value="0">axial</option><option value="1">coronal</option><option value="2">sagittal</option></select>
{"<select id='background'><option value='0'>T1</option><option value='1'>T2</option></select>" if t2 is not None else ""}</p>
<div class="views"><div class="view"><canvas id="slices"></canvas></div><div class="view"><canvas id="render"></canvas></div></div>
<p class="controls">Surfaces: {boxes}</p>
<script src="report_files/niivue.iife.js"></script>
<script src="report_files/viewer_data.js"></script>
<script>{_SCRIPT}</script>
</section>"""


_SCRIPT = """
(async () => {
  const D = window.BRAINMESH_VIEWER;
  const slices = new niivue.Niivue({backColor: [0, 0, 0, 1], show3Dcrosshair: false, isColorbar: false});
  const render = new niivue.Niivue({backColor: [1, 1, 1, 1], show3Dcrosshair: false});
  await slices.attachTo("slices");
  await render.attachTo("render");
  const volumes = [{url: D.t1, name: "t1.nii.gz"}];
  if (D.t2) volumes.push({url: D.t2, name: "t2.nii.gz", opacity: 0.0});
  volumes.push({url: D.labels, name: "labels.nii.gz", opacity: 0.5});
  await slices.loadVolumes(volumes);
  const overlay = slices.volumes.length - 1;
  slices.volumes[overlay].setColormapLabel(D.colormap);
  slices.updateGLVolume();
  slices.setSliceType(slices.sliceTypeAxial);
  const meshes = D.meshes.map(m => ({url: m.url, name: m.name + ".stl", rgba255: m.rgba255, opacity: m.opacity}));
  if (D.flow) {
    meshes.push({url: D.flow, name: "flow.trk"});
  }
  await render.loadMeshes(meshes);
  if (D.flow) {   // each centerline a tube coloured by its flow (mL/min), with a colour bar
    const tract = render.meshes[render.meshes.length - 1];
    render.setMeshProperty(tract.id, "fiberRadius", 0.8);
    render.setMeshProperty(tract.id, "fiberDither", 0.0);
    render.setMeshProperty(tract.id, "colormap", "warm");
    render.setMeshProperty(tract.id, "fiberColor", "DPS0");
    render.opts.isColorbar = true;
    render.drawScene();
  }
  render.setSliceType(render.sliceTypeRender);
  const axis = () => Number(document.getElementById("plane").value);
  const sliceTypes = [slices.sliceTypeAxial, slices.sliceTypeCoronal, slices.sliceTypeSagittal];
  const place = () => {
    const pos = slices.scene.crosshairPos.slice();
    pos[2 - axis()] = Number(document.getElementById("slice").value) / 1000;
    slices.scene.crosshairPos = pos;
    slices.drawScene();
  };
  document.getElementById("slice").addEventListener("input", place);
  document.getElementById("plane").addEventListener("change", () => { slices.setSliceType(sliceTypes[axis()]); place(); });
  document.getElementById("overlay").addEventListener("change", e => {
    slices.setOpacity(overlay, e.target.checked ? 0.5 : 0.0);
  });
  const background = document.getElementById("background");
  if (background) background.addEventListener("change", e => {   // the T2 drawn over the T1, or not
    slices.setOpacity(1, Number(e.target.value) === 1 ? 1.0 : 0.0);
  });
  document.querySelectorAll("input.mesh").forEach(box => box.addEventListener("change", e => {
    const m = render.meshes[Number(e.target.dataset.index)];
    render.setMeshProperty(m.id, "visible", e.target.checked);
    render.drawScene();
  }));
  document.getElementById("teaching").addEventListener("click", () => document.body.classList.toggle("teaching"));
  document.body.dataset.viewer = "ready";
})().catch(e => { document.body.dataset.viewer = "error: " + e; throw e; });
"""
