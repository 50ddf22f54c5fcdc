"""Vessel surfaces: a triangulated wall from a vessel segmentation, in LPS millimetres.

The wall used for centerlines and radii (:func:`wall_surface`) is contoured by flying edges
(a fast marching cubes) on the intensity relative to the local wall level (half maximum)
inside the segmented tree and -1 outside it: sub-voxel where the data is, with the
segmentation's topology. A plain binary mask can be contoured too (:func:`mask_surface`:
Gaussian blur of half a voxel, iso-level 0.5). Windowed-sinc smoothing (a low-pass filter
that does not shrink, unlike Laplacian smoothing) removes the staircase while keeping
vessels one or two voxels across. Points are mapped from voxel indices to ITK physical
(LPS) points with the image's origin, spacing and direction.

References
----------
Schroeder W, Maynard R, Geveci B. Flying edges: a high-performance scalable isocontouring
algorithm. IEEE LDAV 2015:33-40. doi:10.1109/LDAV.2015.7348069
Taubin G, Zhang T, Golub G. Optimal surface smoothing as filter design. ECCV 1996,
LNCS 1064:283-292. doi:10.1007/BFb0015544
"""

import numpy as np
import SimpleITK as sitk
import vtk
from vtk.util import numpy_support


def image_to_vtk(image: sitk.Image) -> vtk.vtkImageData:
    """A SimpleITK scalar image as vtkImageData in index space (origin 0, spacing 1)."""
    arr = sitk.GetArrayFromImage(image)
    vimg = vtk.vtkImageData()
    vimg.SetDimensions(*image.GetSize())
    vimg.SetOrigin(0.0, 0.0, 0.0)
    vimg.SetSpacing(1.0, 1.0, 1.0)
    data = numpy_support.numpy_to_vtk(arr.ravel(order="C"), deep=True)
    data.SetName("scalars")
    vimg.GetPointData().SetScalars(data)
    return vimg


def index_to_lps_transform(image: sitk.Image) -> vtk.vtkTransform:
    """The affine map from continuous voxel index (i, j, k) to LPS mm of *image*."""
    d = np.array(image.GetDirection()).reshape(3, 3)
    m = d @ np.diag(image.GetSpacing())
    mat = vtk.vtkMatrix4x4()
    for r in range(3):
        for c in range(3):
            mat.SetElement(r, c, float(m[r, c]))
        mat.SetElement(r, 3, float(image.GetOrigin()[r]))
    t = vtk.vtkTransform()
    t.SetMatrix(mat)
    return t


def mask_surface(mask: sitk.Image, smoothing_iterations: int = 15, pass_band: float = 0.1,
                 sigma_voxels: float = 0.5, decimate: float = 0.0, level: float = 0.5) -> vtk.vtkPolyData:
    """Surface (LPS mm) of a binary mask: flying edges on the smoothed mask, windowed sinc.

    Parameters
    ----------
    mask : sitk.Image
        Binary vessel mask (non-zero = inside).
    smoothing_iterations : int
        Windowed-sinc iterations; few, so that small vessels keep their calibre.
    pass_band : float
        Windowed-sinc pass band (0..2; smaller smooths more).
    sigma_voxels : float
        Gaussian blur of the mask before contouring, in voxels.
    decimate : float
        Fraction of triangles to remove (vtkQuadricDecimation), 0 to keep all.
    level : float
        Iso-level of the blurred mask (0.5: half-way between outside and inside).

    Returns
    -------
    vtkPolyData, triangles with normals, points in LPS mm; empty when the mask is empty.
    """
    m = sitk.Cast(mask > 0, sitk.sitkFloat32)
    # background around the mask so the surface is closed at the image border
    m = sitk.ConstantPad(m, [2, 2, 2], [2, 2, 2], 0.0)
    if sigma_voxels > 0:
        m = sitk.SmoothingRecursiveGaussian(m, [sigma_voxels * s for s in m.GetSpacing()])
    return contour_lps(m, level, smoothing_iterations, pass_band, decimate)


