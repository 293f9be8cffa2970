#!/usr/bin/env python3
"""A ROS 2 node that publishes sogm's static and dynamic risk layers live, from a lidar and TF.

    python examples/ros2_costmap_node.py --run RUN [--cloud /points] [--base-frame base_link]
                                         [--odom-frame odom] [--horizons 0 1 2 3 4] [--device cuda]

RUN is a trained run folder (`sogm run ... --out DIR` leaves one in DIR/train). The node subscribes to a
sensor_msgs/PointCloud2 topic and reads TF: the lidar's mount (base frame -> the cloud's frame_id, static) and
the odometry (odom frame -> base frame at each cloud's stamp). Every sweep goes into
`sogm.costmap.live.LiveCostmaps`, the code path of `sogm run`'s costmaps, and a worker thread predicts at the
newest sweep whenever it is free (the window of sweeps stays complete, since every sweep is kept). It publishes
nav_msgs/msg/OccupancyGrid on /sogm/static and /sogm/dynamic/t<h>s in the levelled base frame, with nav2's values
(sogm.costmap.ros_export.grid_fields), and logs the latency per sweep.

Needs a ROS 2 install (rclpy, tf2_ros, sensor_msgs, nav_msgs) beside sogm. Neither the package nor its tests import
it; `sogm.costmap.live.replay_bag` replays a bag through the same LiveCostmaps to measure its latency offline.
"""

from __future__ import annotations

import argparse
import array
import sys
import threading

import numpy as np
import rclpy
from nav_msgs.msg import OccupancyGrid
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.time import Time
from sensor_msgs.msg import PointCloud2
from tf2_ros import Buffer, TransformException, TransformListener

from sogm.costmap.live import LiveCostmaps
from sogm.costmap.ros_export import HORIZONS, costmap_layers, grid_fields
from sogm.importers.bags import cloud_frame
from sogm.importers.tf import transform_matrix
from sogm.inference.predict import Predictor


def matrix(ts) -> np.ndarray:
    """geometry_msgs/TransformStamped -> 4x4 T_parent_child."""
    t, q = ts.transform.translation, ts.transform.rotation
    return transform_matrix((t.x, t.y, t.z), (q.x, q.y, q.z, q.w))


def fill(msg: OccupancyGrid, f: dict) -> OccupancyGrid:
    """An rclpy OccupancyGrid from sogm.costmap.ros_export.grid_fields."""
    msg.header.frame_id = f["frame_id"]
    msg.header.stamp = Time(nanoseconds=int(round(f["stamp"] * 1e9))).to_msg()
    msg.info.map_load_time = Time(nanoseconds=int(round(f["load_time"] * 1e9))).to_msg()
    msg.info.resolution, msg.info.width, msg.info.height = f["resolution"], f["width"], f["height"]
    p, o = msg.info.origin.position, msg.info.origin.orientation
    p.x, p.y, p.z = f["origin"]
    o.x, o.y, o.z, o.w = f["orientation"]
    msg.data = array.array("b", f["data"].tobytes())
    return msg


class CostmapNode(Node):
    def __init__(self, args):
        super().__init__("sogm_costmaps")
        self.args = args
        self.predictor = Predictor.from_run(args.run, device=args.device)
        self.tf = Buffer()
        self.listener = TransformListener(self.tf, self)
        self.live: LiveCostmaps | None = None  # made once the mount is known
        self.publishers_ = {}
        self.new_sweep = threading.Event()
        self.create_subscription(PointCloud2, args.cloud, self.on_cloud, 10)
        threading.Thread(target=self.worker, daemon=True).start()
        self.get_logger().info(f"sogm: {args.run} on {self.predictor.device}, clouds from {args.cloud}")

    def on_cloud(self, msg: PointCloud2) -> None:
        lidar = msg.header.frame_id
        try:
            if self.live is None:  # the mount, from /tf_static
                mount = matrix(self.tf.lookup_transform(self.args.base_frame, lidar, Time()))
                self.live = LiveCostmaps(self.predictor, T_base_lidar=mount, frame_id=self.args.base_frame)
            pose = matrix(self.tf.lookup_transform(self.args.odom_frame, lidar, Time.from_msg(msg.header.stamp),
                                                   timeout=Duration(seconds=0.1)))
        except TransformException as e:
            self.get_logger().warning(f"sogm: no transform for the sweep yet ({e})", throttle_duration_sec=5.0)
            return
        frame = cloud_frame(msg, self.args.cloud)  # decoded as `sogm import` reads clouds, in the lidar frame
        if frame is not None and self.live.add(frame, pose):
            self.new_sweep.set()

    def worker(self) -> None:
        count = 0
        while rclpy.ok():
            if not self.new_sweep.wait(timeout=1.0):
                continue
            self.new_sweep.clear()
            cm = self.live.costmap()  # at the newest sweep; sweeps that arrived meanwhile are in its window
            if cm is None:
                continue
            for topic, horizon, layer in costmap_layers(cm, self.args.horizons):
                if topic not in self.publishers_:
                    self.publishers_[topic] = self.create_publisher(OccupancyGrid, topic, 1)
                self.publishers_[topic].publish(fill(OccupancyGrid(), grid_fields(cm, layer, horizon)))
            count += 1
            if count % 20 == 1:
                ms = self.live.last_latency
                self.get_logger().info(f"sogm: {ms['total']:.0f} ms per sweep (network {ms['network']:.0f}, "
                                       f"costmaps {ms['costmap']:.0f})")


def main(argv=None) -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv if argv is None else argv)[1:]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="a trained sogm run folder")
    p.add_argument("--cloud", default="/points", help="sensor_msgs/PointCloud2 topic")
    p.add_argument("--base-frame", default="base_link", help="the robot frame the costmaps are in (levelled)")
    p.add_argument("--odom-frame", default="odom", help="the odometry frame")
    p.add_argument("--horizons", type=float, nargs="+", default=list(HORIZONS), help="dynamic layers, s ahead")
    p.add_argument("--device", default=None, help="cpu, cuda, ... (default: cuda when available)")
    args = p.parse_args(argv)
    rclpy.init()
    node = CostmapNode(args)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
