cmake_minimum_required(VERSION 3.16)
project(wing_inspection_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

# The .msg files are the repository's top-level msg/ folder (one source of truth
# for rclpy and for the rosbags typestore); "<abs base>:<relative>" form.
get_filename_component(WI_REPO "${CMAKE_CURRENT_SOURCE_DIR}/../.." ABSOLUTE)
rosidl_generate_interfaces(${PROJECT_NAME}
  "${WI_REPO}:msg/Features.msg"
  "${WI_REPO}:msg/Matches.msg"
  "${WI_REPO}:msg/DamageFinding.msg"
  "${WI_REPO}:msg/InspectionReport.msg"
  DEPENDENCIES std_msgs geometry_msgs builtin_interfaces
)
ament_export_dependencies(rosidl_default_runtime)
ament_package()
