#-----------------------------------------------------------------------------
set(MODULE_NAME VesselModule)

#-----------------------------------------------------------------------------
# Every .py of the module and of its core package, and every file under Resources/:
# Testing/test_slicer_module_static.py fails when a file is missing from these lists.
set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  VesselLib/__init__.py
  VesselLib/bezier.py
  VesselLib/branches.py
  VesselLib/centerline_recovery.py
  VesselLib/centerlines.py
  VesselLib/dye.py
  VesselLib/flow.py
  VesselLib/graph.py
  VesselLib/hex_quality.py
  VesselLib/hexmesh.py
  VesselLib/pipeline.py
  VesselLib/seeds.py
  VesselLib/sinuses.py
  VesselLib/vessel_segmentation.py
  VesselLib/vessel_surfaces.py
  VesselLib/vesselness.py
  VesselLib/vmtk_shim.py
  )

set(MODULE_PYTHON_RESOURCES
  Resources/Icons/VesselModule.png
  Resources/UI/VesselModule.ui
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
