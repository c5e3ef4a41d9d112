"""3D scan mapping: odometry, the point hash, hashed FGICP, deskew, loops, Scan Context, localisation."""
