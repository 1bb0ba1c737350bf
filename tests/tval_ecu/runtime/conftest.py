"""The runtime's tests build ECUs: the process is prepared as a program's entry point
prepares it (:func:`tval_ecu.runtime.process.prepare_process`)."""

import pytest

from tval_ecu.runtime.process import prepare_process


@pytest.fixture(autouse=True, scope="session")
def prepared_process():
    """This test process, prepared once (heap and BLAS settings)."""
    return prepare_process()
