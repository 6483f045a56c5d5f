"""The top-level records of an MCAP file, for tests that damage one on purpose."""

from __future__ import annotations

import struct


def records(data: bytes) -> list[tuple[int, int, int]]:
    """``(offset, opcode, length)`` of the top-level records of an MCAP file."""
    pos, out = 8, []
    while pos < len(data) - 8:
        op, length = struct.unpack_from('<BQ', data, pos)
        out.append((pos, op, length))
        pos += 9 + length
    return out
