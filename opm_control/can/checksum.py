"""Checksums and rolling counters of the opm_control CAN frames.

A checksum covers the arbitration id (2 bytes little-endian for standard ids, 4 for extended)
followed by the frame's data with the checksum field's bits zeroed; the field's value is the
low ``width`` bits of the algorithm's result. Mixing the id in catches a frame that arrives on
the wrong id (the idea of AUTOSAR E2E's data id). Algorithms:

- ``crc8_j1850``: CRC-8 SAE J1850, polynomial 0x1D, init 0xFF, no reflection, final xor 0xFF
  (check value 0x4B for b"123456789").
- ``nibble_sum``: 15 minus the sum of all 4-bit nibbles modulo 16, i.e. the ones' complement
  of the nibble sum (the weak kind of 4-bit checksum Hyundai/Kia use; catches every single-bit
  error, not nibble swaps). The complement keeps an all-zero frame from passing when the id's
  nibbles happen to sum to 0 mod 16 (TCS13, 0x394, does).
"""
from __future__ import annotations

from typing import Callable

_CRC8_J1850_POLY = 0x1D
_CRC8_J1850_INIT = 0xFF
_CRC8_J1850_XOROUT = 0xFF


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table(_CRC8_J1850_POLY)


def crc8_j1850(data: bytes) -> int:
    crc = _CRC8_J1850_INIT
    for byte in data:
        crc = _CRC8_TABLE[crc ^ byte]
    return crc ^ _CRC8_J1850_XOROUT


def nibble_sum(data: bytes) -> int:
    return 0x0F - (sum((b >> 4) + (b & 0x0F) for b in data) & 0x0F)


ALGORITHMS: dict[str, Callable[[bytes], int]] = {
    "crc8_j1850": crc8_j1850,
    "nibble_sum": nibble_sum,
}
#: Widest checksum field each algorithm can fill, bits.
ALGORITHM_WIDTH: dict[str, int] = {"crc8_j1850": 8, "nibble_sum": 4}


def id_bytes(arbitration_id: int, is_extended_id: bool = False) -> bytes:
    return int(arbitration_id).to_bytes(4 if is_extended_id else 2, "little")


def frame_checksum(algorithm: str, arbitration_id: int, zeroed_data: bytes, width: int,
                   is_extended_id: bool = False) -> int:
    """Checksum field value for a frame whose checksum bits are zero in ``zeroed_data``."""
    value = ALGORITHMS[algorithm](id_bytes(arbitration_id, is_extended_id) + bytes(zeroed_data))
    return value & ((1 << width) - 1)


# -- rolling counters ---------------------------------------------------------------------------
def next_counter(counter: int, bits: int = 4) -> int:
    return (int(counter) + 1) % (1 << bits)


def counter_step(previous: int, current: int, bits: int = 4) -> int:
    """How far the counter moved: 1 = next frame, 0 = repeated, k > 1 = k - 1 frames missed."""
    return (int(current) - int(previous)) % (1 << bits)


class CounterGen:
    """The rolling counter of one transmitted message: call it for the next value."""

    def __init__(self, bits: int = 4, start: int = 0):
        self.bits = bits
        self._next = start % (1 << bits)

    def __call__(self) -> int:
        value = self._next
        self._next = next_counter(value, self.bits)
        return value
