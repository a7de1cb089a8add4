"""``timo play --live BAG``: a bag replayed into Foxglove with its simulation time.

The player (:class:`timo_recorder.replay.Player`) publishes the bag on DDS as ``timo play``
always does and hands each message to :func:`bag_server`'s tap: the recorded CDR bytes go to
a :class:`~timo_live.server.LiveServer` channel per bag topic (schema text from
:func:`timo_recorder.bag_writer.message_definition`, as for the live twin), logged at the
recorded log time (simulation time), the periodic topics thinned as live
(:func:`timo_live.bridge.thinned_topics`: by default at most ``max_rate`` a second of wall
time, the newest, flushed from a thread of the server; ``thinning='simulation'``: the
control-rate topics on a grid of ``max_rate`` of simulation time, where the exact samples
matter), and the server time fed from the bag's ``clock`` topic (from every log time if the
bag has none).  No node is involved: nothing comes back from DDS, and the replay's timing is
the player's.
"""
from __future__ import annotations

from collections.abc import Callable

from timo_live.server import DEFAULT_HOST, DEFAULT_MAX_RATE, DEFAULT_PORT, LiveServer


def bag_server(bag, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
               max_rate: float = DEFAULT_MAX_RATE, topics=None, thinning: str = 'wall'
               ) -> tuple[LiveServer, Callable[[str, int, bytes], None]]:
    """A server with a channel per played bag topic and the player's tap that feeds it.

    :param bag: a :class:`timo_recorder.replay.Bag`.
    :param topics: the bag topics played (default: all).
    :param thinning: ``'wall'`` or ``'simulation'`` (:mod:`timo_live.server`).
    """
    from timo_live.bridge import thinned_topics
    from timo_msgs_py import topics as twin_topics
    from timo_recorder.record_node import WALL_STAMPED_TOPICS

    names = list(topics) if topics else list(bag.topics)
    relative = {name: name.rstrip('/').rsplit('/', 1)[-1] for name in names}
    has_clock = any(bag.topics[name].type_name == 'rosgraph_msgs/msg/Clock' for name in names)
    server = LiveServer(host=host, port=port, name=f'timo play {bag.path.name}',
                        time_from_any=not has_clock)
    thinned = thinned_topics(thinning)
    for name in names:
        short = relative[name]
        server.add_topic(name, name, bag.topics[name].type_name,
                         rate_hz=max_rate if short in thinned else 0.0,
                         wall_stamped=short in WALL_STAMPED_TOPICS,
                         is_clock=short == twin_topics.CLOCK, thinning=thinning)
    server.flush_in_background()
    forward_at = server.forward_at

    def tap(name: str, log_time: int, data: bytes) -> None:
        forward_at(name, data, log_time)
    return server, tap
