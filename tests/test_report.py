"""Bags → arrays → metrics and figures (timo_analysis.analysis, timo_analysis.report).

Oracle: the in-process run (closed_loop.run_scenario) of the same scenario.  The bags are
written here from that run with timo_msgs_py.convert's message builders, as the ROS graph
would publish them; a bag must give back the run's arrays bit for bit (float64 through CDR is
exact) and the same metrics.
"""
from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from timo_analysis.analysis import BagWriter, load_bag, write_run_bag  # noqa: E402
from timo_analysis.report import metrics_from_arrays, write_report  # noqa: E402
from timo_offline.closed_loop import ARRAY_DOCS, run_scenario  # noqa: E402
from timo_offline.scenario import load_scenario  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
OVERRIDES = ('timo_plant.duration=2.0',)
PNG_MIN_BYTES = 10_000


@pytest.fixture(scope='module')
def scenario():
    return load_scenario(overrides=OVERRIDES)


@pytest.fixture(scope='module')
def runs(scenario):
    return {'closed': run_scenario(scenario), 'open': run_scenario(scenario, open_loop=True)}


@pytest.fixture(scope='module')
def bags(runs, tmp_path_factory):
    root = tmp_path_factory.mktemp('bags')
    return {name: write_run_bag(root / f'{name}_loop', record) for name, record in runs.items()}


def _check_png(path: Path) -> None:
    import matplotlib.image as mpimg

    assert path.exists(), path
    assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n', path
    assert path.stat().st_size > PNG_MIN_BYTES, (path, path.stat().st_size)
    pixels = mpimg.imread(path)
    assert pixels.ndim == 3 and float(np.var(pixels[..., :3])) > 1e-4, path


# --- load_bag ------------------------------------------------------------------------------

def test_bag_layout_is_rosbag2(bags):
    bag = bags['closed']
    assert (bag / f'{bag.name}_0.mcap').exists()
    import yaml
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['storage_identifier'] == 'mcap'
    names = {t['topic_metadata']['name'] for t in info['topics_with_message_count']}
    assert {'/boundary_state', '/command', '/controller_state', '/link_marker'} <= names


def test_load_bag_returns_the_runs_arrays(runs, bags, scenario):
    run = load_bag(bags['closed'])
    record = runs['closed']
    arrays = run.arrays()
    # (a bag does not say which controller ran: the record's 'controller' spec and its
    # controller_state table are the one-process loop's; the bag's controller_state topic
    # gives the paper's estimates, which are arrays of their own in the list)
    exact = [name for name in ARRAY_DOCS
             if name not in ('t', 't_profile', 'z', 'energy', 'beam_energy', 'open_loop',
                             'scenario_yaml', 'controller', 'controller_state',
                             'controller_state_fields')]
    for name in exact:
        assert name in arrays, name
        assert arrays[name].shape == record[name].shape, name
        assert np.array_equal(arrays[name], record[name]), name
    # Times are stamp_ns / 1e9: the same instants as k Tc to the nanosecond.
    for name in ('t', 't_profile'):
        np.testing.assert_allclose(arrays[name], record[name], rtol=0, atol=1e-12)
    np.testing.assert_allclose(arrays['z'], record['z'], rtol=0, atol=1e-9)
    every = scenario.profile_decimation
    assert np.array_equal(arrays['energy'], record['energy'][::every])
    assert np.array_equal(arrays['beam_energy'], record['beam_energy'][::every])
    assert not arrays['open_loop']
    # Per-topic access with the twin's names.
    bs = run['boundary_state']
    assert bs.names == ('hub_angle', 'tip_deflection', 'tip_slope', 'tip_rotation',
                        'tip_rotation_slope')
    assert bs.position.shape == (record['t'].size, 5)
    assert np.array_equal(bs.value('hub_angle'), record['theta'])
    assert np.array_equal(run.boundary_state.rate('tip_deflection'),
                          record['measurement'][:, 3])
    assert np.array_equal(run['/command'].effort_of('tip_force'), record['u'])
    assert np.array_equal(run['controller_state'].value('e'), record['e'])


def test_open_loop_bag_has_no_commands(runs, bags):
    run = load_bag(bags['open'])
    assert run.open_loop and 'command' not in run
    arrays = run.arrays()
    assert bool(arrays['open_loop'])
    assert np.array_equal(arrays['w_profile'], runs['open']['w_profile'])
    assert 'u' not in arrays and 'e' not in arrays


