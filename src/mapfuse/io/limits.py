"""Limits every reader enforces before it allocates: one typed config, so a caller can loosen one knowingly."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ReaderLimits:
    # a LAZ body decompresses to at most this many times its size (LASzip reaches 5-15x on real tiles;
    # a header whose count needs more is lying and would make the decoder allocate gigabytes)
    max_laz_expansion: float = 200.0
    # a bag chunk (ROS 1 bz2/lz4, MCAP lz4/zstd) declares its uncompressed size; more than this many times
    # its compressed bytes (plus the slack, for small chunks of headers) is a lie: real message data
    # compresses 1.5-10x. Decompression itself is cut off at the declared size either way.
    max_bag_expansion: float = 250.0
    bag_chunk_slack_bytes: int = 1 << 20
    # a ROS 1 record header is a few name=value fields; a connection's message definition (the largest) is
    # kilobytes: a header claiming more than this is corrupt and is not read
    max_bag_record_header_bytes: int = 16 << 20
    # |norm(q) - 1| above this is a corrupt pose, not rounding; normalising it would hide the corruption
    quaternion_norm_tolerance: float = 0.01
    # configs are small hand-written files: a megabyte or 64 nesting levels is already far more than any needs
    max_yaml_bytes: int = 4 << 20
    max_yaml_depth: int = 64
    max_yaml_aliases: int = 256
    # orthonormality of a calibration's rotation: max |R^T R - I|
    rotation_tolerance: float = 1e-4


DEFAULT_LIMITS = ReaderLimits()
