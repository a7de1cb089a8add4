"""Bringup of the Timoshenko manipulator twin: the scenario files (``config/``), the launch file
(``launch/``) and the bringup without ``ros2 launch`` (:mod:`.twin`)."""

#: Kept equal to ``<version>`` in package.xml and ``version=`` in setup.py.
__version__ = '0.1.0'
