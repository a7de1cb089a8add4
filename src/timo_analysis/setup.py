"""ament_python package timo_analysis; also pip-installable (see the top-level Makefile)."""

from setuptools import find_packages, setup

package_name = 'timo_analysis'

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
    description='Analysis of Timoshenko twin runs: metrics and the paper figures.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [],
    },
)
