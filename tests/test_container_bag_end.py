"""A composed twin's bag holds the run's end (issue 24: a recorder that says "fine" only when it
is, and is fine when the run was whole).

In the container the recorder takes the loop's topics through the in-process hand-off, all but
``link_marker`` (a visualization_msgs/Marker, published by rclpy) and ``diagnostics``, which
come over DDS.  The run's last ``link_marker`` arrived after the container's loop executor had
shut down and before the recorder's drain executor listened, so no event announced it and it
stayed unread: every composed bag called itself INCOMPLETE ("link_marker 1 of 51, 1 after its
last"), on every run, the same way.  The truth is the plant's own announcement (its final
status) and the in-process topics of the same bag.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from graph_support import graph_env, next_domain_id

from timo_recorder.record_node import read_report

pytestmark = pytest.mark.ros


def test_a_composed_bag_is_complete_to_the_runs_last_link_marker(tmp_path: Path) -> None:
    """``timo twin --record`` (composed, lock-step, 0.5 s): every profile topic holds the 51
    samples the plant announced, link_marker included, and the recorder calls the bag
    complete against the run's end."""
    bag = tmp_path / 'bag'
    done = subprocess.run([str(Path(sys.executable).parent / 'timo'), 'twin', '--set',
                           'timo_plant.duration=0.5', '--record', str(bag), '--quiet',
                           '--timeout', '120'], env=graph_env(next_domain_id()),
                          capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert 'INCOMPLETE' not in done.stderr, done.stderr[-2000:]
    report = read_report(bag)
    counts = {name.rsplit('/', 1)[-1]: n for name, n in report['counts'].items()}
    for name in ('deflection_profile', 'rotation_profile', 'energy', 'link_marker'):
        assert counts[name] == 51, (name, counts)
    assert report['completeness']['complete'] is True, report['completeness']
    assert report['completeness']['missing']['link_marker'] == 0
