"""CAN layer: the DBC codec, end-to-end protection, the receive monitor and bus access."""
