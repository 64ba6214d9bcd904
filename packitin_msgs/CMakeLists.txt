cmake_minimum_required(VERSION 3.8)
project(packitin_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

# The ROS 2 pip wheels export *__rosidl_generator_py targets whose include directories point at
# the machine the wheels were built on (/opt/python/...). CMake rejects imported targets with
# missing include paths, so point those entries at this interpreter's Python and NumPy headers.
# On a regular ROS 2 install every path exists and nothing is changed.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
function(packitin_fix_wheel_include_dirs)
  foreach(pkg builtin_interfaces std_msgs geometry_msgs service_msgs action_msgs
              unique_identifier_msgs type_description_interfaces)
    set(target "${pkg}::${pkg}__rosidl_generator_py")
    if(NOT TARGET ${target})
      continue()
    endif()
    get_target_property(dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT dirs)
      continue()
    endif()
    set(fixed "")
    foreach(dir ${dirs})
      if(EXISTS "${dir}" OR dir MATCHES "^\\$<")
        list(APPEND fixed "${dir}")
      elseif(dir MATCHES "numpy")
        list(APPEND fixed "${Python3_NumPy_INCLUDE_DIRS}")
      else()
        list(APPEND fixed "${Python3_INCLUDE_DIRS}")
      endif()
    endforeach()
    list(REMOVE_DUPLICATES fixed)
    set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${fixed}")
  endforeach()
endfunction()

set(msg_files
  "msg/MocapBody.msg"
  "msg/MocapFrame.msg"
  "msg/ObjectState.msg"
  "msg/ObjectStateArray.msg"
  "msg/ObjectDescription.msg"
  "msg/SceneDescription.msg"
  "msg/PumpState.msg"
  "msg/TaskStatus.msg"
  "msg/MpcDiagnostics.msg"
  "msg/RobotStatus.msg"
  "msg/InsertionPath.msg"
)
set(srv_files
  "srv/PlanPlacement.srv"
  "srv/SetPump.srv"
  "srv/ResetScene.srv"
  "srv/StepSimulation.srv"
  "srv/SetSpeedFactor.srv"
  "srv/RenderImage.srv"
)
set(action_files
  "action/PackObject.action"
)

rosidl_generate_interfaces(${PROJECT_NAME}
  ${msg_files}
  ${srv_files}
  ${action_files}
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs
)

packitin_fix_wheel_include_dirs()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
