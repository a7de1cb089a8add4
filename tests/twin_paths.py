"""Support for the tests that run one controller through several paths (issue 25, part 6):
``timo twin`` as a user runs it, and the comparison of its bag with an offline record.

The bag is read by the analysis reader (``load_bag``); the offline record is what
``closed_loop.run_scenario`` or ``batch_loop.run_compiled`` returned, or ``timo sim`` wrote.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from timo_analysis.analysis import load_bag

#: The paper's adaptive estimates of a paper run (its controller_state), as load_bag names them.
PAPER_STATE = ('K_hat', 'M_hat', 'EI_hat', 'J_hat', 'Ih_hat', 'D_hat', 'e', 'zeta')


def timo_twin(env: dict[str, str], tmp_path: Path, layout: str, *args: str,
              timeout: float = 300) -> subprocess.CompletedProcess:
    """``timo twin --layout LAYOUT --quiet --log-dir ... ARGS`` in its own process."""
    return subprocess.run(
        [sys.executable, '-m', 'timo_cli.cli', 'twin', '--layout', layout, '--quiet',
         '--log-dir', str(tmp_path / f'logs_{layout}'), *args],
        env=env, capture_output=True, text=True, timeout=timeout)


def assert_bag_equals_record(bag: Path, record: dict, periods: int) -> dict:
    """The bag's boundary_state and command equal the record's measurement and (u, γ1, γ2)
    bit for bit on every one of the ``periods + 1`` stamps t_k = k Tc, and its stamps are the
    record's; for a paper run its adaptive estimates too.  Returns the bag's arrays."""
    arrays = load_bag(bag).arrays()
    rows = periods + 1
    assert arrays['measurement'].shape == (rows, 10), arrays['measurement'].shape
    assert record['measurement'].shape == (rows, 10), record['measurement'].shape
    stamps = np.round(arrays['t'] * 1e9).astype(np.int64)
    assert np.array_equal(stamps, np.round(record['t'] * 1e9).astype(np.int64))
    same = np.all(arrays['measurement'] == record['measurement'], axis=1)
    assert same.all(), f'first measurement that differs: row {np.argmin(same)} of {rows}'
    assert np.array_equal(arrays['measurement'], record['measurement'])
    for name in ('u', 'gamma1', 'gamma2'):
        assert np.array_equal(arrays[name], record[name]), name
    for name in PAPER_STATE:
        if name in arrays:
            assert np.array_equal(arrays[name], record[name]), name
    return arrays
