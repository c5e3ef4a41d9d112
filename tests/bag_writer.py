"""Writes ROS 1 / ROS 2 bags with rosbags' own writers (for tests: the data folder holds no bag)."""

import numpy as np


def _typestore(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _header(ts, t: float, frame: str):
    H, T = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    extra = {"seq": 0} if "seq" in H.__dataclass_fields__ else {}
    return H(**extra, stamp=T(sec=int(t), nanosec=int(round((t % 1) * 1e9))), frame_id=frame)


def _pointcloud2(ts, cloud, t: float):
    PF, PC2 = ts.types["sensor_msgs/msg/PointField"], ts.types["sensor_msgs/msg/PointCloud2"]
    arr = np.column_stack([cloud.points, cloud.intensity]).astype("<f4")
    fields = [PF(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(["x", "y", "z", "intensity"])]
    return PC2(header=_header(ts, t, "velodyne"), height=1, width=len(arr), fields=fields, is_bigendian=False,
               point_step=16, row_step=16 * len(arr), data=np.frombuffer(arr.tobytes(), np.uint8), is_dense=True)


def _odometry(ts, t: float, pose):
    m = ts.types
    q = pose["q"]
    p = m["geometry_msgs/msg/Pose"](position=m["geometry_msgs/msg/Point"](x=pose["p"][0], y=pose["p"][1], z=pose["p"][2]),
                                    orientation=m["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    pc = m["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36))
    zero = m["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    tw = m["geometry_msgs/msg/TwistWithCovariance"](twist=m["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                                                    covariance=np.zeros(36))
    return m["nav_msgs/msg/Odometry"](header=_header(ts, t, "odom"), child_frame_id="base", pose=pc, twist=tw)


def write_bag(path, kind: str, scans, traj, compression: str | None = None):
    """kind: ros1 (.bag), sqlite3 or mcap (ROS 2 folders); compression: ros1 bz2 / lz4 chunks, or "storage"
    for MCAP (zstd chunks)."""
    ros1 = kind == "ros1"
    ts = _typestore(ros1)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        if compression:
            writer.set_compression(Writer.CompressionFormat[compression.upper()])
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin[kind.upper()])
        if compression:
            from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with writer as w:
        cpts = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        codo = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for i, (t, cloud) in enumerate(scans):
            w.write(cpts, int(t * 1e9), ser(_pointcloud2(ts, cloud, t), "sensor_msgs/msg/PointCloud2"))
        q = traj.quaternions("xyzw")
        for t, p, qq in zip(traj.timestamps, traj.positions, q):
            w.write(codo, int(t * 1e9), ser(_odometry(ts, float(t), {"p": p, "q": qq}), "nav_msgs/msg/Odometry"))


def _laser_scan(ts, t: float, ranges, angle_min: float, angle_increment: float, range_max: float):
    LS = ts.types["sensor_msgs/msg/LaserScan"]
    r = np.asarray(ranges, "<f4")
    return LS(header=_header(ts, t, "laser"), angle_min=angle_min, angle_max=angle_min + angle_increment * (len(r) - 1),
              angle_increment=angle_increment, time_increment=0.0, scan_time=0.0, range_min=0.0,
              range_max=range_max, ranges=r, intensities=np.zeros(0, "<f4"))


def write_laser_bag(path, kind: str, log, odometry: bool = True, range_max: float = 80.0):
    """A 2D laser log (mapfuse.mapping.sources.carmen.LaserLog) as LaserScan (+ Odometry at the scan stamps)."""
    from mapfuse.core import transforms as tf

    ros1 = kind == "ros1"
    ts = _typestore(ros1)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin[kind.upper()])
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with writer as w:
        cscan = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ts)
        codo = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts) if odometry else None
        for i, t in enumerate(log.stamps):
            a = log.scan_angles(i)
            r = np.where(log.ranges[i] > 0, log.ranges[i], np.inf)  # no return: inf, as ROS drivers write it
            w.write(cscan, int(t * 1e9), ser(_laser_scan(ts, float(t), r, float(a[0]), float(a[1] - a[0]), range_max),
                                             "sensor_msgs/msg/LaserScan"))
            if odometry:
                x, y, yaw = log.odometry[i]
                q = tf.matrix_to_quat(tf.euler_zyx_to_matrix(0.0, 0.0, yaw), "xyzw")
                w.write(codo, int(t * 1e9), ser(_odometry(ts, float(t), {"p": [x, y, 0.0], "q": q}),
                                                "nav_msgs/msg/Odometry"))
