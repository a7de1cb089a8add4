"""timo_msgs_py.fastdds: the Fast DDS profile every twin process starts with, and when the
user's own configuration wins.  (What the sizing buys is shown end to end with real processes
in tests/test_recorder.py: a recorder stopped while the loop runs 300 periods on loses
nothing, with a negative control.)"""
from __future__ import annotations

import fcntl
import os
import time
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

from timo_msgs_py import fastdds

NS = '{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}'


def test_profile_sizes_shared_memory_and_keeps_udp() -> None:
    root = ElementTree.fromstring(fastdds.profiles_xml(1 << 20, 4096, 7000))
    transports = {d.find(f'{NS}transport_id').text: d
                  for d in root.iter(f'{NS}transport_descriptor')}
    shm = transports['timo_shm']
    assert shm.find(f'{NS}type').text == 'SHM'
    assert int(shm.find(f'{NS}segment_size').text) == 1 << 20
    assert int(shm.find(f'{NS}port_queue_capacity').text) == 4096
    assert int(shm.find(f'{NS}healthy_check_timeout_ms').text) == 7000
    assert transports['timo_udpv4'].find(f'{NS}type').text == 'UDPv4'
    participant = root.find(f'{NS}participant')
    assert participant.get('is_default_profile') == 'true'
    used = [t.text for t in participant.iter(f'{NS}transport_id')]
    assert used == ['timo_shm', 'timo_udpv4']
    assert participant.find(f'{NS}rtps/{NS}useBuiltinTransports').text == 'false'


@pytest.mark.parametrize('name, value, message', [
    ('segment_bytes', 1000, 'segment_bytes = 1000 must be at least 65536'),
    ('port_queue_capacity', 0, 'port_queue_capacity = 0 must be at least 1'),
    ('healthy_check_timeout_ms', 0, 'healthy_check_timeout_ms = 0 must be at least 1'),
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


def _old(path: Path, text: str = 'x') -> Path:
    path.write_text(text)
    os.utime(path, (time.time() - 60, time.time() - 60))
    return path


def test_zombies_are_the_files_whose_lock_nobody_holds(tmp_path) -> None:
    """Fake /dev/shm: the test holds the locks of the 'live' files (flock, as Fast DDS)."""
    live_segment = _old(tmp_path / 'fastrtps_00000000000000aa')
    live_lock = _old(tmp_path / 'fastrtps_00000000000000aa_el')
    dead_segment = _old(tmp_path / 'fastrtps_00000000000000bb')
    dead_lock = _old(tmp_path / 'fastrtps_00000000000000bb_el')
    young_segment = tmp_path / 'fastrtps_00000000000000cc'
    young_segment.write_text('x')
    young_lock = tmp_path / 'fastrtps_00000000000000cc_el'
    young_lock.write_text('x')                       # just made, not locked yet: left alone
    dead_port = _old(tmp_path / 'fastrtps_port7011')
    dead_port_lock = _old(tmp_path / 'fastrtps_port7011_el')
    dead_port_mutex = _old(tmp_path / 'sem.fastrtps_port7011_mutex')
    lockless_port = _old(tmp_path / 'fastrtps_port7013')
    lockless_mutex = _old(tmp_path / 'sem.fastrtps_port7013_mutex')
    live_port = _old(tmp_path / 'fastrtps_port7015')
    live_port_lock = _old(tmp_path / 'fastrtps_port7015_sl')
    other = _old(tmp_path / 'lttng-ust-wait-6')
    held = [open(live_lock, 'ab'), open(live_port_lock, 'ab')]
    try:
        fcntl.flock(held[0], fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.flock(held[1], fcntl.LOCK_SH | fcntl.LOCK_NB)
        zombies = set(fastdds.zombie_files(tmp_path))
        assert zombies == {dead_segment, dead_lock, dead_port, dead_port_lock, dead_port_mutex,
                           lockless_port, lockless_mutex}
        assert set(fastdds.zombie_files(tmp_path, min_age_s=0)) == zombies | {young_segment,
                                                                               young_lock}
        removed, _ = fastdds.remove_zombies(tmp_path)
        assert removed == len(zombies)
        assert set(tmp_path.iterdir()) == {live_segment, live_lock, young_segment, young_lock,
                                           live_port, live_port_lock, other}
    finally:
        for stream in held:
            stream.close()


def test_timo_shm_lists_and_cleans(tmp_path, capsys) -> None:
    from timo_cli.cli import main
    _old(tmp_path / 'fastrtps_00000000000000bb', 'x' * 10000)
    _old(tmp_path / 'fastrtps_00000000000000bb_el')
    assert main(['shm', 'list', '--directory', str(tmp_path)]) == 0
    listed = capsys.readouterr().out
    assert 'fastrtps_00000000000000bb_el' in listed and 'total 0.0' in listed
    assert main(['shm', 'clean', '--directory', str(tmp_path)]) == 0
    assert 'removed 2 files' in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []
    assert main(['shm', 'clean', '--min-age', '-1', '--directory', str(tmp_path)]) == 2
    assert '--min-age = -1.0 must be >= 0' in capsys.readouterr().err


_PARTICIPANT = '''
import sys
from timo_msgs_py import runtime
runtime.init()
import rclpy
node = rclpy.create_node('shm_owner')
print('ready', flush=True)
sys.stdin.read()                                  # until the test closes stdin
node.destroy_node()
rclpy.shutdown()
'''


@pytest.mark.ros
@pytest.mark.serial          # it diffs /dev/shm: another test's processes must not write there
def test_a_killed_process_leaves_zombies_a_live_one_does_not() -> None:
    """Real Fast DDS processes: the files a SIGKILLed participant leaves are found, those of a
    live one are not."""
    import subprocess
    import sys

    from graph_support import graph_env, next_domain_id
    env = graph_env(next_domain_id())
    before = set(fastdds.SHM_DIRECTORY.iterdir())
    live = subprocess.Popen([sys.executable, '-c', _PARTICIPANT], env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert live.stdout.readline().strip() == 'ready'
        live_files = set(fastdds.SHM_DIRECTORY.iterdir()) - before
        killed = subprocess.Popen([sys.executable, '-c', _PARTICIPANT], env=env,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert killed.stdout.readline().strip() == 'ready'
        killed_files = set(fastdds.SHM_DIRECTORY.iterdir()) - before - live_files
        assert any(p.name.startswith('fastrtps_port') for p in killed_files), killed_files
        assert not set(fastdds.zombie_files(min_age_s=0)) & (live_files | killed_files)
        killed.kill()
        killed.wait()
        zombies = set(fastdds.zombie_files(min_age_s=0))
        left = {p for p in killed_files if p.exists()}
        assert left and left <= zombies, (left, zombies)
        assert not zombies & live_files
        for path in left:
            path.unlink()
    finally:
        live.stdin.close()                        # a normal exit: Fast DDS removes its files
        if live.wait(timeout=30) != 0:
            live.kill()
    # ... all but a port another process had opened: a normal exit does not remove a port
    # file still mapped by a peer (seen for fastrtps_port7000, shared by every participant,
    # when the killed peer held it); what is left is then a port without a lock file, which
    # zombie_files reports, so ``timo shm clean`` finds everything the two processes left.
    left = {path for path in live_files if path.exists()}
    assert all(fastdds._PORT.match(path.name) or path.name.startswith('sem.')
               for path in left), left
    assert left <= set(fastdds.zombie_files(min_age_s=0)), left
    for path in left:
        path.unlink()
