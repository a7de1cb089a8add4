"""The bad-input suite (issue 11): each way a user's input or a bag can be wrong, run through
the ``timo`` command, must end with one line that names the problem, a non-zero exit status
and no traceback; and nothing the user recorded may be lost or overwritten on the way.

Table-driven: scenario files and ``--set`` values (through ``timo sim``, ``stability``,
``twin``, ``demo``, ``calibrate`` and ``compare``, which must all refuse them before anything
starts), and bags (through ``timo bag info``, ``play``, ``report`` and ``bag repair``): cut
short at every record boundary and inside every record, bit-flipped in every kind of record,
zero-byte, random, a foreign MCAP, a missing or wrong ``metadata.yaml``.  Most cases call
``timo_cli.cli.main`` in this process (an exception escaping it would be the traceback a user
sees); the last tests run the installed ``timo`` as a user does.  The oracles are independent
of the code under test: record places from the MCAP framing walked here (tests/bag_cases.py),
message counts from the mcap package's own StreamReader with CRC validation.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from bag_cases import (
    MAGIC,
    TOPICS,
    chunk_message_count,
    copy_bag,
    count_messages,
    flip,
    mcap_of,
    records,
    write_foreign_mcap,
    write_twin_bag,
)

from timo_cli.cli import main

PERIODS = 300


@pytest.fixture(autouse=True)
def _rclpy_left_as_found():
    """A verb run in this process may init rclpy and, refusing, not shut it down (timo twin
    with a bad namespace does: a process would just end); the next tests init it again."""
    yield
    if 'rclpy' in sys.modules:
        import rclpy
        rclpy.try_shutdown()


def timo(capsys, *argv: str) -> tuple[int, str, str]:
    """Run ``timo argv`` in this process: (exit status, stdout, stderr); no traceback."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert 'Traceback' not in out + err, out + err
    return code, out, err


def one_line(err: str, command: str) -> str:
    """The error line of ``command`` on stderr (there must be exactly one)."""
    lines = [line for line in err.splitlines() if line.startswith(f'timo {command}: ')]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope='module')
def healthy(tmp_path_factory) -> Path:
    bag = write_twin_bag(tmp_path_factory.mktemp('healthy') / 'run', periods=PERIODS)
    assert count_messages(mcap_of(bag)) == 2 * PERIODS
    return bag


@pytest.fixture(scope='module')
def layout(healthy) -> list:
    return records(mcap_of(healthy).read_bytes())


def test_the_healthy_bag_passes_every_reader(healthy, capsys, tmp_path) -> None:
    """The control case: the same bag, unharmed, is read by every verb (exit 0)."""
    code, out, err = timo(capsys, 'bag', 'info', healthy)
    assert code == 0 and f'Messages:          {2 * PERIODS}' in out, err
    code, out, err = timo(capsys, 'bag', 'repair', healthy)
    assert code == 0 and 'nothing to repair' in out
    assert not list(healthy.glob('*.broken*'))
    code, out, err = timo(capsys, 'report', healthy, '--out', tmp_path / 'report')
    assert code == 0 and 'WARNING' not in err, err
    metrics = json.loads((tmp_path / 'report' / 'metrics.json').read_text())
    assert metrics['runs']['closed loop']['input_complete'] is True


# --- scenario files and --set values ----------------------------------------------------

PLANT = '/**/timo_plant:\n  ros__parameters:\n'
CONTROLLER = '/**/timo_controller:\n  ros__parameters:\n'

