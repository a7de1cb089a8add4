"""ament_python package timo_bringup; also pip-installable (see the top-level Makefile)."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'timo_bringup'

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
        "Bringup of the Timoshenko manipulator twin: the paper's scenario parameters, the "
        'launch file and the bringup without ros2 launch.'
    ),
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            # lib/timo_bringup/twin_container: `ros2 run timo_bringup twin_container`
            'twin_container = timo_bringup.container:main',
        ],
    },
)
