"""Keeps asammdf out of the vcan guest's processes (on their ``PYTHONPATH`` only).

python-can imports asammdf, and with it pandas, whenever ``can`` is imported, for its MF4
reader and writer; the guest never reads or writes MF4, and under emulation that import
alone takes tens of seconds per process. python-can treats this ImportError as MF4 not
being installed.
"""

raise ImportError("asammdf is not loaded in the vcan guest (tests/system/vcan/without_mf4)")
