cmake_minimum_required(VERSION 3.16.3...3.19.7 FATAL_ERROR)

project(BrainMesh)

#-----------------------------------------------------------------------------
# Extension meta-information
# The repository address below is used by every URL of the extension (also in BrainMesh.json
# and the modules' help text); Testing/test_slicer_module_static.py checks they agree.
set(EXTENSION_HOMEPAGE "https://github.com/brainmesh/BrainMesh")
set(EXTENSION_CATEGORY "Segmentation")
set(EXTENSION_CONTRIBUTORS "BrainMesh contributors")
set(EXTENSION_DESCRIPTION "Subject-specific computational meshes of the whole head from MRI (T1, T2, TOF-MRA, MRV): scalp, skull, CSF and ventricles, grey and white matter, arteries and veins; vessel centerlines with radii, structured hexahedral vessel meshes, Poiseuille network flow and dye transport, biometrics. After Hsu et al., Technologies 2015, 3(2):126, doi:10.3390/technologies3020126.")
set(EXTENSION_ICONURL "https://raw.githubusercontent.com/brainmesh/BrainMesh/main/Resources/Icons/BrainMesh.png")
set(EXTENSION_SCREENSHOTURLS "https://raw.githubusercontent.com/brainmesh/BrainMesh/main/Resources/Screenshots/BrainMesh_seg3d_head_cutaway.png https://raw.githubusercontent.com/brainmesh/BrainMesh/main/Resources/Screenshots/BrainMesh_phantom.png")
set(EXTENSION_DEPENDS "SlicerVMTK") # Specified as a list or "NA" if no dependencies

#-----------------------------------------------------------------------------
# Extension dependencies
find_package(Slicer REQUIRED)
include(${Slicer_USE_FILE})

#-----------------------------------------------------------------------------
# Extension modules
add_subdirectory(BrainMeshModule)
add_subdirectory(VesselModule)
## NEXT_MODULE

#-----------------------------------------------------------------------------
# Shared resources the cores read at run time: they look for them in
# <folder of BrainMeshLib>/../../Resources, so they go next to qt-scripted-modules/
# (build tree and install tree alike). Testing/test_slicer_module_static.py checks that
# every file of Resources/ outside Icons/ and Screenshots/ is listed here.
set(BRAINMESH_SHARED_RESOURCES
  Resources/BrainMeshColors.ctbl
  Resources/BrainMeshTerminology.json
  Resources/biometrics_reference.tsv
  Resources/slicer-requirements.txt
  Resources/slicer-requirements-nodeps.txt
  Resources/surface_reference.tsv
  )
foreach(resource ${BRAINMESH_SHARED_RESOURCES})
  configure_file(${resource} ${CMAKE_BINARY_DIR}/${Slicer_QTSCRIPTEDMODULES_LIB_DIR}/../${resource} COPYONLY)
endforeach()
install(FILES ${BRAINMESH_SHARED_RESOURCES}
  DESTINATION ${Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR}/../Resources
  COMPONENT RuntimeLibraries
  )
# the report's viewer bundle, a build product of scripts/viewer_bundle.sh (npm): shipped when it was built
install(DIRECTORY Resources/viewer OPTIONAL
  DESTINATION ${Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR}/../Resources
  COMPONENT RuntimeLibraries
  )

#-----------------------------------------------------------------------------
include(${Slicer_EXTENSION_GENERATE_CONFIG})
include(${Slicer_EXTENSION_CPACK})