#: (name, file text or bytes, what the message must say)
BAD_SCENARIOS = [
    ('not YAML', 'a: [\n', 'not valid YAML'),
    ('binary', b'\x89PNG\r\n\x1a\n\x00\x00\xff\xfe', 'not a text file'),
    ('NUL byte', PLANT + '    tip_mass: 2.0\x00\n', 'not valid YAML'),
    ('a list', '- 1\n- 2\n', 'must be a mapping of node sections'),
    ('a section not ours', '/**/timo_plnt:\n  ros__parameters:\n    tip_mass: 2.0\n',
     "unknown section '/**/timo_plnt'"),
    ('a typo', PLANT + '    tip_mas: 2.0\n', "did you mean 'tip_mass'?"),
    ('an int for a double', PLANT + '    tip_mass: 3\n',
     "Trying to set parameter 'tip_mass' to '3' of type 'INTEGER', expecting type 'DOUBLE'"),
    ('a quoted number', CONTROLLER + '    k1: "50"\n',
     "Trying to set parameter 'k1' to '50' of type 'STRING', expecting type 'DOUBLE'"),
    ('maybe for a bool', PLANT + '    hub_clamped: maybe\n',
     "Trying to set parameter 'hub_clamped' to 'maybe' of type 'STRING', expecting type "
     "'BOOL'"),
    ('out of the declared range', PLANT + '    segments: 1\n',
     'Parameter segments out of range. Min: 2, Max: 10000, value: 1'),
    ('a negative mass', PLANT + '    tip_mass: -1.0\n', 'Parameter tip_mass out of range'),
    ('refused by the core', PLANT + '    mass_per_length: 0.0\n',
     'mass_per_length = 0.0 is out of range: must be > 0'),
    ('no value', PLANT + '    tip_mass:\n', 'No value at line 3'),
    ('an int array for doubles', CONTROLLER + '    adaptation_gain1: [1, 2]\n',
     "of type 'INTEGER_ARRAY', expecting type 'DOUBLE_ARRAY'"),
    ('a mixed array', CONTROLLER + '    adaptation_gain1: [1.0, 2]\n',
     'Sequence should be of same type'),
    ('an alias', PLANT + '    tip_mass: &m 2.0\n    tip_inertia: *m\n',
     'Will not support aliasing'),
    ('no parameters', '/**/timo_plant:\n  ros__parameters:\n',
     'Cannot have a value before ros__parameters'),
    ('more than parameters', PLANT + '    tip_mass: 2.0\n  remap: 1\n', 'may only hold'),
    ('an unknown mode', PLANT + '    mode: fast\n', "mode = 'fast' is not known"),
    ('a number too large', PLANT + '    duration: 1e999\n',
     "to '1e999' of type 'STRING', expecting type 'DOUBLE'"),
    ('periods that differ', CONTROLLER + '    control_period: 0.001\n',
     'must equal control_period'),
]

#: (--set text, what the message must say)
BAD_SETS = [
    ('timo_plant.tip_mass=[1', 'not a valid value'),
    ('timo_plant.tip_mass=', 'no value after "="'),
    ('timo_plant.tip_mass', 'must look like timo_plant.<name>=<value>'),
    ('plant.tip_mass=2.0', 'must look like timo_plant.<name>=<value>'),
    ('timo_plant.tip_mas=2.0', "did you mean 'tip_mass'?"),
    ('timo_controller.k1={a: 1}', 'a mapping is not a parameter value'),
    ('timo_plant.tip_mass=3', "'tip_mass' to '3' of type 'INTEGER'"),
    ('timo_plant.hub_clamped=maybe', "'hub_clamped' to 'maybe' of type 'STRING'"),
    ('timo_controller.k1="50"', "'k1' to '50' of type 'STRING'"),
    ('timo_plant.duration=0.00075', 'whole number of control periods'),
]

#: The verbs that read a scenario, each as it must refuse before starting anything.
SCENARIO_VERBS = [('sim', '--out', 'never.npz'), ('stability',), ('twin', '--quiet'),
                  ('demo', '--out', 'never_bags'),
                  ('calibrate', 'never_bag', '--out', 'never_calibration'),
                  ('compare', '--controllers', 'paper,zero', '--out', 'never_comparison')]


def _scenario_file(tmp_path: Path, content: str | bytes) -> Path:
    path = tmp_path / 'scenario.yaml'
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


@pytest.mark.parametrize('name, content, message', BAD_SCENARIOS,
                         ids=[case[0] for case in BAD_SCENARIOS])
