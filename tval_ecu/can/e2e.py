r"""End-to-end protection: CRC-8 checksums and the profile tval uses on its bus.

Profile (AUTOSAR E2E profile 2 style, one data ID per message): byte 0 of the frame
holds the CRC, bits 8..11 the 4-bit alive counter. The CRC is CRC-8H2F (polynomial 0x2F,
initial value 0xFF, final XOR 0xFF, no reflection) over bytes 1..DLC-1 followed by the
message's data ID byte (DBC attribute ``E2EDataId``):

.. math::

    \mathrm{CRC} = \mathrm{CRC8H2F}(d_1, d_2, \ldots, d_{n-1}, \mathrm{id})

This is the computation of ``cantools.autosar.compute_profile2_crc`` when it is given a
data ID; AUTOSAR's full profile 2 picks the data ID from a 16-entry list indexed by the
counter, which tval does not use. The sender applies the CRC last, after every signal and
the counter; the receiver checks it first. CRC-8 SAE J1850 (polynomial 0x1D, the profile 1
CRC) is provided for other buses and tested against its published vectors.
"""

from __future__ import annotations

from collections.abc import Sequence

#: Byte that holds the CRC, and the counter's bit position and width.
CRC_BYTE = 0
COUNTER_START_BIT = 8
COUNTER_BITS = 4
COUNTER_MODULO = 1 << COUNTER_BITS


def _table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE_H2F = _table(0x2F)
_TABLE_J1850 = _table(0x1D)


def _crc8(table: Sequence[int], data: bytes | bytearray, init: int, xor_out: int) -> int:
    crc = init
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ xor_out


def crc8_h2f(data: bytes | bytearray) -> int:
    """CRC-8H2F (AUTOSAR): poly 0x2F, init 0xFF, xor-out 0xFF; check value 0xDF."""
    return _crc8(_TABLE_H2F, data, 0xFF, 0xFF)


def crc8_sae_j1850(data: bytes | bytearray) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, xor-out 0xFF; check value 0x4B."""
    return _crc8(_TABLE_J1850, data, 0xFF, 0xFF)


def compute_crc(payload: bytes | bytearray, data_id: int) -> int:
    """The frame's CRC: CRC-8H2F over bytes 1..n-1 and the data ID (module docstring)."""
    if len(payload) < 2:
        raise ValueError(f"an E2E-protected frame needs at least 2 bytes, got {len(payload)}")
    if not 0 <= data_id <= 0xFF:
        raise ValueError(f"data ID {data_id} must fit one byte")
    crc = 0xFF
    for byte in memoryview(payload)[1:]:
        crc = _TABLE_H2F[crc ^ byte]
    return _TABLE_H2F[crc ^ data_id] ^ 0xFF


def apply_e2e(payload: bytearray, counter: int, data_id: int) -> None:
    """Write the alive counter, then the CRC (last), into ``payload`` in place."""
    if not 0 <= counter < COUNTER_MODULO:
        raise ValueError(f"alive counter {counter} must be in 0..{COUNTER_MODULO - 1}")
    payload[1] = (payload[1] & 0xF0) | counter
    payload[CRC_BYTE] = compute_crc(payload, data_id)


def check_crc(payload: bytes | bytearray, data_id: int) -> bool:
    """Whether the CRC in byte 0 matches the rest of the frame."""
    return len(payload) >= 2 and payload[CRC_BYTE] == compute_crc(payload, data_id)


def read_counter(payload: bytes | bytearray) -> int:
    """The alive counter (bits 8..11)."""
    return payload[1] & 0x0F
