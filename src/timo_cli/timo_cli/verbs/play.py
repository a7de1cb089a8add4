"""``timo play``: replay a recorded bag onto its topics (``ros2 bag play`` for a pip-only host).

The logic lives in :mod:`timo_recorder.replay`; this module is the command line.
"""
from __future__ import annotations

import argparse
import os
import sys

#: Wall seconds a finished ``--live`` playback keeps serving, so that what the clients' queues
#: still hold (the last messages, the final server time) reaches them before the server stops.
LIVE_DRAIN_S = 1.0


def add_play_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'play', help='replay a bag (MCAP, rosbag2 layout) onto its topics, with /clock',
        description="Publish a bag's messages on their topics with their recorded QoS, as the "
        'recorded CDR bytes, timed by the recorded log times (simulation time) scaled by '
        '--rate, and publish /clock following the recorded time (unless the bag has its own '
        'clock topic, which is then replayed as recorded). Like ros2 bag play, it does not '
        'wait for subscribers unless --wait-for-subscribers is given. SIGUSR1 (or Enter on a '
        'terminal) pauses and resumes.')
    parser.add_argument('bag', metavar='BAG', help='bag directory (bags/<run>/) or .mcap file')
    parser.add_argument('-r', '--rate', type=float, default=1.0,
                        help='playback rate: 2 plays twice as fast (default 1)')
    parser.add_argument('-l', '--loop', action='store_true', help='replay again and again')
    parser.add_argument('--topics', nargs='+', metavar='T', default=None,
                        help='play only these topics (names as in the bag; relative names get a '
                        'leading /)')
    clock = parser.add_mutually_exclusive_group()
    clock.add_argument('--clock', type=float, nargs='?', const=40.0, default=None, metavar='HZ',
                       help='publish /clock (the default unless the bag has a clock topic): a '
                       'tick at each recorded message time and HZ ticks/s across gaps '
                       '(default 40)')
    clock.add_argument('--no-clock', action='store_true', help='do not generate /clock')
    parser.add_argument('--namespace', metavar='NS',
                        help='prefix every topic (and the generated clock) with NS')
    parser.add_argument('--start-paused', action='store_true',
                        help='start paused; SIGUSR1 or Enter resumes')
    parser.add_argument('--start-offset', type=float, default=0.0, metavar='S',
                        help='start S seconds (bag time) into the bag')
    parser.add_argument('-d', '--delay', type=float, default=0.0, metavar='S',
                        help='sleep S wall seconds after creating the publishers')
    parser.add_argument('--wait-for-subscribers', type=int, default=0, metavar='N',
                        help='before playing, wait until the first played topic (or each '
                        '--wait-topic) has N matched subscriptions')
    parser.add_argument('--wait-topic', action='append', default=[], metavar='T',
                        help='topic (as in the bag) that --wait-for-subscribers waits on '
                        '(repeatable)')
    parser.add_argument('--quiet', action='store_true', help='no progress line')
    parser.add_argument('--live', action='store_true',
                        help='also serve the bag to Foxglove over a WebSocket (timo_live), '
                        'with its simulation time; prints the address to open')
    parser.add_argument('--live-port', type=int, default=8765, metavar='N',
                        help='port of --live (default 8765; 0: any free port)')
    parser.add_argument('--live-host', default='127.0.0.1', metavar='ADDR',
                        help='address --live binds (default 127.0.0.1: this machine only)')
    parser.add_argument('--live-thinning', choices=('wall', 'simulation'), default='wall',
                        help="--live: 'wall' (default): at most --live-rate messages per topic "
                        "a wall second, the newest; 'simulation': the control-rate topics on "
                        'a grid of --live-rate of simulation time (the exact samples)')
    parser.add_argument('--live-rate', type=float, default=60.0, metavar='HZ',
                        help='--live: the rate of --live-thinning (default 60; 0: every '
                        'message)')
    parser.set_defaults(func=_run)