def test_duplicate_stamps_keep_the_first(tmp_path):
    from timo_msgs_py import convert
    js = 'sensor_msgs/msg/JointState'
    with BagWriter(tmp_path / 'dup') as bag:
        for stamp, value in ((0, 1.0), (500_000, 2.0), (500_000, 99.0), (1_000_000, 3.0)):
            bag.write('boundary_state', js, convert.measurement_to_msg([value] * 10, stamp),
                      stamp)
    topic = load_bag(tmp_path / 'dup')['boundary_state']
    assert topic.stamp_ns.tolist() == [0, 500_000, 1_000_000]
    assert topic.position[:, 0].tolist() == [1.0, 2.0, 3.0]
    assert topic.duplicates == 1


def test_written_schema_decodes_with_mcap_ros2(bags):
    """The ros2msg schema text is complete: mcap_ros2's own decoder (what Foxglove and other
    tools rely on) reads every topic."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    seen = {}
    mcap_file = next(bags['closed'].glob('*.mcap'))
    with open(mcap_file, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages():
            seen.setdefault(channel.topic, msg)
    assert {'/boundary_state', '/link_marker', '/diagnostics', '/clock'} <= set(seen)
    assert list(seen['/boundary_state'].name)[0] == 'hub_angle'
    assert len(seen['/link_marker'].points) == 21


# --- metrics and figures -------------------------------------------------------------------

@pytest.mark.parametrize('kind', ['closed', 'open'])
def test_metrics_from_bag_equal_metrics_in_process(runs, bags, kind):
    theta_desired = np.pi / 3
    from_bag = metrics_from_arrays(load_bag(bags[kind]).arrays(), theta_desired)
    in_process = metrics_from_arrays(runs[kind], theta_desired)
    assert from_bag == in_process
    assert from_bag['open_loop'] is (kind == 'open')
    json.dumps(from_bag, allow_nan=False)


def test_metrics_make_sense(runs):
    closed = metrics_from_arrays(runs['closed'])
    opened = metrics_from_arrays(runs['open'], np.pi / 3)
    assert closed['e_source'] == 'controller_state'
    assert opened['e_source'] == 'theta - theta_desired'
    assert closed['late_window_start'] == 1.0          # a 2 s run: the second half
    assert closed['tip_deflection_rms_late'] < opened['tip_deflection_rms_late']
    assert closed['e_final_abs'] < 0.01 < opened['e_final_abs']
    assert closed['settling_time_0p01rad'] is not None and opened['settling_time_2pct'] is None
    assert opened['u_peak_abs'] == 0.0 and closed['u_peak_abs'] > 0.0
    assert closed['u_rms_late'] > 0 and closed['gamma2_rms_late'] > 0
    e = runs['closed']['e']
    settle = closed['settling_time_0p01rad']
    assert np.all(np.abs(e[runs['closed']['t'] >= settle - 1e-12]) <= 0.01)


def test_report_of_one_bag(bags):
    report = write_report([bags['closed']])
    assert report.out == bags['closed'] / 'report'
    names = {p.name for p in report.figures}
    expected = {'fig04_closed_loop_deflection.png', 'fig05_closed_loop_rotation.png',
                'fig06_hub_angle.png', 'fig07_u.png', 'fig08_gamma1.png', 'fig09_gamma2.png',
                'fig10_EI_hat.png', 'fig11_J_hat.png', 'fig12_K_M_Ih_hat.png', 'energy.png'}
    assert expected <= names
    for path in report.figures:
        _check_png(path)
    document = json.loads(report.metrics_json.read_text())
    assert list(document['runs']) == ['closed loop']
    run = load_bag(bags['closed'])
    assert document['runs']['closed loop'] == metrics_from_arrays(
        run.arrays(), report.theta_desired, run.input_check())
    assert document['runs']['closed loop']['input_complete'] is True


def test_report_of_two_bags_has_both_loops(bags, tmp_path):
    from timo_cli.cli import main

    out = tmp_path / 'report'
    # Closed loop first: the roles come from the commands, not from the order.
    assert main(['report', str(bags['closed']), str(bags['open']), '--out', str(out)]) == 0
    for name in ('fig02_open_loop_deflection.png', 'fig03_open_loop_rotation.png',
                 'fig04_closed_loop_deflection.png', 'fig05_closed_loop_rotation.png',
                 'fig06_hub_angle.png', 'tip_deflection.png'):
        _check_png(out / name)
    document = json.loads((out / 'metrics.json').read_text())
    assert list(document['runs']) == ['open loop', 'closed loop']
    assert document['runs']['open loop']['open_loop'] is True
    assert abs(document['theta_desired'] - np.pi / 3) < 1e-12
    table = (out / 'metrics.md').read_text()
    assert '| metric | unit | open loop | closed loop |' in table
    row = next(line for line in table.splitlines() if line.startswith('| `tip_deflection_rms'))
    assert len(row.split('|')) == 6


def _copy_without(source: Path, target: Path, drop, custom_data=None) -> Path:
    """A copy of a bag without the messages ``drop(topic, log_time)`` selects (what a
    stalled recorder leaves), with the recorder's writer and ``custom_data``."""
    from timo_recorder.bag_reader import open_bag
    from timo_recorder.bag_writer import BagWriter as RecorderWriter
    with open_bag(source) as bag, RecorderWriter(target, custom_data=custom_data) as out:
        channels = {name: out.add_topic(name, info.type, info.qos_text)
                    for name, info in bag.topics.items()}
        for message in bag.messages():
            if not drop(message.topic, message.log_time_ns):
                out.write(channels[message.topic], message.data, log_time=message.log_time_ns)
    return target


