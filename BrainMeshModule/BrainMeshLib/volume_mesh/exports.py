"""Mesh exports for other tools: STL per surface, gmsh .msh, a colored whole head for VR.

- ``surfaces/<name>.stl``: each closed surface in LPS mm (3D printing, CAD, any mesher).
- ``head_mesh.msh``: the tetrahedral mesh in gmsh 2.2 format through meshio, the label as
  the physical (and geometrical) tag of each tetrahedron (FEniCS, SfePy, GetDP, SimNIBS).
- ``head.obj`` + ``head.mtl`` and ``head.gltf``: every surface with its docs/DESIGN.md color, from
  VTK's exporters. OBJ keeps LPS mm; glTF follows its own convention (metres, +Y up, +Z
  to the front), so the head stands upright in a VR viewer: glTF (x, y, z) = 0.001 * (L, S, A).

References
----------
Schlomer N et al. meshio: tools for mesh files. Zenodo. doi:10.5281/zenodo.1173115
Khronos Group. glTF 2.0 specification (coordinate system and units), 2021.
"""

import os
import tempfile
from pathlib import Path
from typing import Dict, Union

import numpy as np
import vtk

from BrainMeshLib.core import labels as L
from BrainMeshLib.core.atomic import atomic_path
from BrainMeshLib.volume_mesh.grids import grid_arrays
from BrainMeshLib.io.vtkio import write_mesh

PathLike = Union[str, os.PathLike]

#: 4x4 from LPS mm to glTF (metres; x = left, y = superior, z = anterior)
LPS_TO_GLTF = np.array([[0.001, 0, 0, 0], [0, 0, 0.001, 0], [0, -0.001, 0, 0], [0, 0, 0, 1]])


def write_stl_surfaces(surfaces: Dict[str, vtk.vtkPolyData], folder: PathLike) -> Dict[str, Path]:
    """Write ``folder/<name>.stl`` (binary, LPS mm) for every surface; return the paths."""
    folder = Path(folder)
    return {name: write_mesh(poly, folder / f"{name}.stl") for name, poly in surfaces.items()}


def write_msh(grid: vtk.vtkUnstructuredGrid, path: PathLike) -> Path:
    """Write the tetrahedral mesh as gmsh 2.2 (.msh, binary) with the label as physical tag."""
    import meshio
    nodes, elems, lab = grid_arrays(grid)
    mesh = meshio.Mesh(nodes, [("tetra", elems.astype(np.int64))],
                       cell_data={"gmsh:physical": [lab.astype(np.int32)],
                                  "gmsh:geometrical": [lab.astype(np.int32)]})
    path = Path(path)
    with atomic_path(path) as tmp:
        meshio.write(str(tmp), mesh, file_format="gmsh22", binary=True)
    return path


def _scene(surfaces: Dict[str, vtk.vtkPolyData], matrix=None):
    renderer = vtk.vtkRenderer()
    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.AddRenderer(renderer)
    for name, poly in surfaces.items():
        mapper = vtk.vtkPolyDataMapper()
        if matrix is not None:
            t = vtk.vtkTransform()
            t.SetMatrix(matrix.ravel().tolist())
            f = vtk.vtkTransformPolyDataFilter()
            f.SetTransform(t)
            f.SetInputData(poly)
            f.Update()
            data = f.GetOutput()
        else:
            data = poly
        mapper.SetInputData(data)
        mapper.ScalarVisibilityOff()
        actor = vtk.vtkActor()
        actor.SetMapper(mapper)
        label = L.BY_NAME.get(name)
        actor.GetProperty().SetColor(*(label.color_float if label else (0.8, 0.8, 0.8)))
        actor.SetObjectName(name) if hasattr(actor, "SetObjectName") else None
        renderer.AddActor(actor)
    return window


def write_obj(surfaces: Dict[str, vtk.vtkPolyData], path: PathLike) -> Path:
    """Write ``head.obj`` + ``head.mtl`` (one colored material per surface, LPS mm)."""
    path = Path(path)
    window = _scene(surfaces)
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        prefix = Path(tmp) / path.stem
        exp = vtk.vtkOBJExporter()
        exp.SetRenderWindow(window)
        exp.SetFilePrefix(str(prefix))
        exp.Write()
        os.replace(f"{prefix}.mtl", path.with_suffix(".mtl"))
        os.replace(f"{prefix}.obj", path)
    return path


def write_gltf(surfaces: Dict[str, vtk.vtkPolyData], path: PathLike) -> Path:
    """Write the colored head as glTF (.gltf, data inline: metres, +Y superior, +Z anterior)."""
    path = Path(path)
    window = _scene(surfaces, LPS_TO_GLTF)
    with atomic_path(path) as tmp:
        exp = vtk.vtkGLTFExporter()
        exp.SetRenderWindow(window)
        exp.InlineDataOn()
        exp.SaveNormalOn()
        exp.SetFileName(str(tmp))
        exp.Write()
        if not Path(tmp).exists():
            raise RuntimeError(f"{path}: the glTF exporter wrote nothing")
    return path


def write_exports(surfaces: Dict[str, vtk.vtkPolyData], grid, out_dir: PathLike) -> Dict[str, Path]:
    """All exports in *out_dir*: surfaces/<name>.stl, head_mesh.msh, head.obj/.mtl, head.gltf."""
    out_dir = Path(out_dir)
    paths = {f"{k}.stl": p for k, p in write_stl_surfaces(surfaces, out_dir / "surfaces").items()}
    if grid is not None:
        paths["head_mesh.msh"] = write_msh(grid, out_dir / "head_mesh.msh")
    paths["head.obj"] = write_obj(surfaces, out_dir / "head.obj")
    paths["head.gltf"] = write_gltf(surfaces, out_dir / "head.gltf")
    return paths
