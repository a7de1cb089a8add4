"""Intra-process hand-off: the serialized messages of this process's publishers, to in-process
readers (the container's recorder, monitor and live bridge) without a DDS delivery.

rclcpp has intra-process communication for composed nodes, and rosbag2 made its recorder a
composable node to use it ("intra-process recording ... for high-frequency and/or
high-bandwidth data streams", ros2/rosbag2#902); rclpy 7.1.6 has none.  Measured here
(bench/composed.py): one more in-process DDS reader costs the publishing thread about 8 µs per
message (Fast DDS delivery plus the executor's dispatch of a raw subscription), so a recorder
of the loop's five messages per period would cost the composed loop a third of its rate.  The
twin's publishers publish serialized CDR bytes anyway (:mod:`timo_msgs_py.cdr`); handing those
same bytes to an in-process reader costs a list append.

* :class:`Publisher` wraps an rclpy publisher: :meth:`Publisher.publish_bytes` publishes the
  bytes on DDS (every other reader, in this process or not, gets them as usual) and then gives
  them to each :func:`subscribe` sink of the same topic in the same context.
* :func:`subscribe` registers ``sink(data: bytes)`` for a resolved topic name; it is called in
  the publisher's thread, so it must be cheap (``collections.deque(maxlen=n).append``: no
  Python frame at all) and must not block.  :func:`published` counts what the sinks were
  given, so a reader whose bounded deque dropped messages counts exactly how many.
  A sink that raises is removed and the error kept in :data:`sink_errors`: a reader's bug must
  not stop the plant.
* Which topics to take this way is the reader's choice: a topic whose every publisher runs in
  this process (:data:`timo_msgs_py.topics.PUBLISHED_BY` names the roles that publish each topic)
  is complete through the hand-off; any other topic needs a DDS subscription.

Messages reach a sink in publication order, and a sink sees exactly the bytes that went on the
wire.
"""
from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

Sink = Callable[[bytes], None]

_lock = threading.Lock()
#: (id of the rclpy context, resolved topic) → the sinks of that topic (one list object per key,
#: shared with every Publisher of the key, so a sink added later is seen at once).
_sinks: dict[tuple[int, str], list[Sink]] = {}
#: (context id, topic) → [messages published to sinks]: a reader compares it with what it
#: took to count what it lost (a sink may be a bounded ``deque.append`` that drops silently).
_published: dict[tuple[int, str], list[int]] = {}
#: Errors of sinks that raised (and were removed), as (topic, repr of the error).
sink_errors: list[tuple[str, str]] = []


def _key(context, topic: str) -> tuple[int, str]:
    if context is None:
        from rclpy.utilities import get_default_context
        context = get_default_context()
    return id(context), topic


def _sink_list(context, topic: str) -> list[Sink]:
    with _lock:
        return _sinks.setdefault(_key(context, topic), [])


def published(topic: str, context=None) -> int:
    """Messages published on ``topic`` in this process while it had sinks."""
    with _lock:
        return _published.setdefault(_key(context, topic), [0])[0]


@dataclass
class Subscription:
    """What :func:`subscribe` returns; :meth:`cancel` removes the sink."""

    topic: str
    sink: Sink
    _list: list[Sink]

    def cancel(self) -> None:
        with _lock:
            if self.sink in self._list:
                self._list.remove(self.sink)


def subscribe(topic: str, sink: Sink, context=None) -> Subscription:
    """Give ``sink`` the bytes of every in-process publication on ``topic`` (a resolved name,
    e.g. ``/arm2/boundary_state``) in ``context`` (default: rclpy's default context)."""
    sinks = _sink_list(context, topic)
    with _lock:
        sinks.append(sink)
    return Subscription(topic, sink, sinks)


class Publisher:
    """An rclpy publisher whose bytes also go to the in-process sinks of its topic.

    :param node: the publishing node.
    :param msg_type: the ROS message class (the DDS type of the topic).
    :param topic: topic name, relative or absolute (resolved like rclpy does).
    :param qos: QoS profile.
    """

    def __init__(self, node, msg_type, topic: str, qos) -> None:
        self.publisher = node.create_publisher(msg_type, topic, qos)
        self.topic: str = self.publisher.topic_name
        self.msg_type = msg_type
        self._sinks = _sink_list(node.context, self.topic)
        with _lock:
            self._published = _published.setdefault(_key(node.context, self.topic), [0])

    def publish_bytes(self, data: bytes) -> None:
        """Publish serialized CDR ``data`` on DDS, then hand it to the in-process sinks."""
        self.publisher.publish(data)
        if not self._sinks:
            return
        self._published[0] += 1
        failed = None
        for sink in self._sinks:
            try:
                sink(data)
            except Exception as error:  # noqa: BLE001 - a reader's bug must not stop the writer
                failed = (failed or []) + [(sink, error)]
        if failed:
            self._remove(failed)

    def _remove(self, failed: list[tuple[Sink, Exception]]) -> None:
        with _lock:
            for sink, error in failed:
                sink_errors.append((self.topic, repr(error)))
                if sink in self._sinks:
                    self._sinks.remove(sink)

    def get_subscription_count(self) -> int:
        return self.publisher.get_subscription_count()

    def destroy(self) -> None:
        self.publisher.destroy()
