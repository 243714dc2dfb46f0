cmake_minimum_required(VERSION 3.16.3...3.19.7 FATAL_ERROR)

project(CatheterRLPlanner)

#-----------------------------------------------------------------------------
# Extension meta-information
set(EXTENSION_HOMEPAGE "https://github.com/CatheterRLPlanner/CatheterRLPlanner")
set(EXTENSION_CATEGORY "IGT")
set(EXTENSION_CONTRIBUTORS "CatheterRLPlanner developers")
set(EXTENSION_DESCRIPTION "Curvilinear steerable-catheter trajectory planning for keyhole neurosurgery: GA3C reinforcement learning (Segato et al., ICRA 2020) with A* and RRT* baselines, on occupancy grids built from T1, ToF angiography and corticospinal tracts.")
set(EXTENSION_ICONURL "https://raw.githubusercontent.com/CatheterRLPlanner/CatheterRLPlanner/main/CatheterRLPlanner/Resources/Icons/CatheterRLPlanner.png")
set(EXTENSION_SCREENSHOTURLS "https://raw.githubusercontent.com/CatheterRLPlanner/CatheterRLPlanner/main/Resources/Screenshots/CatheterRLPlanner-3D.png")
set(EXTENSION_DEPENDS "NA") # Specified as a list or "NA" if no dependencies

#-----------------------------------------------------------------------------
# Extension dependencies
find_package(Slicer REQUIRED)
include(${Slicer_USE_FILE})

#-----------------------------------------------------------------------------
# Extension modules
add_subdirectory(CatheterRLPlanner)
## NEXT_MODULE

#-----------------------------------------------------------------------------
include(${Slicer_EXTENSION_GENERATE_CONFIG})
include(${Slicer_EXTENSION_CPACK})
