"""The ECU runtime: clocks, the fixed-rate scheduler and the cycle around the pure step."""
