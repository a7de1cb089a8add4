"""The main job end to end: `timo demo` over the real graph (plant, controller and recorder as
three processes), then the bags and the report are checked against the in-process runs."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from graph_support import graph_env, next_domain_id

from timo_analysis.analysis import load_bag
from timo_analysis.report import metrics_from_arrays
from timo_offline.closed_loop import run_scenario
from timo_offline.scenario import load_scenario

pytestmark = pytest.mark.ros
DURATION = 1.0


def _comparable(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if isinstance(v, (int, float)) and k != 'duration'}


def test_demo_records_both_loops_and_reports_what_the_in_process_runs_give(tmp_path) -> None:
    env = graph_env(next_domain_id())
    result = subprocess.run(
        [sys.executable, '-m', 'timo_cli.cli', 'demo', '--out', str(tmp_path),
         '--set', f'timo_plant.duration={DURATION}'],
        capture_output=True, text=True, timeout=240, env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    assert 'report:' in result.stdout and 'closed loop' in result.stderr
    scenario = load_scenario(overrides=(f'timo_plant.duration={DURATION}',))
    report = json.loads((tmp_path / 'paper_report' / 'metrics.json').read_text())
    for label, open_loop in (('open loop', True), ('closed loop', False)):
        bag = tmp_path / f"paper_{label.replace(' ', '_')}"
        assert (bag / 'metadata.yaml').is_file() and (bag / f'{bag.name}_0.mcap').is_file()
        arrays = load_bag(bag).arrays()
        reference = run_scenario(scenario, open_loop=open_loop)
        # every period is in the bag, bit for bit
        assert np.array_equal(arrays['measurement'], reference['measurement'])
        if not open_loop:
            assert np.array_equal(arrays['u'], reference['u'])
            assert np.array_equal(arrays['K_hat'], reference['K_hat'])
        bag_metrics = report['runs'][label]
        expected = metrics_from_arrays(reference, scenario.gains.theta_desired)
        for key, value in _comparable(expected).items():
            got = bag_metrics[key]
            assert got == pytest.approx(value, rel=1e-12, abs=1e-15) or (
                math.isnan(value) and got is None), key
    figures = sorted((tmp_path / 'paper_report').glob('*.png'))
    assert len(figures) >= 11
    for figure in figures:
        assert os.path.getsize(figure) > 10_000
