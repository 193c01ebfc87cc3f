"""Checksums used on CAN frames: table-driven CRC-8 and Toyota's byte sum.

crc8(data, poly, init, xorout): a non-reflected CRC-8. The presets:

* ``CRC8_SAE_J1850`` (poly 0x1D, init 0xFF, xorout 0xFF; check value of b"123456789" is 0x4B),
  used by navd's own output messages and by the reference car.
"""

from __future__ import annotations

from functools import lru_cache


@lru_cache(maxsize=None)
def _table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


def crc8(data: bytes, poly: int = 0x1D, init: int = 0xFF, xorout: int = 0xFF) -> int:
    table = _table(poly)
    crc = init
    for b in data:
        crc = table[crc ^ b]
    return crc ^ xorout


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, xorout 0xFF, not reflected."""
    return crc8(data, 0x1D, 0xFF, 0xFF)


def toyota_checksum(frame_id: int, data: bytes) -> int:
    """Toyota's checksum (opendbc): (id high byte + id low byte + length + sum of all bytes
    but the last) & 0xFF; it sits in the last byte."""
    s = (frame_id >> 8) + (frame_id & 0xFF) + len(data)
    s += sum(data[:-1])
    return s & 0xFF

