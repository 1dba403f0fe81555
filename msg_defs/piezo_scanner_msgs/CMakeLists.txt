cmake_minimum_required(VERSION 3.16)
project(piezo_scanner_msgs)

# Built by scripts/setup.sh with plain cmake straight into the venv prefix
# (AMENT_PREFIX_PATH=$VIRTUAL_ENV, -DCMAKE_INSTALL_PREFIX=$VIRTUAL_ENV).

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/DriveCommand.msg"
  "msg/Measurement.msg"
  "msg/ReferenceBlock.msg"
  "msg/ScannerStatus.msg"
  "srv/StepSimulation.srv"
  DEPENDENCIES builtin_interfaces
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
