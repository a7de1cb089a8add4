"""The tools that make timing claims checkable: ``make test-stress`` (scripts/stress.py) and
the real-time bench's floor loop (bench/composed.py's FLOOR), each against what it must do.

* The stress target runs the given modules beside one busy loop per requested hog, as its
  own children, running (state R) while the tests run, and gone when it returns; its exit
  status says whether every run passed.
* The floor loop, on a schedule that cannot be met (work longer than the period), misses
  every period and falls behind by at least (work - period) a period: a known schedule, so
  the counts are exact on any machine, loaded or not.
"""
from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# A test run by the stress target: its siblings (the target's other children) include the
# requested number of busy loops, each running or runnable while this test runs.
SIBLING_HOGS = textwrap.dedent('''
    import os
    from pathlib import Path

    def _siblings():
        parent = os.getppid()
        for entry in Path('/proc').iterdir():
            if not entry.name.isdigit() or int(entry.name) == os.getpid():
                continue
            try:
                stat = (entry / 'stat').read_text()
                cmdline = (entry / 'cmdline').read_bytes().split(b'\\0')
            except OSError:
                continue
            fields = stat[stat.rindex(')') + 2:].split()
            if int(fields[1]) == parent:
                yield fields[0], cmdline

    def test_the_hogs_run_beside_this_test():
        hogs = [state for state, cmdline in _siblings()
                if b'-c' in cmdline and any(b'while True' in arg for arg in cmdline)]
        assert len(hogs) == {hogs}
        assert all(state in 'R' for state in hogs), hogs

    def test_{outcome}():
        assert {passes}
''')


def _hogs_of(stdout: str) -> list[int]:
    """The hogs' process ids the target printed."""
    match = re.search(r'test-stress: CPU hogs ([\d ]+)\n', stdout)
    assert match, stdout
    return [int(pid) for pid in match.group(1).split()]


def _alive(pid: int) -> bool:
    """``pid`` is a running process (not a zombie: the target waits for its hogs)."""
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return False
    return stat[stat.rindex(')') + 2] != 'Z'


def _stress(tmp_path: Path, runs: int, hogs: int, passes: bool) -> subprocess.CompletedProcess:
    test = tmp_path / 'test_beside_hogs.py'
    test.write_text(SIBLING_HOGS.format(hogs=hogs, outcome='passes' if passes else 'fails',
                                        passes=passes))
    return subprocess.run([sys.executable, str(REPO / 'scripts' / 'stress.py'), '--runs',
                           str(runs), '--hogs', str(hogs), str(test)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)


def test_stress_runs_every_run_beside_running_hogs_and_stops_them(tmp_path) -> None:
    result = _stress(tmp_path, runs=2, hogs=1, passes=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.count('beside 1 CPU hog(s)') == 2
    assert 'all 2 runs passed' in result.stdout
    hogs = _hogs_of(result.stdout)
    assert len(hogs) == 1 and not any(map(_alive, hogs))    # gone when it returns


def test_stress_fails_when_a_run_fails_and_still_stops_its_hogs(tmp_path) -> None:
    result = _stress(tmp_path, runs=1, hogs=2, passes=False)
    assert result.returncode == 1
    assert 'FAILED in run(s) [1] of 1' in result.stderr
    hogs = _hogs_of(result.stdout)
    assert len(hogs) == 2 and not any(map(_alive, hogs))


def test_stress_refuses_a_bad_count(tmp_path) -> None:
    result = subprocess.run([sys.executable, str(REPO / 'scripts' / 'stress.py'), '--runs',
                             '0'], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and '--runs = 0 must be >= 1' in result.stderr


def test_the_floor_loop_on_a_schedule_it_cannot_meet_misses_every_period() -> None:
    """Period 1 ms, work 2 ms, 40 periods: period k starts no earlier than k * 2 ms after t0
    and is due at k * 1 ms, so every period's work ends after the next is due (all missed)
    and the last starts at least 39 ms late."""
    composed = _load(REPO / 'bench' / 'composed.py', 'bench_composed')
    out = subprocess.run([sys.executable, '-c', composed.FLOOR, '0.04', '0.001', '0.002'],
                         capture_output=True, text=True, timeout=120).stdout
    match = re.search(r'FLOOR missed=(\d+) periods=(\d+) p99_us=(\d+) max_us=(\d+)', out)
    assert match, out
    missed, periods, p99, late_max = (int(g) for g in match.groups())
    assert periods == 40 and missed == 40
    assert late_max >= 39 * 1000 and p99 <= late_max


def test_the_ratio_to_the_floor_reads_a_floor_of_no_misses_as_one() -> None:
    composed = _load(REPO / 'bench' / 'composed.py', 'bench_composed')
    assert composed._ratio({'fraction': 0.01}, {'fraction': 0.02, 'periods': 1000}) == 0.5
    assert composed._ratio({'fraction': 0.01}, {'fraction': 0.0, 'periods': 1000}) == 10.0
