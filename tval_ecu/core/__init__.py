"""The ECU's pure numerical core: no CAN, no clocks, no logging."""
