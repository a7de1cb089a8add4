"""Bringup of the Timoshenko manipulator twin: the ``timo`` command line and the scenario files."""

#: Kept equal to ``<version>`` in package.xml and ``version=`` in setup.py.
__version__ = '0.1.0'
