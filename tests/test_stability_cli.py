"""`timo stability`: the report a user gets on the command line, in text and JSON."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _timo(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'timo_cli.cli', *args],
                          capture_output=True, text=True, timeout=120)


def test_paper_gains_fail_condition_44() -> None:
    """For the paper's gains k5 = 1 < EI/2 = 5: (44) fails with margin −4; the linearised FD
    loop (estimates frozen at the true values) is nevertheless stable, if barely damped."""
    result = _timo('stability', '--json')
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    k5 = next(c for c in report['conditions'] if c['name'] == 'k5 - EI/2')
    assert k5['equation'] == '(44)' and not k5['holds']
    assert k5['value'] == pytest.approx(-4.0)
    assert report['all_hold'] is False and report['decay_rate'] is None
    loop = report['linearised_closed_loop']
    assert loop['segments'] == 20 and len(loop['eigenvalues']) == 2 * (2 * 20 + 1)
    assert loop['decay_rate'] > 0.0
    text = _timo('stability')
    assert text.returncode == 0 and 'FAILS' in text.stdout and '(44)' in text.stdout


def test_conforming_gains_hold_everywhere() -> None:
    """k3 = 800, k5 = 10 (timo_controller_node.core.stability.conforming_gains) satisfy all."""
    result = _timo('stability', '--json', '--set', 'timo_controller.k3=800.0',
                   '--set', 'timo_controller.k5=10.0')
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report['all_hold'] is True
    assert report['decay_rate'] > 0.0 and report['c'] > 0.0
    assert report['ultimate_bound_angle_error'] > 0.0


def test_bad_scenario_is_refused() -> None:
    """With the controller node's reason: -1 is an integer, k5 a double (rclpy refuses it);
    -1.0 is outside k5's declared range [0, inf]."""
    result = _timo('stability', '--set', 'timo_controller.k5=-1')
    assert result.returncode == 2
    assert "Trying to set parameter 'k5' to '-1' of type 'INTEGER'" in result.stderr
    result = _timo('stability', '--set', 'timo_controller.k5=-1.0')
    assert result.returncode == 2 and 'Parameter k5 out of range' in result.stderr
