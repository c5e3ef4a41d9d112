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
    # max |R^T R - I| of a KITTI pose's rotation block. The real pose files (KITTI 00 ground truth and ORB,
    # KITTI 06/07, FAST-LIO keyframes) reach 1.3e-6 (float32 estimates printed with 9 digits); rows printed
    # with only 4 decimals reach ~3e-4. A rotation off by 0.008 is a corrupt or hand-edited pose, not rounding
    pose_rotation_tolerance: float = 1e-3
    # configs are small hand-written files: a megabyte or 64 nesting levels is already far more than any needs
    max_yaml_bytes: int = 4 << 20
    max_yaml_depth: int = 64
    max_yaml_aliases: int = 256
    # orthonormality of a calibration's rotation: max |R^T R - I|
    rotation_tolerance: float = 1e-4
    # a stereo rig's baseline is centimetres to a few metres (KITTI 0.54 m, EuRoC 0.11 m, the OpenCV board
    # sample 3.3 squares): 1e4 is 10 km in metres and 10 m in millimetres, past any rig in either unit. A
    # baseline of 1e305 (`Camera.bf: 1e308`) makes every depth f*B/d overflow to inf
    max_stereo_baseline: float = 1e4


DEFAULT_LIMITS = ReaderLimits()
