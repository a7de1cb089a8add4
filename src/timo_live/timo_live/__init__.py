"""Live view of the twin in Foxglove: :mod:`timo_live.server` (the WebSocket server, ROS-free),
:mod:`timo_live.bridge` (the ``timo_live`` node and :func:`timo_live.bridge.start`)."""

__version__ = '0.1.0'
