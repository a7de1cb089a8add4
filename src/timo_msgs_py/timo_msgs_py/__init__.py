"""The contract of the Timoshenko manipulator twin.

Topic names, QoS profiles, field orders (:mod:`timo_msgs_py.layout`) and message converters live
here, so that the plant, the controller, the recorder and the tests never repeat a topic string.
This package has no node.
"""
