"""tval ECU: torque vectoring for active learning of the road's friction."""

__version__ = "0.1.0"
