"""Install script of the ament_python package piezo_scanner.

Two ways it is used:
  * `pip install -e .` (scripts/setup.sh): editable install into .venv; the
    console scripts land in .venv/bin (piezo-scanner and every node executable).
  * `colcon build --packages-select piezo_scanner`: the ROS layout under
    install/piezo_scanner/ (ament index marker, share/piezo_scanner/package.xml,
    share/piezo_scanner/config/: parameter files, Fast DDS profiles, the Foxglove layout;
    lib/piezo_scanner/<exe> for `ros2 run`).
"""

import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'piezo_scanner'

# ---------------------------------------------------------------------------
# NODE_EXECUTABLES: the ROS 2 node executables, as console_scripts entries
# 'name = module:function', for example
#     'plant_emulator = piezo_scanner.ros.entry:plant_emulator',
# (ros/entry.py: the stop signals' defaults set before the node's module is imported)
# Add new nodes here. Keep it a plain literal list of strings:
# test/test_package_layout.py reads it with ast.literal_eval (without running
# setup()) and checks that colcon installs lib/piezo_scanner/<name> for each.
# After a change, `bash scripts/setup.sh` reinstalls (setup.py is in its stamp)
# and .venv/bin/<name> appears.
NODE_EXECUTABLES = [
    'plant_emulator = piezo_scanner.ros.entry:plant_emulator',
    'pvpf_controller = piezo_scanner.ros.entry:pvpf_controller',
    'raster_generator = piezo_scanner.ros.entry:raster_generator',
    'recorder = piezo_scanner.ros.entry:recorder',
    'replay = piezo_scanner.ros.entry:replay',
    'live_view = piezo_scanner.ros.entry:live_view',
]
# ---------------------------------------------------------------------------

CONSOLE_SCRIPTS = [
    'piezo-scanner = piezo_scanner.app.cli:main',
] + NODE_EXECUTABLES

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'benchmarks', 'benchmarks.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        (
            'share/' + package_name + '/config',
            sorted(
                glob(os.path.join('config', '*.yaml'))
                + glob(os.path.join('config', '*.xml'))
                + glob(os.path.join('config', '*.json'))
            ),
        ),
        ('share/' + package_name + '/launch', sorted(glob(os.path.join('launch', '*.launch.py')))),
    ],
    # Runtime dependencies are declared in package.xml (ROS) and pinned in
    # requirements.txt (venv); rclpy and the messages are not pip-installable
    # under their ROS names, so they are not listed here.
    install_requires=['setuptools'],
    maintainer='piezo_scanner maintainers',
    maintainer_email='piezo-scanner@example.com',
    description='Emulated piezoelectric tube scanner (AFM/STM) with PVPF damping control, raster '
    'generation and MCAP recording, on ROS 2 Jazzy.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': CONSOLE_SCRIPTS,
    },
)
