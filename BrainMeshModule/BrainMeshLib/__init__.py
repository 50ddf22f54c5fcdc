"""BrainMesh core: registration, compartments, surfaces and meshes of the whole head.

Plain functions over SimpleITK images, numpy arrays and vtkPolyData, one subpackage per domain;
dependencies run one way (Testing/test_architecture.py holds the order):
core < io < registration < segmentation < surfaces < volume_mesh < vessels < flow < hexmesh
< phantom < slicer < workflow < cli. Nothing here imports ``slicer`` except :mod:`BrainMeshLib.slicer`,
which does so lazily. The contract (labels, run-folder layout, command line, tables) is docs/DESIGN.md.
"""
from pathlib import Path

__version__ = "0.2.1"

#: the extension's shared Resources/ folder (reference tables, colours, install lists): in a source tree
#: the repository's; inside Slicer the copy CMakeLists.txt installs next to the scripted modules
RESOURCES = Path(__file__).resolve().parents[2] / "Resources"
