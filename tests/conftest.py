"""Shared test set-up: floating-point trouble in numpy is a failure, not a warning; the test
support modules of this folder (graph_support, exact_modes, ...) are importable; at the end
the Fast DDS shared-memory files of the processes the tests killed are removed (about 9 MB
of RAM each, in /dev/shm, otherwise until reboot)."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture(autouse=True)
def _numpy_errors_raise():
    with np.errstate(over='raise', invalid='raise', divide='raise'):
        yield


def pytest_sessionfinish(session, exitstatus) -> None:
    from timo_msgs_py import fastdds
    fastdds.remove_zombies(min_age_s=2.0)
