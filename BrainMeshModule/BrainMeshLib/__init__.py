"""BrainMesh core: registration, compartments, surfaces and meshes of the whole head.

Plain functions over SimpleITK images, numpy arrays and vtkPolyData. Nothing here imports
``slicer`` except :mod:`BrainMeshLib.mrml`, which does so lazily.
"""

__version__ = "0.2.1"
