"""The names a user chooses from (registration methods, robust kernels, file formats, alignments).

Kept free of imports so the command line can list them without loading the code behind them; the modules
that implement each choice take their tuple from here.
"""

REGISTRATION_METHODS = ("p2p", "p2plane", "plane2plane", "gicp", "fgicp")
ROBUST_KERNELS = ("none", "huber", "cauchy", "geman_mcclure", "tls")
CLOUD_FORMATS = ("ply", "pcd", "las", "laz", "xyz", "csv", "txt", "npy", "bin", "e57", "bag")
TRAJECTORY_FORMATS = ("tum", "kitti", "euroc")
ALIGNMENTS = ("none", "se3", "sim3", "posyaw")
ASSOCIATIONS = ("time", "interpolate", "index")
