"""A composed run (plant, controller and recorder in one process, lock-step): the bag the
recorder writes holds, topic by topic, the bytes that the recorder's writer before this one
(foxglove-sdk's MCAP writer, fed one message at a time, the first of each stamp, log time =
the stamp) records of the same run.  Both are fed in the same process from the same
publications: the recorder through its hand-off caches, the old writer through a second
hand-off sink of every topic the recorder takes that way."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
from graph_support import graph_env, next_domain_id

from timo_msgs_py import topics
from timo_offline.scenario import PAPER_SCENARIO

pytestmark = pytest.mark.ros

RUN = textwrap.dedent('''
    import sys
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions
    from timo_bringup import container
    from timo_msgs_py import intra, topics
    from timo_recorder.bag_writer import cdr_stamp_ns, message_definition

    taps, state = {}, {}

    def started(nodes, executor):
        recorder = next(node for node in nodes if hasattr(node, 'finish'))
        state['plant'] = next(node for node in nodes if hasattr(node, '_finished'))
        for name in topics.in_process_topics(recorder.in_process_roles):
            resolved = recorder.resolve_topic_name(name)
            taps[resolved] = []
            intra.subscribe(resolved, taps[resolved].append, recorder.context)

    def answered():                        # the run is over and its last period answered
        return state['plant']._finished and len(taps['/command']) > state['plant'].run.periods
    code = container.run(['plant', 'controller', 'recorder'], sys.argv[2:], until=answered,
                         on_started=started)
    context = foxglove.Context()
    writer = foxglove.open_mcap(sys.argv[1], context=context, writer_options=MCAPWriteOptions(
        compression=MCAPCompression.Zstd, profile='ros2'))
    for topic, messages in taps.items():
        type_name = topics.TOPICS[topic.strip('/')][0]
        channel = foxglove.Channel(topic, message_encoding='cdr', context=context,
                                   schema=foxglove.Schema(name=type_name, encoding='ros2msg',
                                   data=message_definition(type_name).encode()))
        last = None
        for data in messages:              # the recorder's loop before: first of each stamp
            stamp = cdr_stamp_ns(data)
            if stamp != last:
                channel.log(data, log_time=stamp)
            last = stamp
    writer.close()
    print('TAPPED', sum(map(len, taps.values())), flush=True)
    sys.exit(code)
''')


def _messages(path) -> dict[str, list[tuple[int, int, int, bytes]]]:
    from mcap.reader import make_reader
    out: dict[str, list] = {}
    with open(path, 'rb') as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append(
                (message.sequence, message.log_time, message.publish_time, message.data))
    return out


def test_a_composed_run_holds_the_bytes_the_previous_writer_records(tmp_path) -> None:
    """1000 lock-step periods with a sensor model on (so boundary_state_true is published):
    every topic taken through the hand-off holds the same messages (sequence, log and publish
    time, bytes) in both files, a message per period on the per-period topics; none of them
    misses a sample by the plant's account, and the bag passes every check."""
    from timo_recorder.bag_check import check_file
    from timo_recorder.record_node import read_report

    bag = tmp_path / 'bag'
    old = tmp_path / 'previous_writer.mcap'
    env = graph_env(next_domain_id())
    result = subprocess.run(
        [sys.executable, '-c', RUN, str(old), '--ros-args', '--params-file',
         str(PAPER_SCENARIO), '-p', 'timo_plant:duration:=0.5',
         '-p', 'timo_plant:noise_hub_angle:=0.0001',
         '-p', f'timo_recorder:output:={bag}'],
        env=env, capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert 'TAPPED' in result.stdout
    ours, previous = _messages(bag / 'bag_0.mcap'), _messages(old)
    tapped = {'/' + name for name in topics.in_process_topics(['plant', 'controller'])}
    # no actuator model (applied_command) and not a shadow run (residual)
    assert set(previous) == tapped - {'/applied_command', '/residual'}
    for topic in sorted(tapped):
        assert ours.get(topic, []) == previous.get(topic, []), topic
    assert len(ours['/boundary_state']) == len(ours['/command']) == 1001
    assert len(ours['/boundary_state_true']) == 1001         # a realism topic: on
    report = read_report(bag)
    assert report['drops'] == 0 and report['completeness']['span'] == 'finished'
    # by the plant's account, nothing of a tapped topic is missing (link_marker comes over
    # DDS, not through the hand-off: its last sample can still be in flight at this stop)
    missing = report['completeness']['missing']
    assert {t: missing[t.strip('/')] for t in tapped if t.strip('/') in missing} == {
        t: 0 for t in tapped if t.strip('/') in missing} and len(missing) >= 8
    check = check_file(bag / 'bag_0.mcap')
    assert not check.problems and check.summary and check.crcs
