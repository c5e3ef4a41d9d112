"""Decompression cut off at a declared size: bz2, lz4 (frame) and zstd streams inside container formats
(ROS 1 bag chunks, MCAP chunks) whose headers state how many bytes they unpack to.

The plain ``bz2.decompress`` / ``lz4.frame.decompress`` / ``zstd.decompress`` allocate whatever the stream
expands to and only then can the caller compare it with the header; a crafted chunk of a few kilobytes
expands to gigabytes. Here the decoder gets ``max_length = declared + 1``: at most one byte more than the
header allows is ever produced, and a stream that would give more or fewer bytes is refused.
"""

from __future__ import annotations

from mapfuse.core.errors import FileFormatError

COMPRESSIONS = ("none", "", "bz2", "lz4", "zstd")


class ChunkSizeError(FileFormatError):
    """A compressed chunk whose stream does not unpack to exactly its declared size."""


def _decoder(compression: str):
    if compression == "bz2":
        import bz2

        return bz2.BZ2Decompressor()
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor()
    if compression == "zstd":
        try:
            from compression import zstd
        except ImportError:  # Python < 3.14: the backport rosbags depends on
            from backports import zstd
        return zstd.ZstdDecompressor()
    raise ChunkSizeError(f"chunk compression {compression!r} is not one of bz2, lz4, zstd, none")


def decompress_exact(data: bytes | memoryview, compression: str, size: int, what: str = "chunk") -> bytes:
    """``data`` unpacked to exactly ``size`` bytes, never more than ``size + 1`` produced.

    Several concatenated streams (pbzip2 writes one per block) are followed until the data ends."""
    if compression in ("none", ""):
        if len(data) != size:
            raise ChunkSizeError(f"uncompressed {what} holds {len(data)} bytes, its header declares {size}")
        return bytes(data)
    parts, produced, rest = [], 0, bytes(data)
    try:
        while rest:
            dec = _decoder(compression)
            out = dec.decompress(rest, max_length=size - produced + 1)
            produced += len(out)
            parts.append(out)
            if produced > size:
                raise ChunkSizeError(f"{compression} {what} unpacks to more than the {size} bytes its header "
                                     "declares")
            if not dec.eof:
                if getattr(dec, "needs_input", True):
                    raise ChunkSizeError(f"{compression} {what} is truncated ({produced} of {size} bytes unpacked)")
                raise ChunkSizeError(f"{compression} {what} unpacks to more than the {size} bytes its header "
                                     "declares")
            rest = dec.unused_data
    except ChunkSizeError:
        raise
    except Exception as exc:  # the codecs raise OSError, RuntimeError, ZstdError, ... on a corrupt stream
        raise ChunkSizeError(f"{compression} {what} is corrupt ({type(exc).__name__}: {str(exc)[:120]})") from None
    if produced != size:
        raise ChunkSizeError(f"{compression} {what} unpacks to {produced} bytes, its header declares {size}")
    return b"".join(parts)