def test_a_bag_with_lost_samples_is_reported_as_incomplete(bags, tmp_path, capsys):
    """The issue's case: a recorder stopped for a while loses disturbance and controller_state
    samples that no counter of its reported.  The report still runs, but says so: per topic on
    stderr and in metrics.md, and in metrics.json (input_complete false, the count).  A loss
    the recorder counted (its stamp_gaps in custom_data) is reported too, even where the
    stamps cannot show it."""
    from timo_cli.cli import main

    window = (500_000_000, 700_000_000)                        # 0.2 s: 400 periods

    def stalled(topic: str, log_time: int) -> bool:
        return topic.endswith(('/disturbance', '/controller_state')) and (
            window[0] <= log_time < window[1])
    bag = _copy_without(bags['closed'], tmp_path / 'stalled', stalled, custom_data={
        'timo_recorder.stamp_gaps': '{"boundary_state": 0, "clock": 3, "command": 0}'})
    run = load_bag(bag)
    check = run.input_check()
    assert not check.complete
    assert check.missing == {'disturbance': 400, 'controller_state': 400, 'clock': 3}
    assert check.expected['disturbance'] == 4001
    assert main(['report', str(bag), '--out', str(tmp_path / 'report')]) == 0
    err = capsys.readouterr().err
    assert 'WARNING' in err and 'disturbance: 400 of 4001 samples missing' in err
    assert 'clock: 3' in err and 'counted by the recorder' in err
    document = json.loads((tmp_path / 'report' / 'metrics.json').read_text())
    metrics = document['runs']['closed loop']
    assert metrics['input_complete'] is False and metrics['input_missing_samples'] == 803
    assert document['input']['closed loop']['missing']['controller_state'] == 400
    assert 'controller_state: 400 of 4001 samples missing' in (
        tmp_path / 'report' / 'metrics.md').read_text()
    # the samples that are there are used: metrics over the rest, NaN rows left out
    assert metrics['K_hat_final'] is not None


def test_a_whole_bag_is_complete(bags):
    for name in ('closed', 'open'):
        check = load_bag(bags[name]).input_check()
        assert check.complete and not check.missing and not check.warnings, check


# --- realism options, several runs side by side -------------------------------------------

REALISM_RUNS = {
    'paper': (),
    'saturated': ('timo_plant.hub_torque_limit=1.0', 'timo_plant.tip_torque_limit=1.0',
                  'timo_plant.tip_force_time_constant=0.005'),
    'payload': ('timo_plant.events=t=1.0 tip_mass=3.0 tip_inertia=0.15',),
    'noisy sensor': ('timo_plant.noise_hub_angle=1.0e-3', 'timo_plant.sensor_delay=2',
                     'timo_plant.noise_tip_deflection=1.0e-3'),
}


@pytest.fixture(scope='module')
def realism_bags(tmp_path_factory):
    root = tmp_path_factory.mktemp('realism')
    records, bags = {}, {}
    for index, (name, overrides) in enumerate(REALISM_RUNS.items()):
        records[name] = run_scenario(load_scenario(overrides=OVERRIDES + overrides))
        bags[name] = write_run_bag(root / f'run{index}', records[name])
    return records, bags