def wall_surface(image: sitk.Image, wall_intensity: sitk.Image, mask: sitk.Image, width: float,
                 smoothing_iterations: int = 30, pass_band: float = 0.1) -> vtk.vtkPolyData:
    """Sub-voxel vessel wall (LPS mm): where the intensity crosses the wall level, near *mask*.

    A binary mask places the wall on voxel faces, and the maximal inscribed sphere of a
    voxelised tube touches its innermost corners, so radii come out too small. Here the
    contoured function is the intensity relative to the wall level (half maximum,
    :func:`BrainMeshLib.vessels.segmentation.local_wall_intensity`) inside the mask and -1
    outside, so the wall sits between the last mask voxel and the first outside voxel at a
    position weighted by how far the boundary voxel is above the wall level; the support is
    the mask, so the surface has its topology (one tree) and no other bright structure.
    Measured on the phantom (arteries, VMTK radius against truth, median signed error for
    radius >= 2 voxels): blurred-mask contour with 15 windowed-sinc iterations -11 %, this
    contour with 10 / 20 / 30 iterations -13 / -9 / -8 % (thin vessels -10 %).

    Parameters
    ----------
    image, wall_intensity : sitk.Image
        Intensity and the wall level per voxel, same grid.
    mask : sitk.Image
        The segmented vessel tree on that grid.
    width : float
        Intensity scale of the wall transition (the contoured function is
        clip((I - wall) / width, -1, 1)).

    Returns
    -------
    vtkPolyData in LPS mm.
    """
    m = sitk.Cast(mask > 0, sitk.sitkUInt8)
    f = sitk.Clamp((sitk.Cast(image, sitk.sitkFloat32) - wall_intensity) / float(max(width, 1e-6)),
                   sitk.sitkFloat32, -1.0, 1.0)
    # inside the mask the function is at least slightly positive: no hole where the
    # segmentation kept a voxel below the wall (thin vessels)
    f = sitk.Maximum(f, sitk.Cast(m, sitk.sitkFloat32) * 0.05)
    f = sitk.Mask(f, m, outsideValue=-1.0)
    f = sitk.ConstantPad(f, [2, 2, 2], [2, 2, 2], -1.0)
    return contour_lps(f, 0.0, smoothing_iterations, pass_band, 0.0)


def contour_lps(field: sitk.Image, level: float, smoothing_iterations: int = 15, pass_band: float = 0.1,
                decimate: float = 0.0) -> vtk.vtkPolyData:
    """Iso-surface of a scalar image at *level* (flying edges), smoothed, in LPS mm."""
    vimg = image_to_vtk(field)
    fe = vtk.vtkFlyingEdges3D()
    fe.SetInputData(vimg)
    fe.SetValue(0, level)
    fe.ComputeNormalsOff()
    fe.ComputeGradientsOff()
    fe.Update()
    surf = fe.GetOutput()
    if surf.GetNumberOfPoints() == 0:
        return vtk.vtkPolyData()
    if smoothing_iterations > 0:
        ws = vtk.vtkWindowedSincPolyDataFilter()
        ws.SetInputData(surf)
        ws.SetNumberOfIterations(smoothing_iterations)
        ws.SetPassBand(pass_band)
        ws.BoundarySmoothingOff()
        ws.FeatureEdgeSmoothingOff()
        ws.NonManifoldSmoothingOn()
        ws.NormalizeCoordinatesOn()
        ws.Update()
        surf = ws.GetOutput()
    if decimate > 0:
        dec = vtk.vtkQuadricDecimation()
        dec.SetInputData(surf)
        dec.SetTargetReduction(decimate)
        dec.VolumePreservationOn()
        dec.Update()
        surf = dec.GetOutput()
    tf = vtk.vtkTransformPolyDataFilter()
    tf.SetTransform(index_to_lps_transform(field))
    tf.SetInputData(surf)
    tf.Update()
    normals = vtk.vtkPolyDataNormals()
    normals.SetInputData(tf.GetOutput())
    normals.ConsistencyOn()
    normals.AutoOrientNormalsOn()
    normals.SplittingOff()
    normals.Update()
    return normals.GetOutput()


def surface_volume_ml(surface: vtk.vtkPolyData) -> float:
    """Enclosed volume (mL) of a closed surface (vtkMassProperties)."""
    if surface.GetNumberOfPoints() == 0:
        return 0.0
    mp = vtk.vtkMassProperties()
    mp.SetInputData(surface)
    mp.Update()
    return float(mp.GetVolume()) / 1000.0


def transform_polydata(data: vtk.vtkPolyData, transform: sitk.Transform) -> vtk.vtkPolyData:
    """Points of *data* mapped through a SimpleITK transform (e.g. MRA frame -> T1 frame)."""
    pts = numpy_support.vtk_to_numpy(data.GetPoints().GetData()).astype(float)
    moved = np.array([transform.TransformPoint(tuple(p)) for p in pts]).reshape(-1, 3)
    out = vtk.vtkPolyData()
    out.DeepCopy(data)
    out.GetPoints().SetData(numpy_support.numpy_to_vtk(moved, deep=True))
    if out.GetPointData().GetNormals() is not None:
        normals = vtk.vtkPolyDataNormals()
        normals.SetInputData(out)
        normals.SplittingOff()
        normals.Update()
        out = normals.GetOutput()
    return out
