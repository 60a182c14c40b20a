"""The pixel size of an encoded image from its header (JPEG SOF segment, PNG IHDR chunk), without decoding it.

The export checks that every image of a camera has one size (LeRobot's feature shape); opening each frame with
Pillow to read two numbers cost about a tenth of an export (issue 30). Pillow reads its ``size`` from the same
header fields. Anything else (another format, a header this does not follow) returns None, and the caller asks
Pillow, which also says what is wrong with a file that is not an image."""

from __future__ import annotations

_PNG = b"\x89PNG\r\n\x1a\n"
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers (not DHT, JPG, DAC)
_STANDALONE = frozenset(range(0xD0, 0xD8)) | {0x01, 0xD8}  # markers without a length: RSTn, TEM, SOI


def size(data: bytes) -> tuple[int, int] | None:
    """(height, width) of a JPEG or PNG image, or None when the header does not say."""
    if data[:8] == _PNG:
        if len(data) >= 24 and data[12:16] == b"IHDR":
            return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")
        return None
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _STANDALONE:
            i += 2
            continue
        if marker in _SOF:
            if i + 9 > n:
                return None
            h, w = int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
            return (h, w) if h and w else None  # height 0: given later by a DNL segment
        if marker == 0xDA:  # start of scan before any frame header
            return None
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return None