def test_bags_give_back_the_realism_arrays(realism_bags):
    """The exact measurement, the applied inputs and the events of a run with realism
    options come back from its bag bit for bit (and as copies / empty from a bag without)."""
    records, bags = realism_bags
    for name in REALISM_RUNS:
        arrays = load_bag(bags[name]).arrays()
        for key in ('measurement', 'measurement_true', 'w_tip', 'theta', 'u_applied',
                    'gamma1_applied', 'gamma2_applied', 'event_t', 'event_parameters',
                    'event_values', 'event_values_before'):
            assert np.array_equal(arrays[key], records[name][key]), (name, key)
    run = load_bag(bags['noisy sensor'])
    assert 'boundary_state_true' in run and 'applied_command' not in run
    assert 'events' in load_bag(bags['payload']).message_counts
    assert 'boundary_state_true' not in load_bag(bags['paper'])


def test_report_of_several_labelled_runs_marks_events_and_applied_inputs(realism_bags,
                                                                          tmp_path):
    """timo report with four bags and --label: one metrics column per run in the given
    order, the applied inputs and the measured-vs-exact figures, the event marked."""
    from timo_analysis.report import event_marks, label_runs
    from timo_cli.cli import main

    records, bags = realism_bags
    out = tmp_path / 'report'
    argv = ['report', *(str(bags[n]) for n in REALISM_RUNS), '--out', str(out)]
    for name in REALISM_RUNS:
        argv += ['--label', name]
    assert main(argv) == 0
    document = json.loads((out / 'metrics.json').read_text())
    assert list(document['runs']) == list(REALISM_RUNS)
    runs = document['runs']
    assert runs['saturated']['gamma1_applied_peak_abs'] <= 1.0 < runs['saturated'][
        'gamma1_peak_abs']
    assert runs['paper']['gamma1_applied_peak_abs'] == runs['paper']['gamma1_peak_abs']
    assert runs['payload']['events'] == 1 and runs['paper']['events'] == 0
    table = (out / 'metrics.md').read_text()
    assert '| metric | unit | paper | saturated | payload | noisy sensor |' in table
    for name in ('applied_inputs.png', 'measured_vs_true.png', 'fig06_hub_angle.png',
                 'fig12_K_M_Ih_hat.png'):
        _check_png(out / name)
    marks = event_marks(label_runs([records['payload']], labels=['payload']))
    assert marks == [(1.0, 'tip_mass 2→3, tip_inertia 0.1→0.15')]
    assert main(['report', str(bags['paper']), '--label', 'a', '--label', 'b', '--out',
                 str(tmp_path / 'bad')]) == 2


# --- Foxglove layout -----------------------------------------------------------------------

def _topic_references(node, found):
    if isinstance(node, dict):
        for key, value in node.items():
            if key == 'topics' and isinstance(value, dict):
                found.update(value)
            _topic_references(value, found)
    elif isinstance(node, list):
        for value in node:
            _topic_references(value, found)
    elif isinstance(node, str) and re.match(r'^/[A-Za-z_]', node):
        found.add(node)
    return found


def test_foxglove_layout_references_only_twin_topics():
    from timo_msgs_py.topics import TOPICS

    layout = json.loads((REPO / 'foxglove' / 'timo_twin_layout.json').read_text())
    config = layout['configById']
    ignored = {'/move_base_simple/goal', '/clicked_point', '/initialpose'}   # 3D publish tool
    references = _topic_references(config, set()) - ignored
    topics = {re.split(r'[.{\[]', ref, maxsplit=1)[0].lstrip('/') for ref in references}
    assert topics and topics <= set(TOPICS), topics - set(TOPICS)
    paths = {p['value'] for panel in config.values() for p in panel.get('paths', [])}
    assert {'/boundary_state.position[0]', '/boundary_state.position[1]',
            '/command.effort[0]', '/command.effort[1]', '/command.effort[2]'} <= paths
    assert any(p.startswith('/controller_state.') for p in paths)
    kinds = {key.split('!')[0] for key in config}
    assert {'Plot', '3D', 'RawMessages'} <= kinds
    assert any('/link_marker' in panel.get('topics', {}) for panel in config.values())
    assert any(panel.get('topicPath') == '/diagnostics' for panel in config.values())
    # the realism options' topics: the exact measurement, the applied inputs, the events
    assert {'/boundary_state_true.position[0]', '/applied_command.effort[0]'} <= paths
    assert any(panel.get('topicPath') == '/events' for panel in config.values())

    def leaves(node):
        if isinstance(node, str):
            return [node]
        return leaves(node['first']) + leaves(node['second'])
    assert sorted(leaves(layout['layout'])) == sorted(config)
