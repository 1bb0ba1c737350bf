import pytest
from cantools.autosar import compute_profile2_crc

from tval_ecu.can.e2e import (
    apply_e2e,
    check_crc,
    compute_crc,
    crc8_h2f,
    crc8_sae_j1850,
    read_counter,
)


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (b"123456789", 0xDF),
        (bytes([0x00, 0x00, 0x00, 0x00]), 0x12),
        (bytes([0xF2, 0x01, 0x83]), 0xC2),
        (bytes([0x0F, 0xAA, 0x00, 0x55]), 0xC6),
        (bytes([0xFF, 0xFF, 0xFF, 0xFF]), 0x6C),
    ],
)
def test_crc8_h2f_published_vectors(data, expected):
    assert crc8_h2f(data) == expected


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (b"123456789", 0x4B),
        (bytes([0x00, 0x00, 0x00, 0x00]), 0x59),
        (bytes([0xF2, 0x01, 0x83]), 0x37),
    ],
)
def test_crc8_sae_j1850_published_vectors(data, expected):
    assert crc8_sae_j1850(data) == expected


def test_frame_crc_matches_cantools_profile2_with_a_data_id():
    payload = bytearray(b"\x00\x07\x10\x20\x30\x40\x50\x60")
    for data_id in (0, 17, 0x65, 0xFF):
        assert compute_crc(payload, data_id) == compute_profile2_crc(bytes(payload), data_id)
        assert compute_crc(payload, data_id) == crc8_h2f(bytes(payload[1:]) + bytes([data_id]))


def test_apply_writes_counter_then_crc_and_check_catches_one_flipped_bit():
    payload = bytearray(8)
    payload[1] = 0xA0  # signal bits above the counter must survive
    apply_e2e(payload, 9, 0x41)
    assert read_counter(payload) == 9
    assert payload[1] & 0xF0 == 0xA0
    assert check_crc(payload, 0x41)
    assert not check_crc(payload, 0x42)  # another message's data ID
    for byte in range(8):
        for bit in range(8):
            bad = bytearray(payload)
            bad[byte] ^= 1 << bit
            assert not check_crc(bad, 0x41), (byte, bit)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="counter"):
        apply_e2e(bytearray(4), 16, 1)
    with pytest.raises(ValueError, match="data ID"):
        compute_crc(bytes(4), 256)
    with pytest.raises(ValueError, match="at least 2 bytes"):
        compute_crc(b"\x00", 1)
    assert not check_crc(b"\x00", 1)
