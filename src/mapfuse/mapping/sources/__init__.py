"""Readers of mapping inputs: laser logs, LiDAR scan folders, keyframes, RGB-D and stereo sequences."""
