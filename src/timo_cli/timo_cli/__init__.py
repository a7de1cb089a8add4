"""The ``timo`` command line: one entry point, one verb per module (:mod:`.cli`)."""

#: Kept equal to ``<version>`` in package.xml and ``version=`` in setup.py.
__version__ = '0.1.0'
