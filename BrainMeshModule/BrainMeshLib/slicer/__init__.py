"""The Slicer side both BrainMesh modules share (BrainMeshModule and VesselModule import it).

- :mod:`.background`: long work as ``brainmesh`` commands in a child process (its own process
  group: Cancel ends the whole tree), polled without waiting.
- :mod:`.install`: the one install step, from Resources/slicer-requirements.txt, with Slicer's
  numpy, scipy, vtk and SimpleITK held at their versions.
- :mod:`.scene`: result files to nodes in one subject-hierarchy folder, and the results shown
  (slice views, 3D surface, cameras); MRML only, so it runs headless on slicer-core.
- :mod:`.controls`: the widgets' run controls (Qt; imported by the module widgets only).

Nothing here is imported by the computing layers below it; only the standard library,
vtk and Slicer's own modules are imported at load time, so Slicer starts without the
packages the install step brings.
"""
