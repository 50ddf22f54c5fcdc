"""Render the extension's icons and screenshot off-screen with VTK (no placeholder art).

Every picture is a rendering of real geometry:

- the screenshot and the extension / BrainMeshModule icons show surfaces extracted from the
  Seg3D tutorial head (``../shared/data/seg3d_mit``, MIT licence): the scalp from the T1,
  and the skull and intracranial masks, cut away so the nesting of the compartments shows;
- the VesselModule icon shows a vessel tree as tubes whose radii follow Murray's law
  (r_parent^3 = sum r_child^3), or the phantom's true centerlines when ``--centerlines``
  names a ``truth/centerlines.vtp`` (point data "Radius" in mm, cell data "Type");
- with ``--phantom DIR`` a second screenshot shows the digital phantom's truth (scalp and
  skull cut away, grey matter, arteries and veins as tubes of their true radius);
- with ``--spine RESULTS`` (a folder of ``brainmesh spine``) only the picture of the stitched
  spine is made: its T2's mid-sagittal slice and, beside it, the spinal CSF and cord surfaces;
- with ``--slicer-scene RESULTS`` (a folder of ``brainmesh run``) only the picture of the
  results as Slicer's 3D view shows them is made (docs/slicer.md): Slicer's background
  gradient, the surface models in the label table's colors (scalp and skull at the lowered
  opacity the guide suggests), the centerlines as tubes of their radius, seen from the front.

Run from the project root (needs an off-screen OpenGL, e.g. EGL)::

    VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow .venv/bin/python Resources/Screenshots/render_artwork.py \
        --centerlines PHANTOM/truth/centerlines.vtp --phantom PHANTOM

Colors are those of the label table (:mod:`BrainMeshLib.core.labels`, docs/DESIGN.md).
"""

import argparse
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

import numpy as np
import SimpleITK as sitk
import vtk
from vtk.util import numpy_support

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "seg3d_mit"

FLESH = (241 / 255, 214 / 255, 145 / 255)
BONE = (1.0, 1.0, 1.0)
BRAIN = (150 / 255, 150 / 255, 150 / 255)   # grey matter (90) lifted for shading
ARTERY = (220 / 255, 30 / 255, 30 / 255)
VEIN = (20 / 255, 40 / 255, 150 / 255)


# ------------------------------------------------------------------ geometry

def _to_vtk_image(mask: sitk.Image) -> vtk.vtkImageData:
    """A binary SimpleITK image as vtkImageData in LPS mm (axes permuted/flipped to identity direction)."""
    mask = sitk.DICOMOrient(mask, "LPS")          # flips/permutes axes so the direction is identity
    if not np.allclose(mask.GetDirection(), np.eye(3).ravel()):
        raise ValueError("oblique volumes are not supported here")
    array = sitk.GetArrayFromImage(mask).astype(np.uint8)          # z, y, x
    image = vtk.vtkImageData()
    image.SetDimensions(mask.GetSize())
    image.SetSpacing(mask.GetSpacing())
    image.SetOrigin(mask.GetOrigin())
    scalars = numpy_support.numpy_to_vtk(array.ravel(), deep=True, array_type=vtk.VTK_UNSIGNED_CHAR)
    image.GetPointData().SetScalars(scalars)
    return image


def mask_surface(mask: sitk.Image, smoothing_iterations: int = 30) -> vtk.vtkPolyData:
    """Smooth triangulated boundary of a binary mask, in LPS mm."""
    mc = vtk.vtkFlyingEdges3D()
    mc.SetInputData(_to_vtk_image(mask))
    mc.SetValue(0, 0.5)
    smooth = vtk.vtkWindowedSincPolyDataFilter()
    smooth.SetInputConnection(mc.GetOutputPort())
    smooth.SetNumberOfIterations(smoothing_iterations)
    smooth.SetPassBand(0.05)
    smooth.NonManifoldSmoothingOn()
    smooth.NormalizeCoordinatesOn()
    normals = vtk.vtkPolyDataNormals()
    normals.SetInputConnection(smooth.GetOutputPort())
    normals.SetFeatureAngle(80)
    normals.Update()
    return normals.GetOutput()


def _largest_component(mask: sitk.Image) -> sitk.Image:
    cc = sitk.RelabelComponent(sitk.ConnectedComponent(mask), sortByObjectSize=True)
    return sitk.Cast(cc == 1, sitk.sitkUInt8)


