"""LZF (liblzf) compression in pure Python, as used by PCD ``binary_compressed``.

Format: a stream of chunks, each starting with a control byte ``c``:
- ``c < 32``: a literal run; the next ``c + 1`` bytes are copied to the output.
- otherwise a back-reference: length ``(c >> 5) + 2`` (when ``c >> 5 == 7`` the next byte is
  added to the length), distance ``((c & 0x1f) << 8) + next byte + 1`` back from the end of
  the output. The copy may overlap its own output (run-length style).
"""

from __future__ import annotations

_MAX_LITERAL = 32
_MAX_DISTANCE = 1 << 13
_MAX_MATCH = 7 + 255 + 2
_MIN_MATCH = 3


class LzfError(ValueError):
    """The compressed stream is corrupt or does not decompress to the expected size."""


def lzf_decompress(data: bytes | bytearray | memoryview, expected_size: int) -> bytes:
    """Decompress an LZF stream.

    Args:
        data: the compressed bytes.
        expected_size: the uncompressed size in bytes (stored beside the stream, e.g. in PCD).

    Returns:
        ``expected_size`` bytes.

    Raises:
        LzfError: a chunk runs past the input, refers before the start of the output, or the
            output size differs from ``expected_size``.
    """
    source = bytes(data)
    out = bytearray()
    position, end = 0, len(source)
    while position < end:
        control = source[position]
        position += 1
        if control < _MAX_LITERAL:
            run = control + 1
            if position + run > end:
                raise LzfError(f"literal run of {run} bytes at input byte {position - 1} runs past the end ({end} bytes)")
            out += source[position : position + run]
            position += run
            continue
        length = control >> 5
        if length == 7:
            if position >= end:
                raise LzfError(f"back-reference at input byte {position - 1} is cut off")
            length += source[position]
            position += 1
        if position >= end:
            raise LzfError(f"back-reference at input byte {position - 1} is cut off")
        distance = ((control & 0x1F) << 8) + source[position] + 1
        position += 1
        length += 2
        start = len(out) - distance
        if start < 0:
            raise LzfError(f"back-reference {distance} bytes back at output byte {len(out)} points before the start")
        if distance >= length:
            out += out[start : start + length]
        else:
            pattern = out[start:]
            repeats, rest = divmod(length, distance)
            out += pattern * repeats + pattern[:rest]
        if len(out) > expected_size:
            break
    if len(out) != expected_size:
        raise LzfError(f"LZF stream decompressed to {len(out)} bytes, expected {expected_size}; the data is corrupt")
    return bytes(out)


def lzf_compress(data: bytes | bytearray | memoryview) -> bytes:
    """Compress with a greedy LZF encoder (3-byte hash, last occurrence); decodable by liblzf.

    Pure Python: about a second per few MB; meant for writing PCD files, not hot paths.
    """
    source = bytes(data)
    size = len(source)
    out = bytearray()
    literals_start = 0
    last_seen: dict[bytes, int] = {}
    position = 0
    while position + _MIN_MATCH <= size:
        key = source[position : position + _MIN_MATCH]
        candidate = last_seen.get(key)
        last_seen[key] = position
        if candidate is None or position - candidate > _MAX_DISTANCE:
            position += 1
            continue
        length = _MIN_MATCH
        limit = min(_MAX_MATCH, size - position)
        while length < limit and source[candidate + length] == source[position + length]:
            length += 1
        _emit_literals(out, source, literals_start, position)
        distance = position - candidate - 1
        code = length - 2
        if code < 7:
            out.append((code << 5) | (distance >> 8))
        else:
            out.append((7 << 5) | (distance >> 8))
            out.append(code - 7)
        out.append(distance & 0xFF)
        position += length
        literals_start = position
    _emit_literals(out, source, literals_start, size)
    return bytes(out)


def _emit_literals(out: bytearray, source: bytes, start: int, stop: int) -> None:
    for chunk in range(start, stop, _MAX_LITERAL):
        run = source[chunk : min(chunk + _MAX_LITERAL, stop)]
        out.append(len(run) - 1)
        out += run
