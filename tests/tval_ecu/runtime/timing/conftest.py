"""``timing_strict`` tests assert the issue's budget on the machine they run on: they run
only when selected (``pytest -m timing_strict``), as a busy CI machine cannot hold them."""

import pytest


def pytest_collection_modifyitems(config, items):
    if "timing_strict" in (config.getoption("markexpr") or ""):
        return
    skip = pytest.mark.skip(reason="budget on target hardware: run with -m timing_strict")
    for item in items:
        if "timing_strict" in item.keywords:
            item.add_marker(skip)
