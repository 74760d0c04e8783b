cmake_minimum_required(VERSION 3.16)
project(vdna_pr_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

# Find the package's own libraries (and the ROS libraries it linked) without LD_LIBRARY_PATH:
# the Python tools and tests then need only PYTHONPATH (test/conftest.py, scripts/env.sh).
set(CMAKE_INSTALL_RPATH "$ORIGIN;$ORIGIN/../../..")
set(CMAKE_INSTALL_RPATH_USE_LINK_PATH TRUE)

# The .msg files are also the single source of truth of the Python tools' bag reader
# (rosbags registers them from share/vdna_pr_msgs/msg or from this folder).
rosidl_generate_interfaces(${PROJECT_NAME}
  msg/Acceptance.msg
  msg/LoopClosure.msg
  msg/MatchingSummary.msg
  msg/PlaceCandidate.msg
  msg/PlaceCandidates.msg
  msg/Verification.msg
  msg/VerificationSettings.msg
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs
)

# The PyPI ros-jazzy wheels export their Python bindings' include directories as the wheel
# builder's paths (/opt/python/...), which CMake refuses; point every imported generator_py
# target at this interpreter's headers and numpy's instead. A ROS install from apt exports
# existing paths, and the loop then changes nothing.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
get_property(_imported DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(_target IN LISTS _imported)
  if(_target MATCHES "__rosidl_generator_py$")
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    set(_missing FALSE)
    foreach(_dir IN LISTS _dirs)
      if(NOT EXISTS "${_dir}")
        set(_missing TRUE)
      endif()
    endforeach()
    if(_missing)
      set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES
        "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
    endif()
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
