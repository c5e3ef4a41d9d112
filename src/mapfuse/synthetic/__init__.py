"""Synthetic scenes: the embedded demo, simulated poses and clouds, rendered images, scan cuts."""
