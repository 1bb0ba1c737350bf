"""Fixtures shared by the test packages."""

import can
import pytest


@pytest.fixture
def buses():
    """Two ends of one python-can virtual bus: (the ECU's, the bench's)."""
    ecu = can.Bus(interface="virtual", channel="app-test", preserve_timestamps=True)
    bench = can.Bus(interface="virtual", channel="app-test", preserve_timestamps=True)
    yield ecu, bench
    ecu.shutdown()
    bench.shutdown()
