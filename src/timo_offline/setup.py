"""ament_python package timo_offline; also pip-installable (see the top-level Makefile)."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'timo_offline'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        # The ament index marker: ament_index_python finds the package through it.
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        # example sweep files (timo sweep)
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='Timoshenko twin maintainers',
    maintainer_email='timo@example.com',
    description='Offline runs of the Timoshenko twin: scenarios, the one-process loops, sweeps.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [],
        # the LQG baseline builds its model from the plant's discretisation, which the
        # controller package never imports (timo_offline.lqg)
        'timo.controllers': ['lqg = timo_offline.lqg:LQG'],
    },
)
