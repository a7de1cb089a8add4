"""ament_python package timo_gym; also pip-installable (see the top-level Makefile)."""

from setuptools import find_packages, setup

package_name = 'timo_gym'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        # The ament index marker: ament_index_python finds the package through it.
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='Timoshenko twin maintainers',
    maintainer_email='timo@example.com',
    description='The twin as a Gymnasium environment, and a trained policy as a controller.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [],
        # no 'gymnasium.envs' entry point: Gymnasium 1.x no longer loads that group;
        # gymnasium.make('timo_gym:timo/FlexibleArm-v0') imports timo_gym, which registers
        'timo.controllers': ['policy = timo_gym.policy:PolicyController'],
    },
)
