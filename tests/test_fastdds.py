"""timo_msgs_py.fastdds: the Fast DDS profile every twin process starts with, and when the
user's own configuration wins.  (What the sizing buys is shown end to end with real processes
in tests/test_recorder.py: a recorder stopped for 0.4 s loses nothing, with a negative control.)"""
from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

from timo_msgs_py import fastdds

NS = '{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}'


def test_profile_sizes_shared_memory_and_keeps_udp() -> None:
    root = ElementTree.fromstring(fastdds.profiles_xml(1 << 20, 4096))
    transports = {d.find(f'{NS}transport_id').text: d
                  for d in root.iter(f'{NS}transport_descriptor')}
    shm = transports['timo_shm']
    assert shm.find(f'{NS}type').text == 'SHM'
    assert int(shm.find(f'{NS}segment_size').text) == 1 << 20
    assert int(shm.find(f'{NS}port_queue_capacity').text) == 4096
    assert transports['timo_udpv4'].find(f'{NS}type').text == 'UDPv4'
    participant = root.find(f'{NS}participant')
    assert participant.get('is_default_profile') == 'true'
    used = [t.text for t in participant.iter(f'{NS}transport_id')]
    assert used == ['timo_shm', 'timo_udpv4']
    assert participant.find(f'{NS}rtps/{NS}useBuiltinTransports').text == 'false'


@pytest.mark.parametrize('name, value, message', [
    ('segment_bytes', 1000, 'segment_bytes = 1000 must be at least 65536'),
    ('port_queue_capacity', 0, 'port_queue_capacity = 0 must be at least 1'),
])
def test_bad_sizes_are_named(name, value, message) -> None:
    with pytest.raises(ValueError, match=message):
        fastdds.profiles_xml(**{name: value})


def test_configure_names_the_file_for_fast_dds(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    environ: dict[str, str] = {}
    assert 'segment 8 MiB, port queue 16384' in fastdds.configure(environ)
    path = Path(environ['FASTRTPS_DEFAULT_PROFILES_FILE'])
    assert path.read_text() == fastdds.profiles_xml()
    # a child of a twin process inherits the variable: still the twin's own profile
    assert 'segment 8 MiB' in fastdds.configure(dict(environ))


@pytest.mark.parametrize('setting', [
    {'FASTRTPS_DEFAULT_PROFILES_FILE': '/etc/mine.xml'},
    {'FASTDDS_DEFAULT_PROFILES_FILE': '/etc/mine.xml'},
    {'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'},
    {'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'},
])
def test_the_users_own_configuration_wins(setting, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    environ = dict(setting)
    message = fastdds.configure(environ)
    assert environ == setting, 'the environment was changed'
    assert message.startswith('Fast DDS profile left to the user') and \
        next(iter(setting)) in message


def test_a_profiles_file_in_the_working_directory_wins(tmp_path, monkeypatch) -> None:
    (tmp_path / fastdds.WORKING_DIRECTORY_PROFILES).write_text('<profiles/>')
    monkeypatch.chdir(tmp_path)
    environ = {'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp'}
    assert fastdds.WORKING_DIRECTORY_PROFILES in fastdds.configure(environ)
    assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in environ