def seg3d_head_masks():
    """Scalp (whole head), skull and intracranial masks of the Seg3D head, on the mask grid (LPS mm)."""
    brain = sitk.Cast(sitk.ReadImage(str(DATA / "Brain.nrrd")) > 0, sitk.sitkUInt8)
    skull = sitk.Resample(sitk.ReadImage(str(DATA / "Skull.nrrd")), brain, sitk.Transform(),
                          sitk.sitkNearestNeighbor)
    skull = sitk.Cast(skull > 0, sitk.sitkUInt8)
    t1 = sitk.ReadImage(str(DATA / "MR_T1_wholehead.nii.gz"), sitk.sitkFloat32)
    t1 = sitk.Resample(t1, brain, sitk.Transform(), sitk.sitkLinear)   # T1 grid is (-1,-1,1); masks identity
    head = sitk.OtsuThreshold(sitk.SmoothingRecursiveGaussian(t1, 2.0), 0, 1)
    head = _largest_component(head)
    head = sitk.BinaryMorphologicalClosing(head, [5, 5, 5])
    head = sitk.BinaryFillhole(head)
    head = sitk.Or(head, sitk.Or(skull, brain))
    return head, skull, brain


def murray_tree(depth: int = 5, root_radius_mm: float = 2.4, seed: int = 3) -> vtk.vtkPolyData:
    """A planar-ish branching tree: each parent splits in two children with r^3 conserved.

    Returns polylines with point data "Radius" (mm) and cell data "Type" (0 artery).
    """
    rng = np.random.default_rng(seed)
    points = vtk.vtkPoints()
    lines = vtk.vtkCellArray()
    radius = vtk.vtkDoubleArray()
    radius.SetName("Radius")
    kind = vtk.vtkIntArray()
    kind.SetName("Type")

    def grow(start, direction, r, length, level):
        end = start + direction * length
        ids = []
        for t in np.linspace(0.0, 1.0, 8):
            ids.append(points.InsertNextPoint(*(start + t * (end - start))))
            radius.InsertNextValue(r)
        lines.InsertNextCell(len(ids), ids)
        kind.InsertNextValue(0)
        if level == depth:
            return
        share = rng.uniform(0.35, 0.65)                       # flow split between children
        r1, r2 = r * share ** (1 / 3), r * (1 - share) ** (1 / 3)   # Murray: r^3 = r1^3 + r2^3
        spread = math.radians(rng.uniform(28, 42))
        for rc, sign in ((r1, 1.0), (r2, -1.0)):
            c, s = math.cos(sign * spread), math.sin(sign * spread)
            d = np.array([c * direction[0] - s * direction[1], s * direction[0] + c * direction[1],
                          rng.uniform(-0.15, 0.15)])
            grow(end, d / np.linalg.norm(d), rc, length * rng.uniform(0.72, 0.85), level + 1)

    grow(np.zeros(3), np.array([0.0, 1.0, 0.0]), root_radius_mm, 30.0, 0)
    tree = vtk.vtkPolyData()
    tree.SetPoints(points)
    tree.SetLines(lines)
    tree.GetPointData().AddArray(radius)
    tree.GetPointData().SetActiveScalars("Radius")
    tree.GetCellData().AddArray(kind)
    return tree


def vessel_tubes(centerlines: vtk.vtkPolyData, vessel_type: int) -> vtk.vtkPolyData:
    """Tubes of radius "Radius" (mm) around the centerline cells of one "Type"."""
    threshold = vtk.vtkThreshold()
    threshold.SetInputData(centerlines)
    threshold.SetInputArrayToProcess(0, 0, 0, vtk.vtkDataObject.FIELD_ASSOCIATION_CELLS, "Type")
    threshold.SetLowerThreshold(vessel_type - 0.5)
    threshold.SetUpperThreshold(vessel_type + 0.5)
    surface = vtk.vtkGeometryFilter()
    surface.SetInputConnection(threshold.GetOutputPort())
    surface.Update()
    lines = surface.GetOutput()
    lines.GetPointData().SetActiveScalars("Radius")
    tube = vtk.vtkTubeFilter()
    tube.SetInputData(lines)
    tube.SetVaryRadiusToVaryRadiusByAbsoluteScalar()
    tube.SetNumberOfSides(16)
    tube.CappingOn()
    tube.Update()
    return tube.GetOutput()


# ------------------------------------------------------------------ rendering

def _actor(poly, color, opacity=1.0, specular=0.2):
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(poly)
    mapper.ScalarVisibilityOff()
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    prop = actor.GetProperty()
    prop.SetColor(*color)
    prop.SetOpacity(opacity)
    prop.SetSpecular(specular)
    prop.SetSpecularPower(20)
    return actor