def _progress_printer(bag, stream=None):
    stream = stream or sys.stderr          # the stream of now, not of import time
    tty = stream.isatty()
    start = bag.start_ns or 0
    duration = bag.duration_ns * 1e-9

    last = [0.0]

    def show(stats, bag_ns: int, state: str) -> None:
        import time
        if not tty and time.monotonic() - last[0] < 2.0:   # a log, not a live line: sparse
            return
        last[0] = time.monotonic()
        text = (f'{state}  Bag Time: {bag_ns * 1e-9:.6f}  Duration: '
                f'{(bag_ns - start) * 1e-9:.6f}/{duration:.6f}  messages: {stats.messages}')
        stream.write(('\r' + text) if tty else (text + '\n'))
        stream.flush()
    return show


def _run(args: argparse.Namespace) -> int:
    import threading

    from timo_cli.cli import UsageError
    from timo_recorder.replay import Bag, Player, install_pause_toggle

    if not args.rate > 0:
        raise UsageError(f'--rate {args.rate:g}: must be > 0')
    if args.namespace:
        from timo_cli.arguments import checked_namespace
        checked_namespace(args.namespace, '--namespace')
    paused = threading.Event()
    if args.start_paused:
        paused.set()
    install_pause_toggle(paused)
    # checked before anything starts: a damaged, cut-short or foreign bag ends here, with one
    # line (timo_recorder.bag_reader.BagError, exit status 1)
    bag = Bag(args.bag)

    import rclpy

    from timo_msgs_py import runtime
    runtime.init()
    node = rclpy.create_node(f'timo_player_{os.getpid()}', start_parameter_services=False)
    clock = 'off' if args.no_clock else ('on' if args.clock is not None else 'auto')
    live = None
    try:
        try:
            player = Player(node, bag, rate=args.rate, loop=args.loop, topics=args.topics,
                            clock=clock, clock_hz=args.clock or 40.0, namespace=args.namespace,
                            paused=paused, start_offset_s=args.start_offset,
                            wait_for_subscribers=args.wait_for_subscribers,
                            wait_topics=args.wait_topic,
                            progress=None if args.quiet else _progress_printer(bag))
        except ValueError as error:
            print(f'timo play: {error}', file=sys.stderr)
            return 2
        if args.live:
            from timo_live.replay_live import bag_server
            from timo_live.server import address_text
            if not args.live_rate >= 0:
                print(f'timo play: --live-rate = {args.live_rate} is out of range: must be '
                      '>= 0 (0: every message)', file=sys.stderr)
                return 2
            live, player.tap = bag_server(bag, host=args.live_host, port=args.live_port,
                                          topics=player.selected, max_rate=args.live_rate,
                                          thinning=args.live_thinning)
            print(address_text(live.url), flush=True)
        print(f'timo play: {bag.path}: {bag.message_count} messages on {len(bag.topics)} '
              f'topics, {bag.duration_ns * 1e-9:.6f} s; playing {len(player.selected)} topics '
              f'at rate {args.rate:g}'
              + (', clock on ' + player.clock_publisher.topic_name
                 if player.clock_publisher else ''), file=sys.stderr, flush=True)
        if args.delay > 0:
            import time
            time.sleep(args.delay)
        stats = player.run()
        if not stats.interrupted:
            player.flush()
            if live is not None:
                import time
                time.sleep(LIVE_DRAIN_S)   # the clients' queues empty before the server stops
        if not args.quiet and sys.stderr.isatty():
            sys.stderr.write('\n')
        print(f'played {stats.messages} messages and {stats.clock_ticks} clock ticks in '
              f'{stats.span_s:.3f} s ({stats.loops} loop(s)'
              + (', interrupted' if stats.interrupted else '') + ')', flush=True)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        if live is not None:
            live.close()
        node.destroy_node()
        rclpy.try_shutdown()
