"""
Sizes that PNG and JPEG headers declare, checked against the bytes that follow them.

A decoder allocates the picture its header announces before it reads the data, and fills
what the data does not cover. A 52 kB JPEG whose start-of-frame says 7000x7000 therefore
costs ~150 MB and seconds to "decode". :func:`declared_size` reads the header and counts the
coded bytes that carry the picture, and the fewest bytes the announced size needs:

- JPEG: every 8x8 block of the full-resolution component is coded in its first scan with at
  least one bit (a Huffman code has at least one bit: baseline needs a DC code and an end
  of block, a progressive DC scan a DC code), so the scans that hold that component have at
  least ceil(W/8) * ceil(H/8) / 8 bytes. (Arithmetic-coded JPEGs could go below it; no camera
  writes them and the decoder is asked to trust them just as little.)
- PNG: deflate shrinks at most 1032:1 (a 258-byte match in two 1-bit codes), so the IDAT
  chunks hold at least 1/1032 of the filtered rows, H * (ceil(W * channels * depth / 8) + 1).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
#: JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic): they carry the size.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_SOS, _EOI = 0xDA, 0xD9
#: deflate's largest compression ratio.
DEFLATE_MAX_RATIO = 1032
#: PNG colour type -> channels (grey, -, RGB, palette, grey+alpha, -, RGBA).
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
#: Chunks read before giving up on a PNG (real files have at most a few thousand).
_MAX_PNG_CHUNKS = 1 << 16


class DeclaredSize(NamedTuple):
    """What a header announces, and whether the file holds enough bytes to carry it."""

    width: int
    height: int
    #: Coded bytes found for the picture (JPEG scans of its full-resolution component, PNG IDAT).
    coded: int
    #: The fewest coded bytes a picture of this size needs.
    needed: int

    @property
    def plausible(self) -> bool:
        """Whether the bytes can carry the announced size (a lying header cannot)."""
        return self.coded >= self.needed


def _be(data: np.ndarray, pos: int, size: int) -> int:
    return int.from_bytes(data[pos:pos + size].tobytes(), 'big')


def declared_size(buf: np.ndarray) -> DeclaredSize | None:
    """Read a PNG or JPEG header and count its coded bytes; None for other or unreadable data."""
    if buf[:8].tobytes() == PNG_SIGNATURE:
        return _png(buf)
    if buf[:2].tobytes() == b'\xff\xd8':
        return _jpeg(buf)
    return None


def _png(data: np.ndarray) -> DeclaredSize | None:
    if len(data) < 33 or data[12:16].tobytes() != b'IHDR':
        return None
    width, height = _be(data, 16, 4), _be(data, 20, 4)
    depth, channels = int(data[24]), _PNG_CHANNELS.get(int(data[25]), 4)
    rows = height * (-(-width * channels * depth // 8) + 1)
    needed = -(-rows // DEFLATE_MAX_RATIO)
    pos, coded = 8, 0
    for _ in range(_MAX_PNG_CHUNKS):
        if pos + 8 > len(data) or coded >= needed:
            break
        length, kind = _be(data, pos, 4), data[pos + 4:pos + 8].tobytes()
        if kind == b'IDAT':
            coded += min(length, len(data) - pos - 8)
        elif kind == b'IEND':
            break
        pos += 12 + length
    return DeclaredSize(width, height, coded, needed)


class _Frame(NamedTuple):
    width: int
    height: int
    #: Ids of the components at full resolution (largest sampling factors).
    full: frozenset


def _sof(data: np.ndarray, pos: int) -> _Frame:
    count = int(data[pos + 9]) if pos + 9 < len(data) else 0
    comps = [data[pos + 10 + 3 * i:pos + 12 + 3 * i] for i in range(count)]
    comps = [(int(c[0]), int(c[1]) >> 4, int(c[1]) & 15) for c in comps if len(c) == 2]
    hmax = max((h for _, h, _ in comps), default=0)
    vmax = max((v for _, _, v in comps), default=0)
    full = frozenset(i for i, h, v in comps if h == hmax and v == vmax)
    return _Frame(_be(data, pos + 7, 2), _be(data, pos + 5, 2), full)


def _scan_ends(data: np.ndarray) -> np.ndarray:
    """Positions of markers that end entropy-coded data (not stuffed 0xFF00, fill or RSTn)."""
    ff = np.flatnonzero(data[:-1] == 0xFF)
    after = data[ff + 1]
    return ff[(after != 0) & (after != 0xFF) & ((after < 0xD0) | (after > 0xD7))]


def _jpeg(data: np.ndarray) -> DeclaredSize | None:
    frame, ends, coded, pos = None, None, 0, 2
    while pos + 4 <= len(data) and data[pos] == 0xFF:
        marker = int(data[pos + 1])
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == _EOI:
            break
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            pos += 2
            continue
        start = pos + 2 + _be(data, pos + 2, 2)
        if marker in _JPEG_SOF and frame is None:
            frame = _sof(data, pos)
        if marker == _SOS and frame is not None:
            ends = _scan_ends(data) if ends is None else ends
            at = int(np.searchsorted(ends, start))
            end = int(ends[at]) if at < len(ends) else len(data)
            ids = {int(data[pos + 5 + 2 * i]) for i in range(int(data[pos + 4]))
                   if pos + 5 + 2 * i < len(data)}
            coded += (end - start) if ids & frame.full else 0
            start = end
        pos = start
    if frame is None:
        return None
    blocks = -(-frame.width // 8) * -(-frame.height // 8)
    return DeclaredSize(frame.width, frame.height, coded, -(-blocks // 8))