def _cut_away(poly, bounds_lps):
    """Remove the part of a surface inside an axis-aligned box (LPS mm) to show what is inside."""
    box = vtk.vtkBox()
    box.SetBounds(*bounds_lps)
    clip = vtk.vtkClipPolyData()
    clip.SetInputData(poly)
    clip.SetClipFunction(box)
    clip.Update()
    return clip.GetOutput()


def render(actors, path: Path, size, camera_setup, background=(1.0, 1.0, 1.0), transparent=False):
    renderer = vtk.vtkRenderer()
    renderer.SetBackground(*background)
    if transparent:
        renderer.SetBackgroundAlpha(0.0)
    for a in actors:
        renderer.AddActor(a)
    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetMultiSamples(8)
    if transparent:
        window.SetAlphaBitPlanes(1)
    window.SetSize(*size)
    window.AddRenderer(renderer)
    renderer.ResetCamera()
    camera_setup(renderer.GetActiveCamera())
    renderer.ResetCameraClippingRange()
    window.Render()
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(window)
    if transparent:
        grab.SetInputBufferTypeToRGBA()
    grab.ReadFrontBufferOff()
    grab.Update()
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = vtk.vtkPNGWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(grab.GetOutput())
    writer.Write()
    return path


def _oblique_left_front(camera):
    """Look at the head from its front-left and a little above (LPS: +x left, -y anterior, +z up)."""
    focal = np.array(camera.GetFocalPoint())
    distance = camera.GetDistance()
    direction = np.array([0.75, -0.55, 0.35])
    camera.SetPosition(*(focal + distance * direction / np.linalg.norm(direction)))
    camera.SetViewUp(0, 0, 1)
    camera.Zoom(1.25)


def _top_down(camera):
    focal = np.array(camera.GetFocalPoint())
    camera.SetPosition(*(focal + np.array([0, 0, camera.GetDistance()])))
    camera.SetViewUp(0, 1, 0)
    camera.Zoom(1.15)


def head_actors():
    head, skull, brain = seg3d_head_masks()
    scalp_s, skull_s, brain_s = (mask_surface(m) for m in (head, skull, brain))
    # cut away the upper front-left octant of scalp and skull (LPS: x>c left, y<c anterior, z>c superior)
    b = scalp_s.GetBounds()
    c = [(b[0] + b[1]) / 2, (b[2] + b[3]) / 2, (b[4] + b[5]) / 2]
    big = 1000.0
    octant = (c[0], big, -big, c[1], c[2] - 10.0, big)
    return [_actor(_cut_away(scalp_s, octant), FLESH),
            _actor(_cut_away(skull_s, (c[0] + 8, big, -big, c[1] - 8, c[2] - 2.0, big)), BONE),
            _actor(brain_s, BRAIN, specular=0.35)]


def phantom_actors(phantom_dir: Path):
    """The digital phantom's truth: scalp and skull cut away, the grey-matter surface, and both vessel trees."""
    labels = sitk.ReadImage(str(phantom_dir / "truth" / "labels.nii.gz"))
    head = sitk.Cast(labels > 0, sitk.sitkUInt8)
    skull = sitk.Cast(labels == 2, sitk.sitkUInt8)
    brain = sitk.Cast(sitk.And(labels >= 4, labels <= 8), sitk.sitkUInt8)
    scalp_s, skull_s, brain_s = (mask_surface(m, 20) for m in (head, skull, brain))
    b = scalp_s.GetBounds()
    c = [(b[0] + b[1]) / 2, (b[2] + b[3]) / 2, (b[4] + b[5]) / 2]
    big = 1000.0
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(phantom_dir / "truth" / "centerlines.vtp"))
    reader.Update()
    centerlines = reader.GetOutput()
    return [_actor(_cut_away(scalp_s, (c[0] - 20, big, -big, c[1], c[2] - 30.0, big)), FLESH),
            _actor(_cut_away(skull_s, (c[0] - 12, big, -big, c[1] - 8, c[2] - 22.0, big)), BONE),
            _actor(brain_s, (90 / 255 + 0.25, 90 / 255 + 0.25, 90 / 255 + 0.25), opacity=0.55, specular=0.3),
            _actor(vessel_tubes(centerlines, 0), ARTERY, specular=0.4),
            _actor(vessel_tubes(centerlines, 1), VEIN, specular=0.4)]