def test_a_bad_scenario_file_is_one_line_naming_the_file(name, content, message, tmp_path,
                                                        capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    path = _scenario_file(tmp_path, content)
    for verb, *rest in SCENARIO_VERBS:
        code, out, err = timo(capsys, verb, '--scenario', path, *rest)
        line = one_line(err, verb)
        assert code == 2, (verb, err)
        assert message in line and str(path) in line, (verb, line)
    assert not (tmp_path / 'never.npz').exists() and not (tmp_path / 'never_bags').exists()
    assert not (tmp_path / 'never_calibration').exists()
    assert not (tmp_path / 'never_comparison').exists()


@pytest.mark.parametrize('text, message', BAD_SETS, ids=[case[0] for case in BAD_SETS])
def test_a_bad_set_value_is_one_line_naming_it(text, message, tmp_path, capsys,
                                               monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    for verb, *rest in SCENARIO_VERBS:
        code, out, err = timo(capsys, verb, '--set', text, *rest)
        line = one_line(err, verb)
        assert code == 2, (verb, err)
        assert message in line and f'--set {text}' in line, (verb, line)


@pytest.mark.parametrize('path, message', [
    ('missing.yaml', 'no such scenario file'), ('.', 'is a directory, not a scenario file')])
def test_a_scenario_that_is_no_file_is_named(path, message, tmp_path, capsys,
                                             monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    code, _, err = timo(capsys, 'sim', '--scenario', path, '--out', 'x.npz')
    assert code == 2 and message in one_line(err, 'sim') and path in err


# --- bags cut short -------------------------------------------------------------------------

def _cut_offsets(layout: list, size: int) -> list[int]:
    """0, inside the magic, then inside the header, in the middle and right after (a cut at
    a record boundary) of: the header, the first two chunks and the last one with their
    message indexes, and the first record of each kind after them (metadata, data end, the
    summary's records, the footer)."""
    chunks = [i for i, r in enumerate(layout) if r.name == 'chunk']
    chosen = [layout[0]]
    for i in chunks[:2] + chunks[-1:]:
        chosen.append(layout[i])
        chosen += [r for r in layout[i + 1:i + 4] if r.name == 'message_index']
    kinds = {'chunk', 'message_index'}
    for record in layout[chunks[1] + 1:]:
        if record.name not in kinds:
            kinds.add(record.name)
            chosen.append(record)
    offsets = {0, 1, 7, 8, size - 8, size - 1}
    for record in chosen:
        offsets |= {record.offset + 1, record.offset + 9 + record.length // 2, record.end}
    return sorted(o for o in offsets if o < size)


def _expected_cut_message(layout: list, cut: int) -> str:
    if cut == 0:
        return 'empty file (0 bytes)'
    if cut < 8:
        return 'inside the MCAP magic'
    data_end = next(r for r in layout if r.name == 'data_end')
    if cut >= data_end.end:
        return 'cut short in the summary section'
    return 'cut short'


def test_cut_offsets_cover_every_kind_of_record(healthy, layout) -> None:
    names = {r.name for r in layout}
    assert {'header', 'chunk', 'message_index', 'data_end', 'statistics', 'chunk_index',
            'footer'} <= names
    assert sum(r.name == 'chunk' for r in layout) >= 5
    offsets = _cut_offsets(layout, mcap_of(healthy).stat().st_size)
    assert len(offsets) > 40
    cut_kinds = {r.name for r in layout for o in offsets if r.offset < o <= r.end}
    assert {'header', 'chunk', 'message_index', 'data_end', 'statistics', 'chunk_index',
            'footer', 'metadata'} <= cut_kinds


def test_bags_cut_short_anywhere_are_refused_in_one_line_and_repaired(
        healthy, layout, tmp_path, capsys) -> None:
    """A bag cut short at every record boundary and inside every record (a killed recorder,
    a full disk): info, play and report say so in one line naming the bag, exit 1, point at
    repair where it helps; repair keeps exactly the messages of the complete chunks (as the
    mcap package's StreamReader counts them), keeps the cut file as .broken, and the result
    passes every check.  A file cut inside its magic holds nothing: repair refuses it and
    leaves it as it is."""
    data = mcap_of(healthy).read_bytes()
    for cut in _cut_offsets(layout, len(data)):
        bag = tmp_path / f'cut{cut}'
        bag.mkdir()
        path = bag / f'cut{cut}_0.mcap'
        path.write_bytes(data[:cut])
        shutil.copy(healthy / 'metadata.yaml', bag / 'metadata.yaml')
        expected = _expected_cut_message(layout, cut)
        for argv in (('bag', 'info'), ('play',), ('report',)):
            code, _, err = timo(capsys, *argv, bag)
            line = one_line(err, ' '.join(argv))
            assert code == 1, (cut, argv, err)
            assert expected in line and str(bag) in line, (cut, argv, line)
            assert ('timo bag repair' in line) == (cut >= 8), (cut, argv, line)
        code, out, err = timo(capsys, 'bag', 'repair', bag)
        if cut < 8:
            assert code == 1 and 'nothing was changed' in one_line(err, 'bag repair')
            assert path.read_bytes() == data[:cut]
            continue
        assert code == 0, (cut, err)
        recoverable = count_messages(path.with_name(path.name + '.broken'))
        assert path.with_name(path.name + '.broken').read_bytes() == data[:cut]
        assert count_messages(path) == recoverable, cut
        assert f'{recoverable} messages kept' in out, (cut, out)
        code, out, err = timo(capsys, 'bag', 'info', bag)
        assert code == 0 and f'Messages:          {recoverable}' in out, (cut, err)


# --- bags damaged -------------------------------------------------------------------------

def _chunks(layout: list) -> list:
    return [r for r in layout if r.name == 'chunk']


def test_a_flipped_chunk_is_named_with_its_place_and_what_it_held(healthy, layout, tmp_path,
                                                                  capsys) -> None:
    """64 flipped bytes inside a chunk's compressed data, for the first, a middle and the
    last chunk: no reader takes the bag; the message names the chunk's byte offset, its time
    range and the messages per topic it held (the mcap package decodes the original chunk
    for the oracle)."""
    chunks = _chunks(layout)
    for index in (0, len(chunks) // 2, len(chunks) - 1):
        chunk = chunks[index]
        bag = copy_bag(healthy, tmp_path / f'flip{index}')
        flip(mcap_of(bag), chunk.offset + 9 + 44 + (chunk.length - 44) // 2 - 32)
        held = chunk_message_count(mcap_of(healthy), chunk)
        for argv in (('bag', 'info'), ('play',), ('report',)):
            code, _, err = timo(capsys, *argv, bag)
            line = one_line(err, ' '.join(argv))
            assert code == 1, (argv, err)
            for part in (f'damaged chunk at byte {chunk.offset}', 'log time',
                         f'it held {held} messages', TOPICS[0], TOPICS[1],
                         f'run `timo bag repair {bag}`'):
                assert part in line, (argv, part, line)


def test_repair_drops_and_counts_a_damaged_chunk_and_analysis_says_the_input_is_incomplete(
        healthy, layout, tmp_path, capsys) -> None:
    """Repair does not launder the damaged chunk: its messages are dropped and counted, the
    rest kept bit for bit; the report of the repaired bag warns that the input is incomplete
    and records it in its metrics."""
    chunk = _chunks(layout)[2]
    held = chunk_message_count(mcap_of(healthy), chunk)
    bag = copy_bag(healthy, tmp_path / 'flipped')
    flip(mcap_of(bag), chunk.offset + 9 + 60)
    code, out, err = timo(capsys, 'bag', 'repair', bag)
    assert code == 0, err
    assert f'dropped {held} messages' in out and f'{2 * PERIODS - held} messages kept' in out
    assert count_messages(mcap_of(bag)) == 2 * PERIODS - held
    assert timo(capsys, 'bag', 'info', bag)[0] == 0
    custom = yaml.safe_load((bag / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']['custom_data']
    assert custom['timo_recorder.stamp_gaps'] == (
        '{"boundary_state": 0, "clock": 0, "command": 0}')        # the recorder's notes kept
    assert sum(json.loads(custom['timo_recorder.repair'])['dropped_messages'].values()) == held
    code, out, err = timo(capsys, 'report', bag, '--out', tmp_path / 'report')
    assert code == 0, err
    assert 'WARNING' in err and 'incomplete' in err and 'were dropped' in err
    run = json.loads((tmp_path / 'report' / 'metrics.json').read_text())['runs']['closed loop']
    assert run['input_complete'] is False and run['input_missing_samples'] == held
    assert 'Incomplete input' in (tmp_path / 'report' / 'metrics.md').read_text()


def _flip_case(layout: list, kind: str) -> tuple[int, int, str]:
    """(offset, bytes, message) of a flip in a record of this kind."""
    record = next(r for r in layout if r.name == kind)
    if kind == 'chunk':                   # the header's message_start_time: not in the CRC
        return record.offset + 9, 1, 'its header says log time'
    if kind == 'message_index':
        return record.offset + 9 + 6, 1, 'the message index at byte'
    if kind == 'statistics':
        return record.offset + 9, 1, 'summary section CRC mismatch'
    if kind == 'footer':                  # summary_start: the summary is looked for elsewhere
        return record.offset + 9 + 2, 1, 'summary'
    raise AssertionError(kind)


@pytest.mark.parametrize('kind', ['chunk', 'message_index', 'statistics', 'footer'])
def test_a_flip_outside_the_chunk_contents_is_noticed(kind, healthy, layout, tmp_path,
                                                      capsys) -> None:
    """Where the chunk CRC does not reach: a chunk's header, a message index, the summary,
    the footer.  Noticed, named, refused; repair rebuilds a bag that passes."""
    offset, count, message = _flip_case(layout, kind)
    bag = copy_bag(healthy, tmp_path / kind)
    flip(mcap_of(bag), offset, count)
    for argv in (('bag', 'info'), ('play',), ('report',)):
        code, _, err = timo(capsys, *argv, bag)
        assert code == 1 and message in one_line(err, ' '.join(argv)), (argv, err)
    assert timo(capsys, 'bag', 'repair', bag)[0] == 0
    code, out, err = timo(capsys, 'bag', 'info', bag)
    assert code == 0 and f'Messages:          {2 * PERIODS}' in out, err


def test_a_second_repair_never_overwrites_the_first_backup(healthy, layout, tmp_path,
                                                           capsys) -> None:
    bag = copy_bag(healthy, tmp_path / 'twice')
    path = mcap_of(bag)
    flip(path, _chunks(layout)[1].offset + 70)
    first = path.read_bytes()
    assert timo(capsys, 'bag', 'repair', bag)[0] == 0
    assert timo(capsys, 'bag', 'repair', bag)[1].count('nothing to repair') == 1
    flip(path, 200)                          # damaged again
    second = path.read_bytes()
    assert timo(capsys, 'bag', 'repair', bag)[0] == 0
    assert path.with_name(path.name + '.broken').read_bytes() == first
    assert path.with_name(path.name + '.broken.1').read_bytes() == second
    assert (bag / 'metadata.yaml.broken').exists() and (bag / 'metadata.yaml.broken.1').exists()
    custom = yaml.safe_load((bag / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']['custom_data']
    assert json.loads(custom['timo_recorder.repair'])['repairs'] == 2
    code, out, _ = timo(capsys, 'bag', 'repair', '--no-backup', copy_bag(
        bag, tmp_path / 'nobackup'))
    assert code == 0 and 'nothing to repair' in out


def test_no_backup_is_kept_only_on_the_explicit_flag(healthy, layout, tmp_path,
                                                     capsys) -> None:
    bag = copy_bag(healthy, tmp_path / 'nobackup')
    flip(mcap_of(bag), _chunks(layout)[1].offset + 70)
    assert timo(capsys, 'bag', 'repair', '--no-backup', bag)[0] == 0
    assert not list(bag.glob('*.broken*'))


# --- files that are no bag, foreign bags, metadata -----------------------------------------

def _bag_with_file(tmp_path: Path, name: str, content: bytes) -> Path:
    bag = tmp_path / name
    bag.mkdir()
    (bag / f'{name}_0.mcap').write_bytes(content)
    return bag


def test_files_that_are_not_bags_are_refused_and_left_as_they_are(tmp_path, capsys) -> None:
    cases = [
        (_bag_with_file(tmp_path, 'zero', b''), 'empty file (0 bytes)'),
        (_bag_with_file(tmp_path, 'random', os.urandom(4096)), 'not an MCAP file'),
        (_bag_with_file(tmp_path, 'text', b'/**/timo_plant:\n  ros__parameters: {}\n'),
         'not an MCAP file'),
        (write_foreign_mcap(tmp_path / 'foreign.mcap'), 'not a ROS 2 bag'),
        (tmp_path / 'missing', 'no such bag'),
        (tmp_path / 'empty_directory', 'no .mcap file in this directory'),
    ]
    (tmp_path / 'empty_directory').mkdir()
    for bag, message in cases:
        before = {p: p.read_bytes() for p in (bag.rglob('*') if bag.is_dir() else [bag])
                  if p.is_file()}
        for argv in (('bag', 'info'), ('play',), ('report',), ('bag', 'repair')):
            code, out, err = timo(capsys, *argv, bag)
            line = one_line(err, ' '.join(argv))
            assert code == 1 and message in line and str(bag) in line, (bag, argv, err)
            assert 'timo bag repair' not in line.split('nothing')[0] or argv[-1] == 'repair'
        after = {p: p.read_bytes() for p in (bag.rglob('*') if bag.is_dir() else [bag])
                 if p.is_file()}
        assert after == before, bag            # repair replaced nothing with an empty bag


METADATA_CASES = [
    ('missing', None, 'metadata.yaml is missing'),
    ('not YAML', b'rosbag2_bagfile_information: [\n', 'not rosbag2 metadata (not YAML'),
    ('binary', b'\xff\xfe\x00\x01garbage', 'not rosbag2 metadata (not a text file)'),
    ('another structure', b'- 1\n- 2\n', 'has no rosbag2_bagfile_information'),
    ('another bag', None, 'metadata.yaml says 3 messages'),
    ('a missing file', None, 'metadata.yaml lists other_0.mcap, which is missing'),
]


@pytest.mark.parametrize('name, content, message', METADATA_CASES,
                         ids=[case[0] for case in METADATA_CASES])
def test_a_missing_or_wrong_metadata_yaml_is_named_and_repaired(
        name, content, message, healthy, tmp_path, capsys) -> None:
    bag = copy_bag(healthy, tmp_path / 'meta')
    metadata = bag / 'metadata.yaml'
    original = mcap_of(bag).read_bytes()
    if name == 'missing':
        metadata.unlink()
    elif name == 'another bag':
        document = yaml.safe_load(metadata.read_text())
        document['rosbag2_bagfile_information']['message_count'] = 3
        metadata.write_text(yaml.safe_dump(document))
    elif name == 'a missing file':
        document = yaml.safe_load(metadata.read_text())
        document['rosbag2_bagfile_information']['relative_file_paths'].append('other_0.mcap')
        metadata.write_text(yaml.safe_dump(document))
    else:
        metadata.write_bytes(content)
    wrong = metadata.read_bytes() if metadata.exists() else None
    for argv in (('bag', 'info'), ('play',), ('report',)):
        code, _, err = timo(capsys, *argv, bag)
        line = one_line(err, ' '.join(argv))
        assert code == 1 and message in line and 'timo bag repair' in line, (argv, err)
    assert timo(capsys, 'bag', 'repair', bag)[0] == 0
    assert mcap_of(bag).read_bytes() == original       # the MCAP file was sound: untouched
    if wrong is not None:
        assert (bag / 'metadata.yaml.broken').read_bytes() == wrong
    code, out, err = timo(capsys, 'bag', 'info', bag)
    assert code == 0 and f'Messages:          {2 * PERIODS}' in out, err


# --- other verbs' ordinary mistakes ---------------------------------------------------------

def test_record_refuses_to_record_over_anything(healthy, tmp_path, capsys) -> None:
    """Before any node starts: an existing bag, a file, a path under a file; the bag and the
    file are left as they were."""
    afile = tmp_path / 'notes.txt'
    afile.write_text('keep me')
    before = {p: p.read_bytes() for p in healthy.iterdir()}
    for output, message in ((healthy, 'exists and is not empty'), (afile, 'is a file'),
                            (afile / 'bag', 'is a file, so the bag directory')):
        code, _, err = timo(capsys, 'record', '--output', output)
        assert code == 2 and message in one_line(err, 'record'), err
    assert {p: p.read_bytes() for p in healthy.iterdir()} == before
    assert afile.read_text() == 'keep me'
    for argv, message in ((('--domain', '300'), '--domain 300'),
                          (('--chunk-size', '0'), '--chunk-size 0'),
                          (('--topics', 'tip'), "topics = ['tip'] not known"),
                          (('--namespace', 'a b'), 'Invalid namespace')):
        code, _, err = timo(capsys, 'record', '--output', tmp_path / 'new', *argv)
        assert code == 2 and message in one_line(err, 'record'), err
    assert not (tmp_path / 'new').exists()


@pytest.mark.parametrize('domain', ['233', '-5'])
def test_demo_refuses_a_domain_dds_has_not(domain, tmp_path, capsys, monkeypatch) -> None:
    """Before any node starts and before anything is written (Fast DDS would fail to create
    the participant in every node, and the demo would report three crashed processes)."""
    monkeypatch.chdir(tmp_path)
    code, _, err = timo(capsys, 'demo', '--domain', domain, '--out', 'never_bags')
    assert code == 2 and f'--domain {domain} is out of range' in one_line(err, 'demo'), err
    assert '0 to 232' in err and not (tmp_path / 'never_bags').exists()


@pytest.mark.parametrize('argv, message', [
    (('topic', 'echo', 'bad name!'), 'Invalid topic name'),
    (('topic', 'echo', '/a//b'), "must not contain repeated '/'"),
    (('topic', 'echo', '/x', 'no_pkg/msg/Nope'), 'is not installed'),
    (('topic', 'echo', '/x', 'sensor_msgs/msg/JointState', '--field', 'header.nope'),
     "Header has no field 'nope'"),
    (('topic', 'echo', '/x', '--count', '0'), '--count 0'),
    (('topic', 'hz', 'x y'), 'Invalid topic name'),
    (('play', 'BAG', '--rate', '0'), '--rate 0'),
    (('play', 'BAG', '--namespace', '1abc'), 'Invalid namespace'),
    (('play', 'BAG', '--topics', '/nope'), 'not in the bag: /nope'),
    (('report', 'BAG', 'BAG', '--label', 'one'), '1 --label for 2 bags: give one per bag'),
    (('report', 'BAG', '--out', 'FILE'), 'exists and is not a directory'),
    (('sim', '--out', '.'), 'is a directory, not a file name'),
    (('stability', '--estimates', '1,2,x'), 'must be 5 numbers'),
    (('twin', '--namespace', 'a b', '--set', 'timo_plant.duration=0.001'),
     'Invalid namespace'),
])
def test_ordinary_mistakes_on_the_command_line(argv, message, healthy, tmp_path, capsys,
                                               monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / 'FILE').write_text('x')
    argv = [str(healthy) if a == 'BAG' else a for a in argv]
    code, _, err = timo(capsys, *argv)
    command = ' '.join(argv[:2]) if argv[0] in ('topic', 'bag') else argv[0]
    assert code == 2 and message in one_line(err, command), err


# --- as a user runs it ----------------------------------------------------------------------

def _timo_process(*argv) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'timo_cli.cli', *map(str, argv)],
                          capture_output=True, text=True, timeout=120)


def test_the_installed_command_prints_one_line_and_no_traceback(healthy, layout,
                                                                tmp_path) -> None:
    """The same refusals from a real ``timo`` process (the interpreter's own error path)."""
    damaged = copy_bag(healthy, tmp_path / 'damaged')
    flip(mcap_of(damaged), _chunks(layout)[1].offset + 70)
    cut = _bag_with_file(tmp_path, 'cut', mcap_of(healthy).read_bytes()[:5000])
    binary = tmp_path / 'binary.yaml'
    binary.write_bytes(MAGIC + b'\x00\xff')
    cases = [(('play', damaged), 1, 'damaged chunk at byte'),
             (('report', cut), 1, 'cut short'),
             (('bag', 'info', cut), 1, 'cut short'),
             (('sim', '--scenario', binary, '--out', tmp_path / 'x.npz'), 2,
              f'{binary}: not a text file'),
             (('sim', '--set', 'timo_plant.tip_mass=3', '--out', tmp_path / 'x.npz'), 2,
              "'tip_mass' to '3' of type 'INTEGER'")]
    for argv, code, message in cases:
        result = _timo_process(*argv)
        assert result.returncode == code, (argv, result.stderr)
        assert 'Traceback' not in result.stderr, result.stderr
        errors = [line for line in result.stderr.splitlines() if line.startswith('timo ')]
        assert len(errors) == 1 and message in errors[0], (argv, result.stderr)


def test_stability_refuses_a_grid_too_large_for_its_dense_model(tmp_path, capsys,
                                                                monkeypatch) -> None:
    """The plant runs to 10000 segments; the linearised loop is dense (size 4N+2), so beyond
    1000 segments timo stability names the limit instead of running out of memory."""
    from timo_sim_node.core.discretisation import MAX_LINEAR_MODEL_SEGMENTS

    monkeypatch.chdir(tmp_path)
    # a grid that large needs a step below its stability bound
    code, _, err = timo(capsys, 'stability', '--set',
                        f'timo_plant.segments={MAX_LINEAR_MODEL_SEGMENTS + 1}', '--set',
                        'timo_plant.time_step=1e-7', '--set', 'timo_plant.control_period=1e-4',
                        '--set', 'timo_controller.control_period=1e-4')
    line = one_line(err, 'stability')
    assert code == 2 and f'segments = {MAX_LINEAR_MODEL_SEGMENTS + 1} is out of range' in line
    assert f'2 to {MAX_LINEAR_MODEL_SEGMENTS}' in line


@pytest.mark.ros
def test_nodes_name_the_parameters_they_were_given_and_do_not_declare(capfd,
                                                                      tmp_path) -> None:
    """rclpy ignores a parameter a node does not declare (the node runs its default): each
    node says so once at start-up, with the declared name it was probably meant to be."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from timo_controller_node.controller_node import ControllerNode
    from timo_recorder.record_node import RecorderNode
    from timo_sim_node.plant_node import PlantNode

    (tmp_path / 'file').write_text('x')
    context = Context()
    rclpy.init(context=context, domain_id=231)
    try:
        for cls, typo, meant, extra in ((PlantNode, 'tip_mas', 'tip_mass', {}),
                                        (ControllerNode, 'k55', 'k5', {}),
                                        (RecorderNode, 'chunk_sise', 'chunk_size',
                                         {'output': str(tmp_path / 'file' / 'bag')})):
            overrides = [Parameter(typo, value=1.0)] + [Parameter(k, value=v)
                                                        for k, v in extra.items()]
            try:
                node = cls(context=context, parameter_overrides=overrides)
            except (OSError, ValueError):
                node = None                    # the recorder refuses the output after warning
            if node is not None:
                assert not node.has_parameter(typo)
                node.destroy_node()
            err = capfd.readouterr().err
            assert f'does not declare: {typo} (did you mean {meant}?)' in err, err
    finally:
        rclpy.shutdown(context=context)
