#-----------------------------------------------------------------------------
set(MODULE_NAME BrainMeshModule)

#-----------------------------------------------------------------------------
# Every .py of the module and of the core package (BrainMeshLib, with its Slicer side in
# BrainMeshLib/slicer), and every file under Resources/:
# Testing/test_slicer_module_static.py fails when a file is missing from these lists.
set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  BrainMeshLib/__init__.py
  BrainMeshLib/cli.py
  BrainMeshLib/core/__init__.py
  BrainMeshLib/core/atomic.py
  BrainMeshLib/core/errors.py
  BrainMeshLib/core/labels.py
  BrainMeshLib/core/masks.py
  BrainMeshLib/core/parallel.py
  BrainMeshLib/core/progress.py
  BrainMeshLib/core/run_paths.py
  BrainMeshLib/flow/__init__.py
  BrainMeshLib/flow/dye.py
  BrainMeshLib/flow/network.py
  BrainMeshLib/hexmesh/__init__.py
  BrainMeshLib/hexmesh/bezier.py
  BrainMeshLib/hexmesh/builder.py
  BrainMeshLib/hexmesh/junctions.py
  BrainMeshLib/hexmesh/quality.py
  BrainMeshLib/hexmesh/templates.py
  BrainMeshLib/io/__init__.py
  BrainMeshLib/io/dicom.py
  BrainMeshLib/io/freesurfer.py
  BrainMeshLib/io/headgate.py
  BrainMeshLib/io/imageio.py
  BrainMeshLib/io/markups.py
  BrainMeshLib/io/segio.py
  BrainMeshLib/io/tables.py
  BrainMeshLib/io/vtkio.py
  BrainMeshLib/phantom/__init__.py
  BrainMeshLib/phantom/anatomy.py
  BrainMeshLib/phantom/bids.py
  BrainMeshLib/phantom/ct.py
  BrainMeshLib/phantom/mri.py
  BrainMeshLib/phantom/spine.py
  BrainMeshLib/phantom/vessels.py
  BrainMeshLib/phantom/writer.py
  BrainMeshLib/registration/__init__.py
  BrainMeshLib/registration/atlas.py
  BrainMeshLib/registration/rigid.py
  BrainMeshLib/registration/stitching.py
  BrainMeshLib/segmentation/__init__.py
  BrainMeshLib/segmentation/bias.py
  BrainMeshLib/segmentation/brain.py
  BrainMeshLib/segmentation/compartments.py
  BrainMeshLib/segmentation/csf.py
  BrainMeshLib/segmentation/learned_brain.py
  BrainMeshLib/segmentation/skull_scalp.py
  BrainMeshLib/segmentation/spine.py
  BrainMeshLib/segmentation/sulcal_seam.py
  BrainMeshLib/segmentation/tissues.py
  BrainMeshLib/segmentation/ventricles.py
  BrainMeshLib/slicer/__init__.py
  BrainMeshLib/slicer/background.py
  BrainMeshLib/slicer/controls.py
  BrainMeshLib/slicer/install.py
  BrainMeshLib/slicer/mrml.py
  BrainMeshLib/slicer/nodes.py
  BrainMeshLib/slicer/scalars.py
  BrainMeshLib/slicer/scene.py
  BrainMeshLib/slicer/sequences.py
  BrainMeshLib/surfaces/__init__.py
  BrainMeshLib/surfaces/arrays.py
  BrainMeshLib/surfaces/cache.py
  BrainMeshLib/surfaces/checks.py
  BrainMeshLib/surfaces/contouring.py
  BrainMeshLib/surfaces/distances.py
  BrainMeshLib/surfaces/extraction.py
  BrainMeshLib/surfaces/fields.py
  BrainMeshLib/surfaces/kernels.py
  BrainMeshLib/surfaces/metrics.py
  BrainMeshLib/surfaces/pieces.py
  BrainMeshLib/surfaces/polish.py
  BrainMeshLib/surfaces/remeshing.py
  BrainMeshLib/surfaces/settling.py
  BrainMeshLib/surfaces/tree.py
  BrainMeshLib/vessels/__init__.py
  BrainMeshLib/vessels/anatomy.py
  BrainMeshLib/vessels/branches.py
  BrainMeshLib/vessels/centerline_recovery.py
  BrainMeshLib/vessels/centerlines.py
  BrainMeshLib/vessels/connectivity.py
  BrainMeshLib/vessels/graph.py
  BrainMeshLib/vessels/seeds.py
  BrainMeshLib/vessels/segmentation.py
  BrainMeshLib/vessels/sinuses.py
  BrainMeshLib/vessels/surfaces.py
  BrainMeshLib/vessels/vesselness.py
  BrainMeshLib/vessels/vmtk_shim.py
  BrainMeshLib/volume_mesh/__init__.py
  BrainMeshLib/volume_mesh/exports.py
  BrainMeshLib/volume_mesh/grids.py
  BrainMeshLib/volume_mesh/quality.py
  BrainMeshLib/volume_mesh/tetrahedra.py
  BrainMeshLib/workflow/__init__.py
  BrainMeshLib/workflow/bids_layout.py
  BrainMeshLib/workflow/biometrics.py
  BrainMeshLib/workflow/cache.py
  BrainMeshLib/workflow/cohort.py
  BrainMeshLib/workflow/group.py
  BrainMeshLib/workflow/lock.py
  BrainMeshLib/workflow/participant.py
  BrainMeshLib/workflow/pipeline.py
  BrainMeshLib/workflow/report.py
  BrainMeshLib/workflow/spine.py
  BrainMeshLib/workflow/vessel_stage.py
  BrainMeshLib/workflow/viewer.py
  )

set(MODULE_PYTHON_RESOURCES
  Resources/Icons/BrainMeshModule.png
  Resources/UI/BrainMeshModule.ui
  )

#-----------------------------------------------------------------------------
slicerMacroBuildScriptedModule(
  NAME ${MODULE_NAME}
  SCRIPTS ${MODULE_PYTHON_SCRIPTS}
  RESOURCES ${MODULE_PYTHON_RESOURCES}
  WITH_GENERIC_TESTS
  )

#-----------------------------------------------------------------------------
if(BUILD_TESTING)

  # Register the unittest subclass in the main script as a ctest.
  # Note that the test will also be available at runtime.
  slicer_add_python_unittest(SCRIPT ${MODULE_NAME}.py)

  # Additional build-time testing
  add_subdirectory(Testing)
endif()
