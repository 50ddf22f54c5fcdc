"""Reading and writing meshes (vtkPolyData, vtkUnstructuredGrid) in LPS millimetres.

Files say their coordinate system the way Slicer's model storage node expects: a field-data
string array ``SPACE`` = ``LPS`` in .vtp/.vtu, ``SPACE=LPS`` in the header of legacy .vtk
and .stl. Points are ITK physical points (LPS), the same space as the volumes.
"""

import os
from pathlib import Path
from typing import Union

import vtk
from vtk.util import numpy_support  # noqa: F401  (re-exported for callers)

from BrainMeshLib.core.atomic import atomic_path
from BrainMeshLib.core.errors import InputError

PathLike = Union[str, os.PathLike]


def _mark_lps(data) -> None:
    fd = data.GetFieldData()
    if fd.GetAbstractArray("SPACE") is not None:
        fd.RemoveArray("SPACE")
    arr = vtk.vtkStringArray()
    arr.SetName("SPACE")
    arr.InsertNextValue("LPS")
    fd.AddArray(arr)


def write_mesh(data, path: PathLike, binary: bool = True) -> Path:
    """Write polydata or an unstructured grid to .vtp/.vtu/.vtk/.stl atomically, tagged LPS."""
    path = Path(path)
    ext = path.suffix.lower()
    copy = data.NewInstance()
    copy.ShallowCopy(data)
    copy.SetFieldData(vtk.vtkFieldData())
    copy.GetFieldData().ShallowCopy(data.GetFieldData())
    _mark_lps(copy)
    if ext == ".vtp":
        writer = vtk.vtkXMLPolyDataWriter()
    elif ext == ".vtu":
        writer = vtk.vtkXMLUnstructuredGridWriter()
    elif ext == ".vtk":
        writer = vtk.vtkPolyDataWriter() if copy.IsA("vtkPolyData") else vtk.vtkUnstructuredGridWriter()
        writer.SetFileVersion(42)
        writer.SetHeader("BrainMesh output. SPACE=LPS")
        writer.SetFileType(vtk.VTK_BINARY if binary else vtk.VTK_ASCII)
    elif ext == ".stl":
        tri = vtk.vtkTriangleFilter()
        tri.SetInputData(copy)
        tri.Update()
        copy = tri.GetOutput()
        writer = vtk.vtkSTLWriter()
        writer.SetHeader("BrainMesh output. SPACE=LPS")
        writer.SetFileType(vtk.VTK_BINARY if binary else vtk.VTK_ASCII)
    else:
        raise ValueError(f"{path}: unsupported mesh extension {ext!r}")
    if ext in (".vtp", ".vtu"):
        writer.SetCompressorTypeToZLib() if binary else writer.SetCompressorTypeToNone()
        writer.SetDataModeToAppended() if binary else writer.SetDataModeToAscii()
        writer.EncodeAppendedDataOff()
    writer.SetInputData(copy)
    with atomic_path(path) as tmp:
        writer.SetFileName(str(tmp))
        if not writer.Write():
            raise RuntimeError(f"{path}: VTK writer failed")
    return path


def read_mesh(path: PathLike, what: str = "mesh"):
    """Read .vtp/.vtu/.vtk/.stl; raise InputError when it is missing or unreadable.

    Returns the dataset in LPS (files tagged RAS are converted).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what}: {p}: no such file")
    ext = p.suffix.lower()
    readers = {".vtp": vtk.vtkXMLPolyDataReader, ".vtu": vtk.vtkXMLUnstructuredGridReader,
               ".stl": vtk.vtkSTLReader}
    if ext == ".vtk":
        reader = vtk.vtkGenericDataObjectReader()
    elif ext in readers:
        reader = readers[ext]()
    else:
        raise InputError(f"{what}: {p}: unsupported mesh format {ext!r} (use .vtp, .vtu, .vtk or .stl)")
    if hasattr(reader, "CanReadFile") and ext in (".vtp", ".vtu") and not reader.CanReadFile(str(p)):
        raise InputError(f"{what}: {p}: not a VTK {ext} file")
    reader.SetFileName(str(p))
    errors = vtk.vtkFileOutputWindow()  # keep VTK's complaints off the console
    errors.SetFileName(os.devnull)
    previous = vtk.vtkOutputWindow.GetInstance()
    vtk.vtkOutputWindow.SetInstance(errors)
    try:
        reader.Update()
    finally:
        vtk.vtkOutputWindow.SetInstance(previous)
    data = reader.GetOutput()
    if data is None or data.GetNumberOfPoints() == 0:
        raise InputError(f"{what}: {p}: holds no points (not a mesh, or empty)")
    space = _space_of(data, reader, ext)
    if space == "RAS":
        data = ras_lps_flip(data)
    return data


def _space_of(data, reader, ext: str) -> str:
    arr = data.GetFieldData().GetAbstractArray("SPACE")
    if arr is not None and arr.GetNumberOfValues():
        return str(arr.GetValue(0)).upper()
    header = ""
    if ext == ".vtk":
        header = reader.GetHeader() or ""
    if "SPACE=RAS" in header.upper():
        return "RAS"
    return "LPS"


def ras_lps_flip(data):
    """Negate x and y (RAS <-> LPS) of a dataset; returns a new dataset."""
    t = vtk.vtkTransform()
    t.Scale(-1, -1, 1)
    f = vtk.vtkTransformFilter()
    f.SetTransform(t)
    f.SetInputData(data)
    f.Update()
    return f.GetOutput()