#: Slicer's default 3D view background (qMRMLThreeDView): light blue-grey at the bottom, darker above
SLICER_BACKGROUND = ((0.7568627, 0.7647059, 0.9098039), (0.4549020, 0.4705882, 0.7450980))
#: surface file -> opacity in the Slicer picture (outer layers lowered and CSF, grey matter hidden, as a user
#: does in the Segmentations module to see the white matter, ventricles and vessels inside)
SLICER_OPACITY = {"scalp": 0.15, "skull": 0.25, "csf": 0.0, "grey_matter": 0.0}


def slicer_scene_actors(results: Path):
    """The surface models and centerline tubes of a results folder, in the label table's colors."""
    sys.path.insert(0, str(ROOT / "BrainMeshModule"))
    from BrainMeshLib.core import labels as label_table
    actors = []
    for path in sorted((results / "surfaces").glob("*.vtp")):
        name = path.stem
        label = label_table.BY_NAME.get(name)
        opacity = SLICER_OPACITY.get(name, 1.0)
        if label is None or opacity == 0.0:
            continue
        reader = vtk.vtkXMLPolyDataReader()
        reader.SetFileName(str(path))
        reader.Update()
        actors.append(_actor(reader.GetOutput(), label.color_float, opacity=opacity, specular=0.3))
    centerlines = results / "centerlines.vtp"
    if centerlines.is_file():
        reader = vtk.vtkXMLPolyDataReader()
        reader.SetFileName(str(centerlines))
        reader.Update()
        actors += [_actor(vessel_tubes(reader.GetOutput(), 0), ARTERY, specular=0.4),
                   _actor(vessel_tubes(reader.GetOutput(), 1), VEIN, specular=0.4)]
    return actors


def _slicer_front(camera):
    """Slicer's default 3D view direction (from the front: LPS -y), turned a little to the left and raised."""
    focal = np.array(camera.GetFocalPoint())
    direction = np.array([0.8, -1.0, 0.35])
    camera.SetPosition(*(focal + camera.GetDistance() * direction / np.linalg.norm(direction)))
    camera.SetViewUp(0, 0, 1)
    camera.Zoom(1.35)


def render_slicer_view(results: Path, path: Path, size=(640, 480)) -> Path:
    """:func:`render` with Slicer's 3D-view background gradient and depth peeling (its translucency)."""
    renderer = vtk.vtkRenderer()
    renderer.GradientBackgroundOn()
    renderer.SetBackground(*SLICER_BACKGROUND[0])
    renderer.SetBackground2(*SLICER_BACKGROUND[1])
    renderer.SetUseDepthPeeling(1)
    renderer.SetMaximumNumberOfPeels(8)
    for a in slicer_scene_actors(results):
        renderer.AddActor(a)
    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetAlphaBitPlanes(1)
    window.SetMultiSamples(0)   # depth peeling needs it off
    window.SetSize(*size)
    window.AddRenderer(renderer)
    renderer.ResetCamera()
    _slicer_front(renderer.GetActiveCamera())
    renderer.ResetCameraClippingRange()
    window.Render()
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(window)
    grab.ReadFrontBufferOff()
    grab.Update()
    quantize = vtk.vtkImageShiftScale()   # fewer distinct shades of the gradient: a smaller PNG
    quantize.SetInputData(grab.GetOutput())
    quantize.SetOutputScalarTypeToUnsignedChar()
    writer = vtk.vtkPNGWriter()
    writer.SetCompressionLevel(9)
    writer.SetFileName(str(path))
    writer.SetInputConnection(quantize.GetOutputPort())
    writer.Write()
    return path


