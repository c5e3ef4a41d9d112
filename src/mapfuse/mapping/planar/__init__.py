"""2D mapping: odometry, planar ICP, occupancy grid, loops, localisation, map quality."""
