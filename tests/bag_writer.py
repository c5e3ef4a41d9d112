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