def spine_actors(results: Path):
    """A results folder of brainmesh spine: the stitched T2's mid-sagittal slice through the
    canal and, beside it (moved 40 mm past its posterior edge), the spinal CSF (translucent)
    and cord surfaces."""
    t2 = sitk.DICOMOrient(sitk.ReadImage(str(results / "stitched_T2.nii.gz"), sitk.sitkFloat32), "LPS")
    labels = sitk.DICOMOrient(sitk.ReadImage(str(results / "spine_labels.nii.gz")), "LPS")
    ix = int(np.median(np.argwhere(sitk.GetArrayViewFromImage(labels) > 0)[:, 2]))
    arr = sitk.GetArrayFromImage(t2)[:, :, ix:ix + 1]
    image = vtk.vtkImageData()
    image.SetDimensions(1, arr.shape[1], arr.shape[0])
    image.SetSpacing(t2.GetSpacing())
    image.SetOrigin(t2.TransformIndexToPhysicalPoint([ix, 0, 0]))
    image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(arr.ravel(), deep=True))
    high = float(np.percentile(arr[arr > 0], 99.5))
    colors = vtk.vtkImageMapToWindowLevelColors()
    colors.SetInputData(image)
    colors.SetWindow(high)
    colors.SetLevel(high / 2)
    colors.Update()
    slice_actor = vtk.vtkImageActor()
    slice_actor.GetMapper().SetInputConnection(colors.GetOutputPort())
    slice_actor.SetDisplayExtent(0, 0, 0, arr.shape[1] - 1, 0, arr.shape[0] - 1)
    width = t2.GetSize()[1] * t2.GetSpacing()[1]
    move = vtk.vtkTransform()
    move.Translate(-0.5 * t2.GetSpacing()[0], width + 40.0, 0.0)
    actors = [slice_actor]
    for name, color, opacity in (("spinal_csf", (150 / 255, 190 / 255, 1.0), 0.3),
                                 ("spinal_cord", (1.0, 244 / 255, 209 / 255), 1.0)):
        reader = vtk.vtkXMLPolyDataReader()
        reader.SetFileName(str(results / "surfaces" / f"{name}.vtp"))
        reader.Update()
        shifted = vtk.vtkTransformPolyDataFilter()
        shifted.SetInputData(reader.GetOutput())
        shifted.SetTransform(move)
        shifted.Update()
        actors.append(_actor(shifted.GetOutput(), color, opacity=opacity, specular=0.3))
    return actors


def _from_left(camera):
    """A lateral view: from the subject's left (LPS +x), head up, anterior to the left."""
    focal = np.array(camera.GetFocalPoint())
    camera.SetPosition(*(focal + np.array([camera.GetDistance(), 0.0, 0.0])))
    camera.SetViewUp(0, 0, 1)
    camera.Zoom(1.45)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--centerlines", default=None,
                        help="truth/centerlines.vtp of a phantom for the VesselModule icon (default: a Murray tree)")
    parser.add_argument("--phantom", default=None,
                        help="a phantom folder (brainmesh phantom --spacing 1.5) for the second screenshot")
    parser.add_argument("--slicer-scene", default=None,
                        help="a results folder of brainmesh run: make only the picture of Slicer's 3D view")
    parser.add_argument("--spine", default=None,
                        help="a results folder of brainmesh spine: make only the picture of the stitched spine")
    args = parser.parse_args(argv)
    if args.spine:
        path = render(spine_actors(Path(args.spine)), ROOT / "Resources" / "Screenshots" / "BrainMesh_spine.png",
                      (560, 820), _from_left, background=(0.0, 0.0, 0.0))
        print(path.relative_to(ROOT))
        return
    if args.slicer_scene:
        path = render_slicer_view(Path(args.slicer_scene),
                                  ROOT / "Resources" / "Screenshots" / "BrainMesh_slicer_3d_view.png")
        print(path.relative_to(ROOT))
        return
    if not DATA.exists():
        sys.exit(f"the Seg3D head is not available at {DATA}")

    actors = head_actors()
    out = [
        render(actors, ROOT / "Resources" / "Screenshots" / "BrainMesh_seg3d_head_cutaway.png", (1024, 768),
               _oblique_left_front),
        render(actors, ROOT / "Resources" / "Icons" / "BrainMesh.png", (128, 128), _oblique_left_front,
               transparent=True),
        render(actors, ROOT / "BrainMeshModule" / "Resources" / "Icons" / "BrainMeshModule.png", (128, 128),
               _oblique_left_front, transparent=True),
    ]

    if args.centerlines:
        reader = vtk.vtkXMLPolyDataReader()
        reader.SetFileName(args.centerlines)
        reader.Update()
        centerlines = reader.GetOutput()
        vessels = [_actor(vessel_tubes(centerlines, 0), ARTERY, specular=0.4),
                   _actor(vessel_tubes(centerlines, 1), VEIN, specular=0.4)]
    else:
        vessels = [_actor(vessel_tubes(murray_tree(), 0), ARTERY, specular=0.4)]
    out.append(render(vessels, ROOT / "VesselModule" / "Resources" / "Icons" / "VesselModule.png", (128, 128),
                      _oblique_left_front if args.centerlines else _top_down, transparent=True))
    if args.phantom:
        out.append(render(phantom_actors(Path(args.phantom)), ROOT / "Resources" / "Screenshots" / "BrainMesh_phantom.png",
                          (1024, 768), _oblique_left_front))
    for p in out:
        print(p.relative_to(ROOT))


if __name__ == "__main__":
    main()
