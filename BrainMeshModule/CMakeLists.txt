#-----------------------------------------------------------------------------
set(MODULE_NAME BrainMeshModule)

#-----------------------------------------------------------------------------
# Every .py of the module, of its core package and of the Slicer side both modules share
# (BrainMeshSlicer), and every file under Resources/:
# Testing/test_slicer_module_static.py fails when a file is missing from these lists.
set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  BrainMeshLib/__init__.py
  BrainMeshLib/atlas.py
  BrainMeshLib/atomic.py
  BrainMeshLib/bias.py
  BrainMeshLib/biometrics.py
  BrainMeshLib/brain.py
  BrainMeshLib/cache.py
  BrainMeshLib/cli.py
  BrainMeshLib/compartments.py
  BrainMeshLib/csf.py
  BrainMeshLib/errors.py
  BrainMeshLib/exports.py
  BrainMeshLib/freesurfer.py
  BrainMeshLib/headgate.py
  BrainMeshLib/imageio.py
  BrainMeshLib/labels.py
  BrainMeshLib/learned_brain.py
  BrainMeshLib/markups.py
  BrainMeshLib/masks.py
  BrainMeshLib/kernels.py
  BrainMeshLib/mesh_quality.py
  BrainMeshLib/mrml.py
  BrainMeshLib/parallel.py
  BrainMeshLib/phantom.py
  BrainMeshLib/phantom_anatomy.py
  BrainMeshLib/phantom_mri.py
  BrainMeshLib/phantom_vessels.py
  BrainMeshLib/pipeline.py
  BrainMeshLib/progress.py
  BrainMeshLib/registration.py
  BrainMeshLib/report.py
  BrainMeshLib/segio.py
  BrainMeshLib/separation.py
  BrainMeshLib/skull_scalp.py
  BrainMeshLib/stitching.py
  BrainMeshLib/surface_checks.py
  BrainMeshLib/surface_metrics.py
  BrainMeshLib/surface_polish.py
  BrainMeshLib/surfaces.py
  BrainMeshLib/tables.py
  BrainMeshLib/tissues.py
  BrainMeshLib/ventricles.py
  BrainMeshLib/volume_mesh.py
  BrainMeshLib/vtkio.py
  BrainMeshSlicer/__init__.py
  BrainMeshSlicer/background.py
  BrainMeshSlicer/controls.py
  BrainMeshSlicer/install.py
  BrainMeshSlicer/scene.py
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
