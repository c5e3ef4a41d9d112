"""LZF (the compression of PCD ``binary_compressed``), compiled with numba: the byte loop is the hot path.

Format (liblzf): a control byte c < 32 starts a literal run of c + 1 bytes; otherwise the top three bits
are the match length - 2 (7 = an extra length byte follows) and the low five bits with the next byte the
back-reference offset - 1. The decoder refuses any run or reference outside its buffers.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mapfuse.core.errors import FileFormatError

_HASH_LOG = 14
_MAX_OFFSET = 1 << 13
_MAX_MATCH = 7 + 255 + 2


@njit(cache=True)
def _decompress(src, out):
    ip = 0
    op = 0
    n = src.shape[0]
    m = out.shape[0]
    while ip < n:
        ctrl = np.int64(src[ip])
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > n or op + length > m:
                return -1
            out[op:op + length] = src[ip:ip + length]
            ip += length
            op += length
        else:
            length = ctrl >> 5
            ref = op - ((ctrl & 0x1F) << 8) - 1
            if length == 7:
                if ip >= n:
                    return -1
                length += np.int64(src[ip])
                ip += 1
            if ip >= n:
                return -1
            ref -= np.int64(src[ip])
            ip += 1
            length += 2
            if ref < 0 or op + length > m:
                return -1
            for k in range(length):  # overlapping copies are how LZF encodes runs
                out[op + k] = out[ref + k]
            op += length
    return op


@njit(cache=True)
def _compress(src, out):
    n = src.shape[0]
    htab = np.full(1 << _HASH_LOG, -1, np.int64)
    mask = (1 << _HASH_LOG) - 1
    lit_pos = 0
    op = 1
    lit = 0
    ip = 0
    while ip < n:
        matched = False
        if ip + 2 < n:
            v = (np.int64(src[ip]) << 16) | (np.int64(src[ip + 1]) << 8) | np.int64(src[ip + 2])
            h = ((v * 2654435761) >> 18) & mask
            ref = htab[h]
            htab[h] = ip
            if ref >= 0:
                off = ip - ref - 1
                if off < _MAX_OFFSET and src[ref] == src[ip] and src[ref + 1] == src[ip + 1] \
                        and src[ref + 2] == src[ip + 2]:
                    maxlen = min(_MAX_MATCH, n - ip)
                    length = 3
                    while length < maxlen and src[ref + length] == src[ip + length]:
                        length += 1
                    if lit > 0:
                        out[lit_pos] = lit - 1
                    else:
                        op = lit_pos
                    code = length - 2
                    if code < 7:
                        out[op] = (code << 5) | (off >> 8)
                        op += 1
                    else:
                        out[op] = (7 << 5) | (off >> 8)
                        out[op + 1] = code - 7
                        op += 2
                    out[op] = off & 0xFF
                    op += 1
                    ip += length
                    lit_pos = op
                    op += 1
                    lit = 0
                    matched = True
        if not matched:
            out[op] = src[ip]
            op += 1
            ip += 1
            lit += 1
            if lit == 32:
                out[lit_pos] = 31
                lit_pos = op
                op += 1
                lit = 0
    if lit > 0:
        out[lit_pos] = lit - 1
    else:
        op = lit_pos
    return op


def lzf_decompress(data: bytes | np.ndarray, size: int, source: str = "LZF data") -> np.ndarray:
    """Exactly ``size`` bytes or a FileFormatError: the caller knows the size from the header."""
    src = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data
    out = np.empty(size, np.uint8)
    got = _decompress(src, out) if size else 0
    if got != size:
        raise FileFormatError(f"{source}: corrupt LZF stream (decoded {max(got, 0)} of {size} bytes)")
    return out


def lzf_compress(data: bytes | np.ndarray) -> bytes:
    src = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data.view(np.uint8).ravel()
    out = np.empty(len(src) + len(src) // 32 + 16, np.uint8)
    return out[:_compress(src, out)].tobytes()
