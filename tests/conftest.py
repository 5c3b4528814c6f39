"""Shared fixtures."""

import pytest

import digital_clay


@pytest.fixture
def pin():
    """A fresh single-pin twin of the 5x5 device."""
    return digital_clay.Device.simulated(rows=1, cols=1, device="gt-5x5", seed=0)
