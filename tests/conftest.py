"""Shared test set-up: floating-point trouble in numpy is a failure, not a warning."""
import numpy as np
import pytest


@pytest.fixture(autouse=True)
def _numpy_errors_raise():
    with np.errstate(over='raise', invalid='raise', divide='raise'):
        yield
