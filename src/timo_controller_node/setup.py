"""ament_python package timo_controller_node; also pip-installable (see the top-level Makefile)."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'timo_controller_node'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        # The ament index marker: ament_index_python finds the package through it.
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='Timoshenko twin maintainers',
    maintainer_email='timo@example.com',
    description=(
        'Boundary robust adaptive controller node of the Timoshenko manipulator twin '
        '(paper eqs. 8-27): a ROS-free core behind a thin rclpy shell.'
    ),
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            # Installs to lib/timo_controller_node/controller_node (setup.cfg script_dir),
            # where `ros2 run` looks for it.
            'controller_node = timo_controller_node.controller_node:main',
        ],
        # Controllers by short name (timo_controller_node.plugins.load_controller): any
        # installed distribution can add its own to this group (lqg: timo_offline's).
        'timo.controllers': [
            'paper = timo_controller_node.plugins:PaperController',
            'zero = timo_controller_node.core.baselines:Zero',
            'pd = timo_controller_node.core.baselines:HubPD',
            'pd_boundary = timo_controller_node.core.baselines:PDBoundary',
        ],
    },
)
