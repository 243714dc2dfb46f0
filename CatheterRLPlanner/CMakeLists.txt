#-----------------------------------------------------------------------------
set(MODULE_NAME CatheterRLPlanner)

#-----------------------------------------------------------------------------
# Every file of the pure-Python core library, and the scene writer beside it, is installed beside the
# module script.
set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  CatheterRLPlannerLib/__init__.py
  CatheterRLPlannerLib/accessibility.py
  CatheterRLPlannerLib/anatomy/__init__.py
  CatheterRLPlannerLib/anatomy/build.py
  CatheterRLPlannerLib/anatomy/cohort.py
  CatheterRLPlannerLib/anatomy/geometry.py
  CatheterRLPlannerLib/anatomy/grid.py
  CatheterRLPlannerLib/anatomy/grid_io.py
  CatheterRLPlannerLib/anatomy/midline.py
  CatheterRLPlannerLib/anatomy/rasterize.py
  CatheterRLPlannerLib/anatomy/readers.py
  CatheterRLPlannerLib/anatomy/regions.py
  CatheterRLPlannerLib/anatomy/segmentation.py
  CatheterRLPlannerLib/anatomy/structures.py
  CatheterRLPlannerLib/anatomy/synthetic.py
  CatheterRLPlannerLib/cli/__init__.py
  CatheterRLPlannerLib/cli/__main__.py
  CatheterRLPlannerLib/cli/access.py
  CatheterRLPlannerLib/cli/cohort.py
  CatheterRLPlannerLib/cli/common.py
  CatheterRLPlannerLib/cli/demo.py
  CatheterRLPlannerLib/cli/evaluate.py
  CatheterRLPlannerLib/cli/grid.py
  CatheterRLPlannerLib/cli/info.py
  CatheterRLPlannerLib/cli/plan.py
  CatheterRLPlannerLib/cli/train.py
  CatheterRLPlannerLib/cluster.py
  CatheterRLPlannerLib/demo.py
  CatheterRLPlannerLib/device.py
  CatheterRLPlannerLib/errors.py
  CatheterRLPlannerLib/evaluation/__init__.py
  CatheterRLPlannerLib/evaluation/nogo.py
  CatheterRLPlannerLib/evaluation/protocol.py
  CatheterRLPlannerLib/io_utils.py
  CatheterRLPlannerLib/markups.py
  CatheterRLPlannerLib/model/__init__.py
  CatheterRLPlannerLib/model/config.py
  CatheterRLPlannerLib/model/model_io.py
  CatheterRLPlannerLib/model/network.py
  CatheterRLPlannerLib/options.py
  CatheterRLPlannerLib/planning/__init__.py
  CatheterRLPlannerLib/planning/access.py
  CatheterRLPlannerLib/planning/arcs.py
  CatheterRLPlannerLib/planning/astar.py
  CatheterRLPlannerLib/planning/contract.py
  CatheterRLPlannerLib/planning/ga3c_cells.py
  CatheterRLPlannerLib/planning/ga3c_connections.py
  CatheterRLPlannerLib/planning/ga3c_insertions.py
  CatheterRLPlannerLib/planning/ga3c_planner.py
  CatheterRLPlannerLib/planning/ga3c_policy.py
  CatheterRLPlannerLib/planning/ga3c_ramped.py
  CatheterRLPlannerLib/planning/ga3c_ranking.py
  CatheterRLPlannerLib/planning/ga3c_steering.py
  CatheterRLPlannerLib/planning/heap.py
  CatheterRLPlannerLib/planning/lattice.py
  CatheterRLPlannerLib/planning/lattice_keys.py
  CatheterRLPlannerLib/planning/measure.py
  CatheterRLPlannerLib/planning/pairs.py
  CatheterRLPlannerLib/planning/ramped_lattice.py
  CatheterRLPlannerLib/planning/registry.py
  CatheterRLPlannerLib/planning/rrtstar.py
  CatheterRLPlannerLib/prepared.py
  CatheterRLPlannerLib/render.py
  CatheterRLPlannerLib/resources.py
  CatheterRLPlannerLib/rl/__init__.py
  CatheterRLPlannerLib/rl/env_base.py
  CatheterRLPlannerLib/rl/environments.py
  CatheterRLPlannerLib/rl/grid_env.py
  CatheterRLPlannerLib/rl/gym_env.py
  CatheterRLPlannerLib/rl/ramped_env.py
  CatheterRLPlannerLib/rl/steer_env.py
  CatheterRLPlannerLib/space/__init__.py
  CatheterRLPlannerLib/space/curves.py
  CatheterRLPlannerLib/space/gridgraph.py
  CatheterRLPlannerLib/space/polyline.py
  CatheterRLPlannerLib/space/ramps.py
  CatheterRLPlannerLib/space/validity.py
  CatheterRLPlannerLib/steering.py
  CatheterRLPlannerLib/style.py
  CatheterRLPlannerLib/threads.py
  CatheterRLPlannerLib/training/__init__.py
  CatheterRLPlannerLib/training/agent.py
  CatheterRLPlannerLib/training/config.py
  CatheterRLPlannerLib/training/ga3c.py
  CatheterRLPlannerLib/training/maps.py
  CatheterRLPlannerLib/training/predictor.py
  CatheterRLPlannerLib/training/progress.py
  CatheterRLPlannerLib/training/ray_agents.py
  CatheterRLPlannerLib/training/trainer.py
  CatheterRLPlannerLib/trajectory.py
  CatheterRLPlannerMRML/__init__.py
  )

set(MODULE_PYTHON_RESOURCES
  Resources/Icons/${MODULE_NAME}.png
  Resources/UI/${MODULE_NAME}.ui
  Resources/requirements.txt
  )

#-----------------------------------------------------------------------------
slicerMacroBuildScriptedModule(
  NAME ${MODULE_NAME}
  SCRIPTS ${MODULE_PYTHON_SCRIPTS}
  RESOURCES ${MODULE_PYTHON_RESOURCES}
  WITH_GENERIC_TESTS
  )

#-----------------------------------------------------------------------------
# The shipped sample patient and GA3C models (the extension's top-level Resources/) go beside the
# module's own Resources/, where CatheterRLPlannerLib.resources looks for them.
set(CatheterRLPlanner_SHARED_RESOURCES
  ${CMAKE_CURRENT_SOURCE_DIR}/../Resources/SampleData
  ${CMAKE_CURRENT_SOURCE_DIR}/../Resources/Models
  ${CMAKE_CURRENT_SOURCE_DIR}/../Resources/Devices
  )
file(COPY ${CatheterRLPlanner_SHARED_RESOURCES}
  DESTINATION ${CMAKE_BINARY_DIR}/${Slicer_QTSCRIPTEDMODULES_LIB_DIR}/Resources)
install(DIRECTORY ${CatheterRLPlanner_SHARED_RESOURCES}
  DESTINATION ${Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR}/Resources COMPONENT RuntimeLibraries)

#-----------------------------------------------------------------------------
if(BUILD_TESTING)

  # Register the unittest subclass in the main script as a ctest.
  # Note that the test will also be available at runtime.
  slicer_add_python_unittest(SCRIPT ${MODULE_NAME}.py)

endif()
