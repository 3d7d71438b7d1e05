"""A seeded byte mutator for the decoders' property tests (no server, no hypothesis).

Blind mutations (bit flips, interesting bytes and integers, deletions,
insertions, duplications, truncations), biased towards the header, plus
:func:`png_fix_crc`, which recomputes every chunk checksum so a mutated PNG
reaches the decoder behind the checksums.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

INTERESTING_BYTES = (0x00, 0x01, 0x7F, 0x80, 0xFF, 0x10, 0x08, 0x20)
INTERESTING_INTS = (0, 1, 2, 16, 24, 4096, 4097, 9000, 20000, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF)


def mutate(rng: np.random.Generator, data: bytes, header: int = 64) -> bytes:
    """1 to 4 random edits of ``data``; half land in its first ``header`` bytes."""
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        if not b:
            b += rng.bytes(int(rng.integers(1, 16)))
        span = min(len(b), header) if rng.random() < 0.5 else len(b)
        i = int(rng.integers(0, span))
        n = int(rng.integers(1, 64))
        op = int(rng.integers(0, 7))
        if op == 0:
            b[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1:
            b[i] = INTERESTING_BYTES[int(rng.integers(0, len(INTERESTING_BYTES)))]
        elif op == 2:
            del b[i : i + n]
        elif op == 3:
            b[i:i] = rng.bytes(n)
        elif op == 4:
            del b[i:]
        elif op == 5:
            j = int(rng.integers(0, len(b)))
            b[i:i] = b[j : j + n]
        else:
            v = INTERESTING_INTS[int(rng.integers(0, len(INTERESTING_INTS)))]
            b[i : i + 4] = struct.pack(">I" if rng.random() < 0.5 else "<I", v)
    return bytes(b)


def png_fix_crc(raw: bytes) -> bytes:
    """``raw`` with every whole chunk's CRC recomputed (the rest left as it is)."""
    out, i = bytearray(raw[:8]), 8
    while i + 8 <= len(raw):
        n = int.from_bytes(raw[i : i + 4], "big")
        end = i + 8 + n
        if end + 4 > len(raw):
            break
        out += raw[i:end] + struct.pack(">I", zlib.crc32(raw[i + 4 : end]))
        i = end + 4
    return bytes(out + raw[i:])


def png_chunk(kind: bytes, data: bytes) -> bytes:
    """One PNG chunk with its length and CRC."""
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_declaring(width: int, height: int, depth: int = 16, colour: int = 0) -> bytes:
    """A tiny PNG whose IHDR declares ``width`` x ``height`` (its IDAT holds nothing)."""
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", ihdr)
        + png_chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + png_chunk(b"IEND", b"")
    )


def npy_declaring(shape: object, descr: object = "<f4", fortran: object = False) -> bytes:
    """A .npy header (version 1.0) declaring anything, with no data after it."""
    d = f"{{'descr': {descr!r}, 'fortran_order': {fortran!r}, 'shape': {shape!r}, }}"
    d = d.ljust(64 * ((len(d) + 10) // 64 + 1) - 11) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(d)) + d.encode("latin1")
